"""Check valves (inlet, return, anti-cavitation): eq. (5) with Cd ramping up to its full value."""

from __future__ import annotations

from fcsjax.physics.params import CheckValve, Fluid
from fcsjax.physics.smooth import orifice_flow, smoothstep


def opening(cv: CheckValve, dp):
    """Fraction (0..1) of the full discharge coefficient at pressure drop ``dp`` (Pa) across the valve."""
    return smoothstep((dp - cv.cracking) / cv.full_open)


def flow(cv: CheckValve, fluid: Fluid, p_up, p_down):
    """Flow (m^3/s) from ``p_up`` to ``p_down``; zero when the pressure drop is below cracking.

    The opening is C1 in the pressure drop (cubic smoothstep), so values and gradients are continuous
    at cracking and at full opening; it never flows backwards.
    """
    dp = p_up - p_down
    return orifice_flow(cv.cd * opening(cv, dp), cv.area, dp, fluid.density, fluid.laminar_transition)
