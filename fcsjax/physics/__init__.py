"""The physics: SI units, parameter trees, input signals and the plant's vector field.

- :mod:`~fcsjax.physics.units`: every unit conversion (used only at the edges).
- :mod:`~fcsjax.physics.params`: the parameter trees with units, rationale and bounds in their metadata.
- :mod:`~fcsjax.physics.signals`: inputs as pytrees (steps, sines, chirps, multisines, sampled records).
- :mod:`~fcsjax.physics.smooth`: regularised sqrt, ramps and contacts that keep gradients finite.
- :mod:`~fcsjax.physics.components`: one module per block of the paper's Fig. 3-1 (supply, check valves,
  servovalve, mode valve, cylinder, reservoir, fluid, surface).
- :mod:`~fcsjax.physics.fcc`: the flight control computer's digital position lanes.
- :mod:`~fcsjax.physics.system`: the active-active assembly and the single-actuator rig (state, scaling,
  vector field, outputs).

Nothing here imports from any other room of fcsjax.
"""
