"""The closed active-active loop: trim, sampled-data behaviour, scipy cross-check, exact linearisation.

Every simulation here has the structure of :func:`fcsjax.paper.step_case` (1.5 s, a command step and a
hinge-moment step), so the whole file compiles the closed loop once (and shares it with test_paper).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
import scipy.signal

import fcsjax
from fcsjax.paper import job as paper
from fcsjax.physics.params import as_arrays, replace
from fcsjax.physics.signals import Step
from fcsjax.solve.closed_loop import ClosedLoop, ClosedLoopInputs, simulate_closed_loop
from fcsjax.solve.linear import linearise, zoh
from fcsjax.solve.reference import scipy_closed_loop

DEG = np.pi / 180
LOOP = ClosedLoop()


@pytest.fixture(scope="module")
def params():
    return fcsjax.Params()


@pytest.fixture(scope="module")
def step15(params):
    return paper.step_case(params, 15.0)


@pytest.fixture(scope="module")
def lin(params):
    return linearise(params)


def test_trim_holds_the_commanded_position(params):
    """At a 5 deg command the trim has the ram at R sin(5 deg), the LVDT reading it, zero error and the
    plant at rest; its first samples stay there."""
    inputs = ClosedLoopInputs(theta_cmd=Step(0.0, 5 * DEG), hinge_moment=Step(0.0, 500.0))
    y, lane, ok = eqx.filter_jit(LOOP.trim)(as_arrays(params), as_arrays(inputs))
    assert bool(ok)
    x_cmd = 0.1 * np.sin(5 * DEG)
    np.testing.assert_allclose(np.asarray(y.plant.actuators.x_p), x_cmd, atol=1e-10)
    np.testing.assert_allclose(np.asarray(y.lvdt), x_cmd, atol=1e-12)
    np.testing.assert_allclose(np.asarray(lane.pid.error), 0.0, atol=1e-12)
    rates = LOOP.held.rates(0.0, y, as_arrays(params), fcsjax.solve.closed_loop.held_inputs(inputs, lane.current))
    scale = LOOP.held.scales(as_arrays(params))
    worst = max(float(jnp.max(jnp.abs(r / s))) for r, s in zip(jax.tree.leaves(rates), jax.tree.leaves(scale)))
    assert worst < 1e-6  # per second, relative to each state's scale
    # The surface under 500 N m sits behind the rams by the lugs' compliance: 500 / (2 K R^2 cos^2).
    a = params.actuator_1.attachment
    lag = 500.0 / (2 * a.lug_stiffness * (a.horn_radius * np.cos(5 * DEG)) ** 2)
    assert float(y.plant.surface.theta) == pytest.approx(5 * DEG - lag, rel=2e-3)


def test_step_is_rate_limited_and_force_free(step15):
    """The reference ramps by exactly 40 deg/s x 1 ms per sample; identical actuators share the load
    exactly, so the force fight is zero to rounding; the currents are held DAC codes."""
    tr, m = step15
    ref = np.rad2deg(np.asarray(tr.outputs["theta_ref"]))
    k0 = int(round(paper.T_STEP / LOOP.period))
    steps = np.diff(ref[k0 - 1:k0 + 300])
    np.testing.assert_allclose(steps[:-1], 0.04, rtol=0, atol=1e-9)
    assert np.max(np.abs(np.asarray(tr.outputs["force_fight"]))) < 1e-3  # N, against kN of lug force
    assert np.max(np.abs(np.asarray(tr.outputs["force_1"]))) > 1e3
    lsb = 2 * 0.012 / 2**12
    cur = np.asarray(tr.outputs["current_1"]) / lsb
    np.testing.assert_allclose(cur, np.round(cur), atol=1e-6)
    assert abs(m.final_deg - 15.0) < 0.05


def test_matches_scipy_radau(params):
    """The first 0.1 s of a step, against scipy's Radau (rtol 1e-8) driving the same sampled loop."""
    inputs = ClosedLoopInputs(theta_cmd=Step(0.01, 15 * DEG), hinge_moment=Step(0.01, 0.0))
    tr = simulate_closed_loop(params, inputs, paper.DURATION, config=paper.CONFIG).check()
    ts, theta, _, _ = scipy_closed_loop(params, inputs, 0.1, method="Radau", rtol=1e-8, atol=1e-8)
    ours = np.asarray(tr.outputs["theta_s"])[: ts.size]
    assert np.max(np.abs(theta)) > 2 * DEG  # it moved
    np.testing.assert_allclose(np.rad2deg(ours), np.rad2deg(theta), atol=2e-4)  # deg


