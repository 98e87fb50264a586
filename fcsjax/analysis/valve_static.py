"""Steady states of the EHSV equations under the static acceptance tests of a servovalve (SAE ARP490).

Every servovalve is bench-tested before it goes on an actuator. The current is swept slowly, so each
point of a test curve is a steady state of the valve's own equations (:mod:`fcsjax.physics.components.ehsv`)
under that test's boundary conditions. This module computes those steady states, vmapped over a
curve's points and differentiable (the fit of :mod:`identification.valve` takes ``jax.jacfwd`` of
them), and the acceptance figures the standard derives from the curves.

First stage and pilot stage at rest (omega = 0, v_v = 0, every rate of eq. 7 and 9 zero)::

    pilot:   Q_p = Kqp(dP) r theta - Kcp P_Lp = 0        spool:  Av P_Lp + F_stop(x_v) = 0
    torque:  Kt (i + i_bias) = (r + b) Kf ((r + b) theta + x_v)

Off the end stops F_stop = 0, so P_Lp = 0, theta = 0 and ``x_v = x0 = Ks (i + i_bias)`` with the
static gain ``Ks = Kt / ((r + b) Kf)``. Beyond the stroke s the stop's force ``-k pen(x_v - s)`` holds
the spool, P_Lp = k pen / Av and theta = Kcp P_Lp / (Kqp r), and the torque balance becomes
``x0 = x_v + C pen(x_v - s)`` with ``C = (r + b) Kcp k / (Av Kqp(dP) r)``. The stop's penetration is
:func:`fcsjax.physics.smooth.contact_depth` of width ``w = 0.02 s`` (quadratic ``d^2 / 2w`` up to ``w``,
linear beyond), so with the excess ``e = |x0| - s`` the penetration depth solves a quadratic or a
linear equation in closed form: ``d = 2e / (1 + sqrt(1 + 2 C e / w))`` while ``d < w``, else
``d = (e + C w / 2) / (1 + C)``; ``x_v = sign(x0) (s + d)``. (For the default valve C ~ 1e5: the stop
is all but rigid.) The tests check this against scipy's root finder on the five rate equations.

Second stage: the four metering paths ``P->A, A->T, P->B, B->T`` of :func:`ehsv.metering_areas`
through :func:`fcsjax.physics.smooth.orifice_flow` (the same laminar transition as the plant), plus the
always-open pilot path ``P->T`` (:func:`ehsv.pilot_leak_flow`). The tests' boundary conditions:

- no-load flow (flow gain, and flow versus valve pressure drop): the control ports are joined through
  the flow meter, ``P_A = P_B = P_j``; continuity ``Q_PA - Q_AT = Q_L = Q_BT - Q_PB``, i.e.
  ``Q_PA + Q_PB = Q_AT + Q_BT`` fixes the one junction pressure P_j, at supply ``P_s = P_r + dP_v``;
- blocked ports (pressure gain, internal leakage): ``Q_PA = Q_AT`` fixes P_A and ``Q_PB = Q_BT`` fixes
  P_B; the load pressure is ``P_A - P_B`` and the internal leakage ``Q_PA + Q_PB + Q_PT`` (the bench's
  tare flow comes on top of it, see :mod:`identification.valve`).

Each of those pressures P lies between the return and the supply pressure; it is solved for in the
logit ``t`` of its fraction, ``P = P_r + (P_s - P_r) sigmoid(t)``, so that both drops, ``(P_s - P_r)
sigmoid(-t)`` and ``(P_s - P_r) sigmoid(t)``, are exact however close P comes to either end (a nearly
shut land), and the balance is written ``log Q_in(t) - log Q_out(t) = 0``: in the turbulent law that is
``log(a_in / a_out) - t / 2``, linear, so the closed form ``t = 2 log(a_in / a_out)`` starts a bracketed
Newton iteration (a Newton step where it stays inside the shrinking bracket, bisection otherwise) that
the laminar transition near the ends barely slows. It runs a fixed number of times on parameters held
constant (``stop_gradient``), and one last Newton step on the live parameters makes the derivatives
those of the implicit function, ``dt/dp = -(df/dp) / (df/dt)``, at the cost of one extra residual
(forward and reverse mode alike).

Derived figures (ARP490's definitions, computed from the model): the flow gain is the least-squares
slope of the no-load flow curve over a linear range about null (default +-50 % of rated current), the
rated flow the mean magnitude of the no-load flow at plus and minus rated current, the null leakage
the internal leakage at the null current (without the bench tare), and the pressure gain the average
slope of the blocked-port load pressure between -40 % and +40 % of supply pressure.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from fcsjax.physics.components import ehsv
from fcsjax.physics.params import Ehsv, Fluid
from fcsjax.physics.smooth import contact_depth, orifice_flow, signed_sqrt, smooth_relu

NEWTON_ITERATIONS = 8  # bracketed Newton steps of each pressure solve (machine precision after ~4)

# --------------------------------------------------------------------------------------------------
# First stage, pilot stage and spool at rest
# --------------------------------------------------------------------------------------------------


def _stop_width(e: Ehsv):
    return 0.02 * e.spool_stroke  # as ehsv.pilot_rates passes to hard_stop_force


def _pilot_gain(e: Ehsv, fluid: Fluid, dp_pilot):
    """Kqp at the pilot's pressure drop, exactly as :func:`ehsv.pilot_rates` computes it."""
    drop = smooth_relu(dp_pilot, fluid.laminar_transition)
    return e.pilot_flow_gain * signed_sqrt(drop, fluid.laminar_transition) / jnp.sqrt(e.pilot_reference_dp)


