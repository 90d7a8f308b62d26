"""Co-simulation of controlled truck platoons inside Eclipse SUMO traffic.

``platoon_cosim.sumo_adapter`` is the only module that talks to SUMO; the controllers live in the
separate, SUMO-free package ``controllers``.
"""

from controllers.errors import ParameterError, PlatoonError, SolverError

__version__ = "0.1.0"

__all__ = ["ParameterError", "PlatoonError", "SolverError", "__version__"]
