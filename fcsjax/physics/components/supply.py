"""Hydraulic system k: fixed-pressure pump (eq. 1), the pressure and return lines (eq. 2-4 and the
fluid's inertia and compressibility along them, :mod:`fcsjax.physics.components.line`).

In a system built with ``accumulator=True`` (:class:`fcsjax.ActiveActive`, :class:`fcsjax.Rig`) the
pump feeds an outlet node instead of the line directly: its pressure setting decays as
exp(-t / spin_down_time) after a loss (:func:`spin_down`), it delivers through its compensator's
droop and outlet check valve (:func:`pump_delivery`), and the node holds the oil of its passages and
a gas-charged accumulator (:func:`outlet_compliance`), whose pressure is the state ``p_outlet``. The
line then starts from the node's pressure.
"""

from __future__ import annotations

import math

import jax.numpy as jnp

from fcsjax.physics.components import fluid as fluid_model, line
from fcsjax.physics.params import Fluid, Supply
from fcsjax.physics.smooth import smooth_relu, smoothstep

# The accumulator's gas compliance is switched in over this fraction of the precharge above it (C1).
PRECHARGE_BAND = 0.02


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


def static_pressure(s: Supply, fluid: Fluid, q, stagnation, friction: str = "laminar"):
    """Pressure (Pa) at the actuator port when flow ``q`` (m^3/s) is drawn in steady state: the pump's
    (eq. 1) less the line loss (eq. 2-4): laminar, or with ``friction`` "blended" (static) times the
    blend's f(Re) Re / 64 (:func:`fcsjax.physics.components.line.friction_ratio`). The line model's
    steady state, exactly."""
    loss = line_resistance(s, fluid) * q
    if friction == "blended":
        loss = loss * line.friction_ratio(fluid.density * jnp.abs(q) * s.line_diameter / (fluid.viscosity * line_area(s)))
    return pump_pressure(s, fluid, q, stagnation) - loss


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


def line_modulus(fluid: Fluid, k: dict, state, p0):
    """The oil's effective modulus (Pa) in a line at its mean pressure (the mean of its ends', with
    source pressure ``p0``; :func:`fcsjax.physics.components.line.mean_pressure`), entrained air
    included (:func:`fcsjax.physics.components.fluid.bulk_modulus`): the capacitance of a line whose
    modulus follows its pressure (the systems' ``line_modulus="local"``), where ``k``'s is taken at the
    line's nominal pressure."""
    return fluid_model.bulk_modulus(fluid, line.mean_pressure(k, state, p0))


# --------------------------------------------------------------------------------------------------
# Pump spin-down and accumulator (systems built with accumulator=True)
# --------------------------------------------------------------------------------------------------


def spin_down(s: Supply, t, t_loss):
    """Fraction (0..1) of the pump's pressure above return lost at ``t`` after a loss at ``t_loss``:
    1 - exp(-(t - t_loss) / spin_down_time), 0 before the loss."""
    return 1.0 - jnp.exp(-jnp.maximum(t - t_loss, 0.0) / s.spin_down_time)


def pump_delivery(s: Supply, fluid: Fluid, setting, p_outlet):
    """Flow (m^3/s) the pump delivers into its outlet node at pressure ``p_outlet`` (Pa) with its
    pressure setting at ``setting`` (Pa): ``pump_conductance`` per Pa below the setting (the
    compensator's droop), none the other way (its outlet check valve; the corner rounded over the
    fluid's laminar transition)."""
    return s.pump_conductance * smooth_relu(setting - p_outlet, fluid.laminar_transition)


def gas_volume(s: Supply, fluid: Fluid, p):
    """Gas volume (m^3) of the accumulator at gauge pressure ``p`` (Pa): ``accumulator_volume``
    (P0 / P)^(1/n), P0 and P absolute, p V^n = const; all gas (no oil) at and below the precharge."""
    p0, p_abs = _absolute(s, fluid, p)
    return s.accumulator_volume * (p0 / p_abs) ** (1.0 / s.polytropic_exponent)


def _absolute(s: Supply, fluid: Fluid, p):
    """(precharge, gas pressure) absolute (Pa): the gas's at least the precharge."""
    p0 = s.precharge + fluid.atmospheric_pressure
    return p0, jnp.maximum(p + fluid.atmospheric_pressure, p0)


def outlet_compliance(s: Supply, fluid: Fluid, p):
    """dV/dp (m^3/Pa) of the outlet node at gauge pressure ``p``: its oil, ``outlet_volume`` / beta,
    and the accumulator's gas, -dV_gas/dp = V_gas / (n P), switched in (cubic smoothstep) over the
    ``PRECHARGE_BAND`` above the precharge, below which the accumulator is empty of oil."""
    gate = smoothstep((p - s.precharge) / (PRECHARGE_BAND * s.precharge))
    gas = gas_volume(s, fluid, p) / (s.polytropic_exponent * _absolute(s, fluid, p)[1])
    return s.outlet_volume / fluid_model.bulk_modulus(fluid, p) + gate * gas


def outlet_rate(s: Supply, fluid: Fluid, p_outlet, q_pump, q_line):
    """dp_outlet/dt (Pa/s) of the node: the pump's flow ``q_pump`` in, the line's ``q_line`` out."""
    return (q_pump - q_line) / outlet_compliance(s, fluid, p_outlet)


# --------------------------------------------------------------------------------------------------
# How many modes the lines need (host-side: the count is a structural setting)
# --------------------------------------------------------------------------------------------------


def modes_for(s: Supply, fluid: Fluid, band=line.F_MAX) -> int:
    """The fewest quarter-wave modes that both of this system's lines need to stay within the default
    accuracy of the exact line up to ``band`` (Hz) (:func:`fcsjax.physics.components.line.modes_for`),
    each line's oil modulus at its nominal pressure (entrained air included): the pressure line's at
    the pump's, the return line's at the return's. Concrete parameters only."""
    need = []
    for length, diameter, p in ((s.line_length, s.line_diameter, s.pressure),
                                (s.return_line_length, s.return_line_diameter, s.return_pressure)):
        beta = float(fluid_model.bulk_modulus(fluid, p))
        need.append(line.modes_for(length, diameter, fluid.density, fluid.viscosity, beta, band))
    return max(need)