def test_a_jump_inside_a_period_matches_scipy(params):
    """A hinge-moment step 0.5 ms into a period (not on a sample instant): the stepping loop ends a
    step just before it and starts the next just after; against scipy's Radau (rtol 1e-8) over 0.06 s."""
    inputs = ClosedLoopInputs(theta_cmd=Step(0.01, 2 * DEG), hinge_moment=Step(0.0125, 20_000.0))
    tr = simulate_closed_loop(params, inputs, paper.DURATION, config=paper.CONFIG).check()
    ts, theta, _, _ = scipy_closed_loop(params, inputs, 0.06, method="Radau", rtol=1e-8, atol=1e-8)
    ours = np.asarray(tr.outputs["theta_s"])[: ts.size]
    k = int(round(0.0125 / LOOP.period))
    # The load deflects the surface through the lugs at once (about 4e-3 deg), before the loop answers.
    assert np.rad2deg(theta[k + 1] - theta[k]) < -1e-3
    np.testing.assert_allclose(np.rad2deg(ours), np.rad2deg(theta), atol=2e-4)  # deg


def test_a_quiet_period_costs_one_step(params):
    """Held at its trim, each 1 ms period is one solver step: the step size carries over from period to
    period and a period tries a whole step first (a regression guard on the stepping loop's cost)."""
    inputs = ClosedLoopInputs(theta_cmd=Step(10.0, 0.0), hinge_moment=Step(10.0, 0.0))
    tr = simulate_closed_loop(params, inputs, paper.DURATION, config=paper.CONFIG).check()
    n = tr.ts.size
    assert n - 1 <= int(tr.num_steps) <= n + 5


def test_first_same_as_last_through_the_sample_instants(params, step15):
    """With ``ClosedLoop(fsal=True)`` a Rosenbrock step takes the field at its start from the step
    before, except after a jump: a sample instant's new current, also when the first step of a period
    is rejected and retried. The run is then the default's (fsal off) to rounding, step for step. (The
    loop had carried the retry's made_jump from the step before the instant: the stale field cost the
    main scenario 2689 steps against 2185.)"""
    a, _ = paper.step_case(params, 15.0, loop=ClosedLoop(fsal=True))
    b, _ = step15
    assert int(a.num_steps) == int(b.num_steps)
    np.testing.assert_allclose(np.asarray(a.outputs["theta_s"]), np.asarray(b.outputs["theta_s"]), rtol=0, atol=1e-12)


@pytest.mark.slow  # 101 s in a full run on 2 cores (2026-12-20)
def test_a_period_past_its_step_budget_fails_loudly(params):
    """With 2 steps allowed per period (set in the SolverConfig, as ``[solver] max_steps_per_sample``
    sets it), the command step's transient (about 10 per period) stops the run with max_steps_reached:
    the Trajectory says so, the samples after the stop are NaN (not zeros), check() raises, and the
    description names the time, the states and the setting to raise."""
    import dataclasses

    config = dataclasses.replace(paper.CONFIG, max_steps_per_sample=2)
    inputs = ClosedLoopInputs(theta_cmd=Step(0.01, 15 * DEG), hinge_moment=Step(0.01, 0.0))
    tr = simulate_closed_loop(params, inputs, 0.05, config=config)
    assert not bool(tr.ok)
    assert "max_steps" in tr.message
    with pytest.raises(RuntimeError, match="max_steps"):
        tr.check()
    theta = np.asarray(tr.outputs["theta_s"])
    stop = tr.failure_time()
    assert 0.01 <= stop < 0.05 and np.all(np.isnan(theta[np.asarray(tr.ts) > stop]))
    text = tr.describe_failure(ClosedLoop().held.scales(as_arrays(params)))
    assert f"stopped at t = {stop:.6g} s" in text and "max_steps_per_sample" in text
    assert "states furthest from their scale there" in text
    # The loop's own field still overrides the config's
    tr2 = simulate_closed_loop(params, inputs, 0.05, loop=ClosedLoop(max_steps_per_sample=2), config=paper.CONFIG)
    assert not bool(tr2.ok)