def spool_steady_state(e: Ehsv, fluid: Fluid, current, dp_pilot):
    """``(theta, x_v, p_lp)`` of the first stage, pilot stage and spool at rest at ``current`` (A) with
    the pressure drop ``dp_pilot`` (Pa, P - T) across the pilot stage (closed form, module docstring)."""
    x0 = ehsv.static_gain(e) * (current + e.null_bias)
    s, w = e.spool_stroke, _stop_width(e)
    rb, r = e.flapper_length + e.feedback_length, e.flapper_length
    gain = _pilot_gain(e, fluid, dp_pilot)
    c = rb * e.pilot_flow_pressure * e.stop_stiffness / (e.spool_area * gain * r)
    excess = jnp.abs(x0) - s
    inside = excess <= 0.0
    ex = jnp.where(inside, 0.0, excess)  # the safe branch: no sqrt of a negative, finite gradients
    quad = 2.0 * ex / (1.0 + jnp.sqrt(1.0 + 2.0 * c * ex / w))
    lin = (ex + 0.5 * c * w) / (1.0 + c)
    d = jnp.where(inside, 0.0, jnp.where(quad < w, quad, lin))
    sign = jnp.where(x0 < 0.0, -1.0, 1.0)
    x_v = jnp.where(inside, x0, sign * (s + d))
    pen = contact_depth(jnp.abs(x_v) - s, w)
    p_lp = sign * e.stop_stiffness * pen / e.spool_area
    theta = e.pilot_flow_pressure * p_lp / (gain * r)
    return theta, x_v, p_lp


def spool_position(e: Ehsv, fluid: Fluid, current, dp_pilot):
    """Steady spool position x_v (m) at ``current`` (A), pilot pressure drop ``dp_pilot`` (Pa)."""
    return spool_steady_state(e, fluid, current, dp_pilot)[1]


# --------------------------------------------------------------------------------------------------
# Pressure solves of the second stage
# --------------------------------------------------------------------------------------------------


def _flow(e: Ehsv, fluid: Fluid, area, dp):
    return orifice_flow(e.cd, area, dp, fluid.density, fluid.laminar_transition)


LOGIT_LIMIT = 700.0  # bracket of the pressure fraction's logit: sigmoid(+-700) is 1e-304 from an end


def _solve_falling(f, args, guess, iterations=None):
    """Root t of ``f(args, t)``, falling in t: bracketed Newton on ``[-LOGIT_LIMIT, LOGIT_LIMIT]`` with
    the parameters held constant (``stop_gradient(args)``), then one Newton step on the live ``args``,
    whose derivatives are then the implicit function's (module docstring)."""
    const = jax.lax.stop_gradient(args)
    g = lambda t: f(const, t)  # noqa: E731

    def body(_, carry):
        lo, hi, t = carry
        ft, dft = jax.jvp(g, (t,), (jnp.ones_like(t),))
        above = ft > 0.0  # the root is above t
        lo, hi = jnp.where(above, t, lo), jnp.where(above, hi, t)
        newton = t - ft / jnp.where(dft < 0.0, dft, -1.0)
        ok = (dft < 0.0) & (newton > lo) & (newton < hi)
        t_next = jnp.where(ok, newton, 0.5 * (lo + hi))
        return lo, hi, jnp.where(ft == 0.0, t, t_next)

    iterations = NEWTON_ITERATIONS if iterations is None else iterations
    t0 = jnp.clip(jax.lax.stop_gradient(guess), -0.99 * LOGIT_LIMIT, 0.99 * LOGIT_LIMIT)
    lim = jnp.full_like(t0, LOGIT_LIMIT)
    _, _, t = jax.lax.fori_loop(0, iterations, body, (-lim, lim, t0))
    ft, dft = jax.jvp(lambda v: f(args, v), (t,), (jnp.ones_like(t),))
    sloped = dft < 0.0  # no slope where both lands are shut: keep t
    return t - jnp.where(sloped, ft / jnp.where(sloped, dft, -1.0), 0.0)


