"""Hydraulic system k: fixed-pressure pump (eq. 1), laminar line loss (eq. 2-4), fluid inertia."""

from __future__ import annotations

import math

import jax.numpy as jnp

from fcsjax.physics.params import Fluid, Supply


def line_area(s: Supply):
    return 0.25 * math.pi * s.line_diameter**2


def line_resistance(s: Supply, fluid: Fluid):
    """Laminar loss per unit flow, Pa/(m^3/s): f = 64/Re in Darcy's law gives 128 mu L / (pi D^4)."""
    return 128.0 * fluid.viscosity * s.line_length / (math.pi * s.line_diameter**4)


def inertia_time_constant(s: Supply, fluid: Fluid):
    """Time constant (s) of the line's fluid inertia against its laminar loss: inertance / resistance.

    Inertance rho L / A over resistance 128 mu L / (pi D^4) is rho D^2 / (32 mu), independent of length.
    """
    return fluid.density * s.line_diameter**2 / (32.0 * fluid.viscosity)


def static_pressure(s: Supply, fluid: Fluid, q, stagnation):
    """Pressure (Pa) at the actuator port when flow ``q`` (m^3/s) is drawn in steady state.

    Constant stagnation pressure at the pump (eq. 1), less the dynamic head rho V^2/2 and the
    laminar line loss (eq. 2-4).
    """
    v = q / line_area(s)
    return stagnation - 0.5 * fluid.density * v * jnp.abs(v) - line_resistance(s, fluid) * q


def pressure_rate(s: Supply, fluid: Fluid, p_port, q, stagnation):
    """d p_port / dt: fluid inertia as a first-order low-pass from flow demand to port pressure."""
    return (static_pressure(s, fluid, q, stagnation) - p_port) / inertia_time_constant(s, fluid)
