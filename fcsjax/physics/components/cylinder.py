"""Cylinder: compressible chambers with internal and external leakage (eq. 10-13), piston (eq. 14)."""

from __future__ import annotations

from fcsjax.physics.params import Cylinder, Fluid
from fcsjax.physics.smooth import hard_stop_force, orifice_flow


def volumes(c: Cylinder, x_p):
    """Chamber volumes (m^3) at piston position ``x_p`` (m, 0 = mid stroke, + extends into B)."""
    return c.dead_volume_a + c.piston_area * (c.half_stroke + x_p), c.dead_volume_b + c.piston_area * (c.half_stroke - x_p)


def internal_leak(c: Cylinder, fluid: Fluid, p_a, p_b):
    """Q_ip (m^3/s) from A to B across the piston seal."""
    return orifice_flow(c.leak_cd, c.internal_leak_area, p_a - p_b, fluid.density, fluid.laminar_transition)


def external_leak(c: Cylinder, fluid: Fluid, p):
    """Q_ep (m^3/s) from a chamber at gauge pressure ``p`` out past the rod seal (to ambient)."""
    return orifice_flow(c.leak_cd, c.external_leak_area, p, fluid.density, fluid.laminar_transition)


def piston_force(c: Cylinder, p_a, p_b, x_p, v_p, f_load):
    """Net force (N) on the piston: Ap (pA - pB) - Bp v - Kp x - F_L + hard stops (eq. 14)."""
    stops = hard_stop_force(x_p, v_p, -c.half_stroke, c.half_stroke, c.stop_stiffness, c.stop_damping, c.stop_width)
    return c.piston_area * (p_a - p_b) - c.friction * v_p - c.spring * x_p - f_load + stops