def _drops(dp, t):
    """Pressure drops (in, out) across two orifices in series that share ``dp``, at the logit ``t`` of
    the intermediate pressure's fraction: ``dp sigmoid(-t)`` and ``dp sigmoid(t)``, both exact near 0."""
    return dp * jax.nn.sigmoid(-t), dp * jax.nn.sigmoid(t)


def _log(q):
    return jnp.log(jnp.maximum(q, 1e-300))  # a land shut to below 1e-300: its flow is floored


def _logit_guess(a_in, a_out):
    """Turbulent closed form of the logit: ``2 log(a_in / a_out)``."""
    return 2.0 * (_log(a_in) - _log(a_out))


def _junction_residual(args, t):
    e, fluid, (a_pa, a_at, a_pb, a_bt), dp = args
    d_in, d_out = _drops(dp, t)
    return _log(_flow(e, fluid, a_pa + a_pb, d_in)) - _log(_flow(e, fluid, a_at + a_bt, d_out))


def _port_residual(args, t):
    e, fluid, (a_in, a_out), dp = args
    d_in, d_out = _drops(dp, t)
    return _log(_flow(e, fluid, a_in, d_in)) - _log(_flow(e, fluid, a_out, d_out))


def _junction_logit(e: Ehsv, fluid: Fluid, areas, dp):
    a_pa, a_at, a_pb, a_bt = areas
    return _solve_falling(_junction_residual, (e, fluid, areas, dp), _logit_guess(a_pa + a_pb, a_at + a_bt))


def _port_logits(e: Ehsv, fluid: Fluid, areas, dp):
    a_pa, a_at, a_pb, a_bt = areas
    t_a = _solve_falling(_port_residual, (e, fluid, (a_pa, a_at), dp), _logit_guess(a_pa, a_at))
    t_b = _solve_falling(_port_residual, (e, fluid, (a_pb, a_bt), dp), _logit_guess(a_pb, a_bt))
    return t_a, t_b


def junction_pressure(e: Ehsv, fluid: Fluid, x_v, p_s, p_r):
    """Pressure (Pa) of the joined control ports of the no-load flow test: Q_PA + Q_PB = Q_AT + Q_BT."""
    t = _junction_logit(e, fluid, ehsv.metering_areas(e, x_v), p_s - p_r)
    return p_r + (p_s - p_r) * jax.nn.sigmoid(t)


def blocked_port_pressures(e: Ehsv, fluid: Fluid, x_v, p_s, p_r):
    """``(P_A, P_B)`` (Pa) with both control ports blocked: Q_PA = Q_AT and Q_PB = Q_BT."""
    t_a, t_b = _port_logits(e, fluid, ehsv.metering_areas(e, x_v), p_s - p_r)
    return p_r + (p_s - p_r) * jax.nn.sigmoid(t_a), p_r + (p_s - p_r) * jax.nn.sigmoid(t_b)


# --------------------------------------------------------------------------------------------------
# The four tests, one point each and vmapped over a curve
# --------------------------------------------------------------------------------------------------


def no_load_flow(e: Ehsv, fluid: Fluid, current, valve_dp, p_r=0.0):
    """Control flow Q_L (m^3/s, + from A to B through the meter) at ``current`` (A) with the ports joined
    and the valve pressure drop ``valve_dp`` = P_s - P_r (Pa) across the valve and its pilot stage."""
    x_v = spool_position(e, fluid, current, valve_dp)
    areas = ehsv.metering_areas(e, x_v)
    d_in, d_out = _drops(valve_dp, _junction_logit(e, fluid, areas, valve_dp))
    return _flow(e, fluid, areas[0], d_in) - _flow(e, fluid, areas[1], d_out)


def blocked_ports(e: Ehsv, fluid: Fluid, current, p_s, p_r=0.0):
    """``(load_pressure, internal_leakage)`` with the ports blocked at ``current`` (A): P_A - P_B (Pa) and
    the flow from supply to return Q_PA + Q_PB + Q_PT (m^3/s, without any bench tare)."""
    dp = p_s - p_r
    x_v = spool_position(e, fluid, current, dp)
    areas = ehsv.metering_areas(e, x_v)
    t_a, t_b = _port_logits(e, fluid, areas, dp)
    load = dp * (jax.nn.sigmoid(t_a) - jax.nn.sigmoid(t_b))
    leak = _flow(e, fluid, areas[0], dp * jax.nn.sigmoid(-t_a)) + _flow(e, fluid, areas[2], dp * jax.nn.sigmoid(-t_b)) \
        + ehsv.pilot_leak_flow(e, fluid, p_s, p_r)
    return load, leak


