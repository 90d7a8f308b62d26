"""Everything that would run on a truck: vehicle model, outer DMPC, inner NMPC, decision layer.

Pure numerics: this package imports nothing from SUMO (libsumo, traci, sumolib) or from
``platoon_cosim`` (checked by ``tests/test_boundaries.py``). Controllers get numpy arrays and
plain frozen dataclasses.
"""
