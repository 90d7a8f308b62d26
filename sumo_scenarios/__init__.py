"""The bundled SUMO scenarios, installed with the package as its data.

Each scenario is a folder here (its ``.sumocfg``, network, routes and ``platoon.toml``), written by
``generate.py``; the networks' plain sources are in ``_networks/``. ``platoon-cosim`` finds them
through :func:`importlib.resources.files` wherever the package is installed
(``platoon_cosim.cli.SCENARIOS_DIR``).
"""
