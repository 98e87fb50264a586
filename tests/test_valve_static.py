"""Steady states of the EHSV under the static acceptance tests (fcsjax.analysis.valve_static), checked against
independent scipy solves of the same equations, finite differences and numpy figures."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import optimize

from fcsjax.analysis import valve_static as vs
from fcsjax.physics.components import ehsv
from fcsjax.physics.params import Ehsv, Fluid
from fcsjax.physics.smooth import orifice_flow

PSI = 6894.757293168361
FL = Fluid()
E = Ehsv(lap=2e-6, radial_clearance=4e-6, pilot_leak_area=3e-8, null_bias=3e-4)


def _q(e, area, dp):
    return float(orifice_flow(e.cd, area, dp, FL.density, FL.laminar_transition))


@pytest.mark.parametrize("current", [0.004, -0.009, 0.0125, 0.02, -0.03])
def test_spool_steady_state_matches_scipy_root_of_the_rate_equations(current):
    e, dp = Ehsv(), 3000 * PSI  # the default valve reaches its 0.3 mm stroke above 12 mA
    theta, x_v, p_lp = (float(v) for v in vs.spool_steady_state(e, FL, current, dp))
    ks = float(ehsv.static_gain(e))
    scale = np.array([1e-3, 1.0, 1e-4, 1e-3, 1e6])  # theta, omega, x_v, v_v, p_lp

    def rates(z):
        th, om, xv, vv, pl = z * scale
        dth, dom = ehsv.first_stage_rates(e, th, om, xv, current)
        dxv, dvv, dpl = ehsv.pilot_rates(e, FL, th, xv, vv, pl, dp, 0.0)
        return np.array([float(dth), float(dom) * 1e-6, float(dxv), float(dvv) * 1e-3, float(dpl) * 1e-12])

    x_guess = np.clip(ks * current, -3.0003e-4, 3.0003e-4)  # just into the stop where it is reached
    guess = np.array([0.0, 0.0, x_guess, 0.0, 0.0]) / scale
    sol = optimize.root(rates, guess, method="lm", options=dict(xtol=1e-15, ftol=1e-15, maxiter=20000))
    assert np.max(np.abs(rates(sol.x))) < 1e-9, sol.message
    th_s, _, xv_s, _, pl_s = sol.x * scale
    assert x_v == pytest.approx(xv_s, rel=1e-8, abs=1e-13)
    assert p_lp == pytest.approx(pl_s, rel=1e-6, abs=1.0)
    assert theta == pytest.approx(th_s, rel=1e-6, abs=1e-12)
    if abs(ks * current) < e.spool_stroke:
        assert x_v == pytest.approx(ks * current)  # off the stops: x_v = Ks (i + i_bias)
    else:
        assert abs(x_v) == pytest.approx(e.spool_stroke, rel=1e-3) and abs(x_v) > e.spool_stroke


@pytest.mark.parametrize("current", [0.0, 2e-4, -6e-4, 0.002, 0.009, -0.02])
def test_blocked_port_pressures_match_brentq(current):
    p_s, p_r = 3000 * PSI, 20 * PSI
    x_v = float(vs.spool_position(E, FL, current, p_s - p_r))
    a_pa, a_at, a_pb, a_bt = (float(a) for a in ehsv.metering_areas(E, x_v))
    p_a, p_b = (float(v) for v in vs.blocked_port_pressures(E, FL, x_v, p_s, p_r))
    ref = [optimize.brentq(lambda p, ai=ai, ao=ao: _q(E, ai, p_s - p) - _q(E, ao, p - p_r), p_r, p_s, xtol=1e-9,
                           rtol=1e-15) for ai, ao in ((a_pa, a_at), (a_pb, a_bt))]
    assert p_a == pytest.approx(ref[0], rel=1e-9, abs=1e-3)
    assert p_b == pytest.approx(ref[1], rel=1e-9, abs=1e-3)
    load, leak = (float(v) for v in vs.blocked_ports(E, FL, current, p_s, p_r))
    pilot = float(ehsv.pilot_leak_flow(E, FL, p_s, p_r))
    assert load == pytest.approx(ref[0] - ref[1], rel=1e-8, abs=1e-2)
    assert leak == pytest.approx(_q(E, a_pa, p_s - ref[0]) + _q(E, a_pb, p_s - ref[1]) + pilot, rel=1e-8)
    # the leakage through each port's inlet land equals its outlet land's flow (blocked port)
    assert _q(E, a_at, ref[0] - p_r) == pytest.approx(_q(E, a_pa, p_s - ref[0]), rel=1e-7, abs=1e-15)


@pytest.mark.parametrize("current", [0.0, 3e-4, -0.001, 0.008, -0.02])
def test_no_load_flow_matches_brentq_on_the_junction(current):
    dp, p_r = 1000 * PSI, 0.0
    x_v = float(vs.spool_position(E, FL, current, dp))
    a_pa, a_at, a_pb, a_bt = (float(a) for a in ehsv.metering_areas(E, x_v))

    def balance(p):
        return _q(E, a_pa, dp - p) + _q(E, a_pb, dp - p) - _q(E, a_at, p) - _q(E, a_bt, p)

    p_j = optimize.brentq(balance, p_r, dp, xtol=1e-9, rtol=1e-15)
    assert float(vs.junction_pressure(E, FL, x_v, dp, p_r)) == pytest.approx(p_j, rel=1e-9)
    q_ref = _q(E, a_pa, dp - p_j) - _q(E, a_at, p_j)
    assert _q(E, a_bt, p_j) - _q(E, a_pb, dp - p_j) == pytest.approx(q_ref, rel=1e-9, abs=1e-15)  # continuity
    assert float(vs.no_load_flow(E, FL, current, dp, p_r)) == pytest.approx(q_ref, rel=1e-9, abs=1e-15)


def test_curve_gradients_match_finite_differences():
    names = ("area_gradient", "lap", "radial_clearance", "null_bias", "pilot_leak_area")
    x0 = np.array([getattr(E, n) for n in names])
    i = jnp.linspace(-0.004, 0.004, 9)

    @jax.jit
    def curves(x):
        e = dataclasses.replace(E, **dict(zip(names, x)))
        return jnp.concatenate([vs.flow_gain_curve(e, FL, i, 1000 * PSI) * 1e4,
                                vs.pressure_gain_curve(e, FL, i, 3000 * PSI) * 1e-7,
                                vs.internal_leakage_curve(e, FL, i, 3000 * PSI) * 1e5,
                                vs.pressure_gain(e, FL, 3000 * PSI)[None] * 1e-10])

    jac = np.asarray(jax.jacfwd(curves)(jnp.asarray(x0)))
    rev = np.asarray(jax.jacrev(curves)(jnp.asarray(x0)))
    assert np.allclose(jac, rev, rtol=1e-7, atol=1e-9 * np.max(np.abs(jac)))  # forward = reverse mode
    for k in range(len(names)):
        h = 1e-5 * max(abs(x0[k]), 1e-7)
        xp, xm = x0.copy(), x0.copy()
        xp[k] += h
        xm[k] -= h
        fd = (np.asarray(curves(jnp.asarray(xp))) - np.asarray(curves(jnp.asarray(xm)))) / (2 * h)
        scale = np.max(np.abs(fd)) + 1e-30
        assert np.allclose(jac[:, k], fd, rtol=1e-5, atol=1e-6 * scale), names[k]


def test_figures_match_numpy_on_dense_model_curves():
    e = dataclasses.replace(E, rated_current=0.02, torque_constant=0.25e-3 / 0.02 * 0.02 * 4000)
    dp, p_s = 1000 * PSI, 3000 * PSI
    i = np.linspace(-0.02, 0.02, 4001)
    q = np.asarray(vs.flow_gain_curve(e, FL, jnp.asarray(i), dp))
    m = np.abs(i + e.null_bias) <= 0.5 * e.rated_current
    assert float(vs.flow_gain(e, FL, dp)) == pytest.approx(np.polyfit(i[m], q[m], 1)[0], rel=2e-3)
    assert float(vs.rated_flow(e, FL, dp)) == pytest.approx(0.5 * (abs(q[-1]) + abs(q[0])), rel=1e-12)
    j = np.linspace(-0.002, 0.002, 8001)
    pl = np.asarray(vs.pressure_gain_curve(e, FL, jnp.asarray(j), p_s))
    lo, hi = np.interp([-0.4 * p_s, 0.4 * p_s], pl, j)
    assert float(vs.pressure_gain(e, FL, p_s)) == pytest.approx(0.8 * p_s / (hi - lo), rel=1e-4)
    leak = np.asarray(vs.internal_leakage_curve(e, FL, jnp.asarray(j), p_s))
    assert float(vs.null_leakage(e, FL, p_s)) == pytest.approx(leak.max(), rel=1e-4)
    assert j[np.argmax(leak)] == pytest.approx(-e.null_bias, abs=1e-6)
