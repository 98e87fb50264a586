"""Hydraulic system k: fixed-pressure pump (eq. 1), the pressure and return lines (eq. 2-4 and the
fluid's inertia and compressibility along them, :mod:`fcsjax.physics.components.line`)."""

from __future__ import annotations

import math

import jax.numpy as jnp

from fcsjax.physics.components import fluid as fluid_model, line
from fcsjax.physics.params import Fluid, Supply


def line_area(s: Supply):
    return 0.25 * math.pi * s.line_diameter**2


def line_resistance(s: Supply, fluid: Fluid):
    """Laminar loss per unit flow, Pa/(m^3/s): f = 64/Re in Darcy's law gives 128 mu L / (pi D^4)."""
    return 128.0 * fluid.viscosity * s.line_length / (math.pi * s.line_diameter**4)


def pump_pressure(s: Supply, fluid: Fluid, q, stagnation):
    """Static pressure (Pa) at the pump's outlet delivering ``q`` (m^3/s): its constant stagnation
    pressure (eq. 1) less the dynamic head rho V^2 / 2 in the pressure line."""
    v = q / line_area(s)
    return stagnation - 0.5 * fluid.density * v * jnp.abs(v)


def static_pressure(s: Supply, fluid: Fluid, q, stagnation):
    """Pressure (Pa) at the actuator port when flow ``q`` (m^3/s) is drawn in steady state: the pump's
    (eq. 1) less the laminar line loss (eq. 2-4). The line model's steady state, exactly."""
    return pump_pressure(s, fluid, q, stagnation) - line_resistance(s, fluid) * q


def _modes(state, n_modes):
    return line.N_MODES if state is None and n_modes is None else (n_modes if state is None else state.shape[-1] - 1)


def pressure_line(s: Supply, fluid: Fluid, state=None, n_modes=None) -> dict:
    """Modal coefficients of the pressure line (M from ``state``'s shape, else ``n_modes``), its oil's
    bulk modulus taken at the pump pressure."""
    beta = fluid_model.bulk_modulus(fluid, s.pressure)
    return line.coefficients(s.line_length, s.line_diameter, fluid.density, fluid.viscosity, beta,
                             _modes(state, n_modes))


def return_line(s: Supply, fluid: Fluid, state=None, n_modes=None) -> dict:
    """Modal coefficients of the return line, its oil's bulk modulus taken at the return pressure."""
    beta = fluid_model.bulk_modulus(fluid, s.return_pressure)
    return line.coefficients(s.return_line_length, s.return_line_diameter, fluid.density, fluid.viscosity, beta,
                             _modes(state, n_modes))
