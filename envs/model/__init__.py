"""The braked-vehicle model: parameters, effects, rail, state layout, the numba kernel, the plant, whole-run simulation and the controller interface (docs/model.md)."""