def flow_gain_curve(e: Ehsv, fluid: Fluid, currents, valve_dp, p_r=0.0):
    """No-load flow (m^3/s) at each of ``currents`` (A), valve drop ``valve_dp`` (Pa)."""
    return jax.vmap(lambda i: no_load_flow(e, fluid, i, valve_dp, p_r))(currents)


def pressure_gain_curve(e: Ehsv, fluid: Fluid, currents, p_s, p_r=0.0):
    """Blocked-port load pressure P_A - P_B (Pa) at each of ``currents`` (A), supply ``p_s`` (Pa)."""
    return jax.vmap(lambda i: blocked_ports(e, fluid, i, p_s, p_r)[0])(currents)


def internal_leakage_curve(e: Ehsv, fluid: Fluid, currents, p_s, p_r=0.0):
    """Blocked-port internal leakage Q_PA + Q_PB + Q_PT (m^3/s) at each of ``currents`` (A)."""
    return jax.vmap(lambda i: blocked_ports(e, fluid, i, p_s, p_r)[1])(currents)


def flow_vs_pressure_drop_curve(e: Ehsv, fluid: Fluid, current, valve_dps, p_r=0.0):
    """No-load flow (m^3/s) at one ``current`` (A, rated in the standard test) for each valve drop (Pa)."""
    return jax.vmap(lambda dp: no_load_flow(e, fluid, current, dp, p_r))(valve_dps)


# --------------------------------------------------------------------------------------------------
# Acceptance figures
# --------------------------------------------------------------------------------------------------


def null_current(e: Ehsv):
    """Current (A) that centres the spool, x_v = 0: -null_bias (the lands are symmetric)."""
    return -e.null_bias


def flow_gain(e: Ehsv, fluid: Fluid, valve_dp, p_r=0.0, linear_range=0.5, points=201):
    """Flow gain about null (m^3/s per A): least-squares slope of the no-load flow over the currents
    within ``linear_range`` x rated current of the null current."""
    i = null_current(e) + linear_range * e.rated_current * jnp.linspace(-1.0, 1.0, points)
    q = flow_gain_curve(e, fluid, i, valve_dp, p_r)
    di, dq = i - jnp.mean(i), q - jnp.mean(q)
    return jnp.sum(di * dq) / jnp.sum(di * di)


def rated_flow(e: Ehsv, fluid: Fluid, valve_dp, p_r=0.0):
    """Rated flow (m^3/s): mean magnitude of the no-load flow at plus and minus rated current."""
    q = flow_gain_curve(e, fluid, jnp.stack([e.rated_current, -e.rated_current]), valve_dp, p_r)
    return 0.5 * jnp.sum(jnp.abs(q))


def null_leakage(e: Ehsv, fluid: Fluid, p_s, p_r=0.0):
    """Internal leakage (m^3/s) at the null current, ports blocked, without the bench tare."""
    return blocked_ports(e, fluid, null_current(e), p_s, p_r)[1]


def _current_at_load_pressure(e: Ehsv, fluid: Fluid, target, p_s, p_r, iterations=60):
    """Current (A) at which the blocked-port load pressure is ``target`` (Pa): bisection over twice the
    rated range about null (the load pressure rises monotonically with current), then a live Newton step."""
    i0, span = null_current(e), 2.0 * e.rated_current
    lo, hi = i0 - span, i0 + span

    def body(_, c):
        lo, hi = c
        mid = 0.5 * (lo + hi)
        below = blocked_ports(e, fluid, mid, p_s, p_r)[0] < target
        return jnp.where(below, mid, lo), jnp.where(below, hi, mid)

    lo, hi = jax.lax.stop_gradient(jax.lax.fori_loop(0, iterations, body, (lo, hi)))
    i = 0.5 * (lo + hi)
    # one live Newton step: the derivatives of the implicit function P_L(i) = target
    p, dp = jax.jvp(lambda c: blocked_ports(e, fluid, c, p_s, p_r)[0], (i,), (jnp.ones_like(i),))
    return i - (p - target) / jnp.where(dp > 0.0, dp, jnp.inf)


def pressure_gain(e: Ehsv, fluid: Fluid, p_s, p_r=0.0, fraction=0.4):
    """Pressure gain (Pa per A): the average slope of the load pressure between -``fraction`` and
    +``fraction`` of the supply pressure (ARP490: 40 %)."""
    lo = _current_at_load_pressure(e, fluid, -fraction * p_s, p_s, p_r)
    hi = _current_at_load_pressure(e, fluid, fraction * p_s, p_s, p_r)
    return 2.0 * fraction * p_s / (hi - lo)