def test_zoh_matches_scipy():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(5, 5)), rng.normal(size=(5, 2))
    phi, gamma = zoh(jnp.asarray(a), jnp.asarray(b), 0.01)
    ad, bd, *_ = scipy.signal.cont2discrete((a, b, np.eye(5), np.zeros((5, 2))), 0.01, method="zoh")
    np.testing.assert_allclose(np.asarray(phi), ad, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(np.asarray(gamma), bd, rtol=1e-10, atol=1e-12)


def test_linearised_loop_is_stable_with_unit_dc_gain(lin):
    assert np.max(np.abs(np.linalg.eigvals(lin.Acl))) < 1.0
    dc = lin.closed_loop([1e-4])[0]
    assert abs(dc - 1.0) < 1e-3  # integral action: no steady error of the rams, rigid lugs at no load


def test_linearisation_predicts_a_small_step(params, lin):
    """A 0.05 deg step of the nonlinear loop against the discrete linear system's step response."""
    tr, _ = paper.step_case(params, 0.05)
    theta = np.asarray(tr.outputs["theta_s"])
    n = lin.Acl.shape[0]
    x, resp = np.zeros(n), []
    c = np.concatenate([lin.Cy[lin.output_names.index("theta_s")], np.zeros(n - lin.Cy.shape[1])])
    k0 = int(round(paper.T_STEP / LOOP.period))
    for _ in range(theta.size - k0):
        resp.append(c @ x)
        x = lin.Acl @ x + lin.Bcl * (0.05 * DEG)
    resp = np.asarray(resp)
    moved = theta[k0:] - theta[k0]
    assert np.max(np.abs(moved)) > 0.04 * DEG
    # Quantisation (16-bit LVDT: 1.8 um = 1e-3 deg) and the valve's nonlinearity bound the agreement.
    np.testing.assert_allclose(np.rad2deg(moved), np.rad2deg(resp), atol=2.5e-3)


def test_pilot_stage_frequency(lin):
    assert lin.pilot_natural_frequency_hz() == pytest.approx(79.8, abs=0.1)


def test_single_lane_loop_differs_from_symmetric(lin):
    """Breaking one lane (the other closed) is a different loop from breaking both: at low frequency
    lane 1 alone fights actuator 2 through the lugs, so its loop gain there is far lower."""
    f = np.array([0.2])
    assert abs(lin.loop(f, lane=0)[0]) < 0.5 * abs(lin.loop(f)[0])
    np.testing.assert_allclose(lin.loop(f, lane=0), lin.loop(f, lane=1), rtol=1e-6)  # identical actuators


def test_trim_beyond_the_integrator_clamp_is_reported(params):
    """A 0.1 mA valve null bias needs 0.1 mA from lane 1's integrator; clamped at 0.01 mA the loop has no
    steady state: the trim says so and the paper's step refuses to run from it."""
    p = replace(replace(params, "actuator_1.ehsv.null_bias", 1e-4), "actuator_1.controller.integrator_limit", 1e-5)
    inputs = paper.step_inputs(p, 1.0, 0.0)
    _, lane, ok = eqx.filter_jit(LOOP.trim)(as_arrays(p), as_arrays(inputs))
    assert not bool(ok)
    _, lane_ok, ok_default = eqx.filter_jit(LOOP.trim)(as_arrays(replace(p, "actuator_1.controller.integrator_limit",
                                                                         1.78e-3)), as_arrays(inputs))
    # the integrator holds exactly the bias (measured to machine precision)
    assert bool(ok_default) and float(lane_ok.pid.integrator[0]) == pytest.approx(-1e-4, rel=1e-9)
    with pytest.raises(RuntimeError, match="trim"):
        paper.step_case(p, 1.0)


# --------------------------------------------------------------------------------------------------
# One actuator's loop on the test rig (fcsjax.solve.closed_loop.rig_loop)
# --------------------------------------------------------------------------------------------------


def test_rig_loop_tracks_its_command_and_matches_scipy():
    """The rig under its actuator's own lane: from its trim at 1 deg, a 1 deg step of the command
    moves the ram to R sin 2 deg (within 0.1 % after 1 s), at the lane's rate limit, and the same
    sampled loop driven by scipy's Radau (rtol 1e-8) agrees over the first 0.1 s. (The loop is tuned
    for the surface: on the 50 kg rig it overshoots by about 9 % and the integrator settles slowly.)"""
    from fcsjax.physics.signals import Constant
    from fcsjax.solve.closed_loop import RigClosedLoopInputs, rig_loop

    loop = rig_loop()
    p = replace(fcsjax.RigParams(), "load.stiffness", 2e5)
    inputs = RigClosedLoopInputs(theta_cmd=Step(0.02, 2 * DEG, 1 * DEG), force=Constant(-500.0))
    tr = simulate_closed_loop(p, inputs, 1.0, loop=loop, config=paper.CONFIG).check()
    assert bool(tr.equilibrium_ok)
    o = {k: np.asarray(v) for k, v in tr.outputs.items()}
    r = float(p.actuator.controller.horn_radius)
    x1, x2 = r * np.sin(1 * DEG), r * np.sin(2 * DEG)
    assert o["xp_1"][0] == pytest.approx(x1, rel=1e-3)  # the trim holds the command against the load
    assert o["xp_1"][-1] == pytest.approx(x2, rel=1e-3)
    assert np.max(o["xp_1"]) < x2 + 0.15 * (x2 - x1)
    ramp = np.diff(np.rad2deg(o["theta_ref"]))
    assert np.max(ramp) == pytest.approx(40.0 * 1e-3, rel=1e-3)  # the lane's 40 deg/s rate limit
    assert {"lvdt_1", "error_1", "ram_cmd_1", "x_load"} <= set(o) and "lvdt_2" not in o
    ts, xp, _, _ = scipy_closed_loop(p, inputs, 0.1, method="Radau", rtol=1e-8, atol=1e-8, loop=loop)
    assert np.ptp(xp) > 0.5 * (x2 - x1)  # it moved
    np.testing.assert_allclose(o["xp_1"][: ts.size], xp, rtol=0, atol=2e-7)  # m
