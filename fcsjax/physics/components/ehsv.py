"""Two-stage electro-hydraulic servovalve: torque motor, flapper-nozzle pilot, four-way spool.

First stage (eq. 7-8, Kan = 0, the flapper's pressure torque r P_Lp A_N neglected as in the paper):
    Ja theta'' = Kt (i + i_bias) - (r + b) Kf ((r + b) theta + x_v) - Ba theta'
Pilot stage (eq. 9): flapper displacement x_f = r theta drives the flow to the spool ends
    Q_p = Kqp x_f - Kcp P_Lp,  dP_Lp/dt = K_h (Q_p - Av dx_v/dt),  Mv x_v'' = Av P_Lp
which is exactly x_v / x_f = (Kqp/Av) / (s (s^2/w_hp^2 + 2 d_hp s/w_hp + 1)) with
w_hp^2 = K_h Av^2 / Mv and d_hp = w_hp Kcp Mv / (2 Av^2). Kqp scales with the square root of the pilot
pressure drop, so the pilot stage stops working when the hydraulic pressure is lost.

What the paper's w_hp = 501.3 rad/s (79.8 Hz, eq. 16) is taken to be. Eq. (9) derives w_hp from the
spool-end volume's oil: K_h = 2 beta / V0p. A real valve's spool ends hold 0.1-1 cm^3; at 1.4 GPa
that puts the resonance at 1.4-4.4 kHz (0.5 cm^3: 1.37 kHz), and the paper's 79.8 Hz would need
147 cm^3, a volume no servovalve has, which made the valve itself oscillate below 0.75 GPa (aerated
oil) when it was modelled that way. So the block is the paper's eq. (9) with its *stated* natural
frequency ``pilot_natural_frequency`` and the physical flow-pressure coefficient Kcp, as a data
sheet's frequency response of the pilot stage gives them (nozzle back-pressure dynamics, flow forces
and the spool's end chambers together), with K_h = Mv w_hp^2 / Av^2: it does not change with the
fluid's bulk modulus or air content. The physical spool-end compliance would sit at 0.5-1.4 kHz from
0.2 to 1.4 GPa, far above the 0-300 Hz band of the model, where leaving it out changes nothing.
Second stage (Fig. 3-12, 3-13): four metering orifices P->A, B->T, P->B, A->T whose areas are
w c softplus(opening / c), c = c_r / ln 2, plus the always-open pilot path P->T. Far open that is
w x; at null each land leaks the area w c_r of a radial clearance c_r, and its area still grows at
w / 2 per metre of spool, so the load flow gain at null is the nominal one, as a critically lapped
valve's is (Merritt sec. 5.4: clearance adds leakage and lowers the pressure gain, not the null flow
gain). The earlier form w sqrt(opening^2 + c_r^2) had zero slope at null: its flow gain there was a
tenth of the nominal, a dead band no acceptance test would pass.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from fcsjax.physics.params import Ehsv, Fluid
from fcsjax.physics.smooth import hard_stop_force, orifice_flow, signed_sqrt, smooth_relu


def natural_frequency_pilot(e: Ehsv):
    """w_hp (rad/s) of eq. (9): the stated ``pilot_natural_frequency``."""
    return e.pilot_natural_frequency


def pilot_stiffness(e: Ehsv):
    """K_h (Pa per m^3) of the spool ends in eq. (9): Mv w_hp^2 / Av^2 (2 beta / V0p for a fluid volume)."""
    return e.spool_mass * e.pilot_natural_frequency**2 / e.spool_area**2


def damping_ratio_pilot(e: Ehsv):
    """d_hp of eq. (9): w_hp Kcp Mv / (2 Av^2)."""
    return natural_frequency_pilot(e) * e.pilot_flow_pressure * e.spool_mass / (2.0 * e.spool_area**2)


def static_gain(e: Ehsv):
    """Spool displacement per unit current in steady state, m/A: Kt / ((r + b) Kf)."""
    return e.torque_constant / ((e.flapper_length + e.feedback_length) * e.feedback_spring)


def first_stage_rates(e: Ehsv, theta, omega, x_v, current):
    """(d theta/dt, d omega/dt) of the armature and flapper (eq. 7)."""
    rb = e.flapper_length + e.feedback_length
    torque = (
        e.torque_constant * (current + e.null_bias)
        - rb * e.feedback_spring * (rb * theta + x_v)
        - e.armature_damping * omega
    )
    return omega, torque / e.armature_inertia


def pilot_rates(e: Ehsv, fluid: Fluid, theta, x_v, v_v, p_lp, dp_pilot, jam):
    """(dx_v/dt, dv_v/dt, dP_Lp/dt) of the pilot stage and spool (eq. 9), with spool end stops.

    ``dp_pilot`` is the pressure drop available to the pilot stage (P - T), ``jam`` (0..1) freezes
    the spool: its position stops changing and its velocity decays with ``jam_time_constant``.
    """
    x_f = e.flapper_length * theta
    # Flow gain of a nozzle-flapper scales with sqrt(supply drop); regularised so it is finite at 0.
    drop = smooth_relu(dp_pilot, fluid.laminar_transition)
    gain = e.pilot_flow_gain * signed_sqrt(drop, fluid.laminar_transition) / jnp.sqrt(e.pilot_reference_dp)
    q_p = gain * x_f - e.pilot_flow_pressure * p_lp
    dp_lp = pilot_stiffness(e) * (q_p - e.spool_area * v_v)
    force = e.spool_area * p_lp + hard_stop_force(
        x_v, v_v, -e.spool_stroke, e.spool_stroke, e.stop_stiffness, e.stop_damping, 0.02 * e.spool_stroke
    )
    free = 1.0 - jam
    return free * v_v, free * force / e.spool_mass - jam * v_v / e.jam_time_constant, dp_lp


def land_width(e: Ehsv):
    """Width c (m) of the rounded corner of a land's area: c_r / ln 2, floored at 1e-4 of the stroke."""
    return jnp.maximum(e.radial_clearance / jnp.log(2.0), 1e-4 * e.spool_stroke)


def land_area(e: Ehsv, opening):
    """Area (m^2) of one metering land open by ``opening`` (m; negative: covered)."""
    c = land_width(e)
    return e.area_gradient * c * jax.nn.softplus(opening / c)


def metering_areas(e: Ehsv, x_v):
    """Areas (m^2) of the paths P->A, A->T, P->B, B->T at spool position ``x_v`` (m), + x_v opens P->A."""
    return land_area(e, x_v - e.lap), land_area(e, -x_v - e.lap), land_area(e, -x_v - e.lap), land_area(e, x_v - e.lap)


def rated_flow(e: Ehsv, fluid: Fluid, valve_dp):
    """No-load flow (m^3/s) at rated current and total valve drop ``valve_dp`` (two lands in series)."""
    a = land_area(e, static_gain(e) * e.rated_current - e.lap)
    return e.cd * a * jnp.sqrt(2.0 / fluid.density * valve_dp / 2.0)


def pilot_leak_flow(e: Ehsv, fluid: Fluid, p_p, p_t):
    """Flow (m^3/s) of the always-open pilot path P->T."""
    return orifice_flow(e.cd, e.pilot_leak_area, p_p - p_t, fluid.density, fluid.laminar_transition)
