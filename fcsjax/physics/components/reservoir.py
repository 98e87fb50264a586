"""Return-side compensator (reservoir): keeps a minimum pressure and volume after a hydraulic loss."""

from __future__ import annotations

from fcsjax.physics.params import Reservoir
from fcsjax.physics.smooth import smoothstep


def pressure(r: Reservoir, volume):
    """Spring pressure (Pa) at stored ``volume`` (m^3); it falls to zero as the compensator empties."""
    spring = r.precharge + (r.full_pressure - r.precharge) * volume / r.capacity
    return spring * smoothstep(volume / (0.02 * r.capacity))


def flow(r: Reservoir, p_return, volume):
    """Flow (m^3/s) from the return node into the compensator through its laminar port."""
    return r.conductance * (p_return - pressure(r, volume))
