"""The braked-vehicle model (docs/model.md).

Parameters, effects, rail, state layout, the numba kernel, the plant, whole-run simulation and the
controller interface.
"""
