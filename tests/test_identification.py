"""identification.fit: the parameter transform, the Gauss-Newton uncertainty, the fit's forward-mode
Jacobian against central differences, and (slow) fits of a synthetic rig record through the stiff
solver by Levenberg-Marquardt and optax's L-BFGS."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest

from fcsjax import Rig, RigInputs, RigParams
from fcsjax.physics.params import ParameterError, get, replace
from fcsjax.physics.signals import Chirp, Step, Sum
from fcsjax.solve.simulate import SolverConfig
from identification.fit import (
    Experiment,
    FitParameter,
    check_paths,
    covariance,
    fit,
    identifiability_report,
    simulate_experiment,
)


@pytest.mark.parametrize("lo, hi, x", [(1e8, 1e10, 1.4e9), (-0.01, 0.01, 0.003), (0.0, 1.0, 0.25)])
def test_transform_round_trip_and_bounds(lo, hi, x):
    fp = FitParameter("actuator.fluid.bulk_modulus", x, lo, hi)
    assert fp.log == (lo > 0)
    assert float(fp.to_x(fp.to_u(x))) == pytest.approx(x, rel=1e-12, abs=1e-15)
    for u in (-40.0, 40.0):  # any u maps inside the bounds
        assert lo - 1e-12 * abs(lo) <= float(fp.to_x(u)) <= hi + 1e-12 * abs(hi)  # to rounding


@pytest.mark.parametrize("initial, lo, hi, what", [(1.0, 2.0, 3.0, "not strictly inside"), (1.0, 3.0, 2.0, "lower < upper"),
                                                    (1.0, 0.0, math.inf, "finite")])
def test_fit_parameter_rejects_bad_bounds(initial, lo, hi, what):
    with pytest.raises(ValueError, match=what):
        FitParameter("x", initial, lo, hi)


def test_unknown_path_is_named():
    with pytest.raises(ParameterError, match="bulk_modulous"):
        check_paths(RigParams(), [FitParameter("actuator.fluid.bulk_modulous", 1.0, 0.5, 2.0)])


def test_covariance_of_a_linear_least_squares_problem():
    """For r = A x - y the Gauss-Newton covariance is exactly s^2 (A^T A)^-1."""
    rng = np.random.default_rng(3)
    a = rng.normal(size=(200, 3)) * np.array([1.0, 1e3, 1e-3])  # badly scaled columns
    x = np.array([2.0, 1e-3, 5e2])
    y = a @ x + 0.1 * rng.normal(size=200)
    est, *_ = np.linalg.lstsq(a, y, rcond=None)
    r = a @ est - y
    s2 = float(r @ r) / (200 - 3)
    cov, se, corr = covariance(a, est, s2)
    want = s2 * np.linalg.inv(a.T @ a)
    np.testing.assert_allclose(cov, want, rtol=1e-8)
    np.testing.assert_allclose(np.diag(corr), 1.0, rtol=1e-12)


def test_unseen_parameter_gets_an_infinite_standard_error():
    a = np.column_stack([np.linspace(0, 1, 50), np.zeros(50)])
    _, se, _ = covariance(a, np.array([1.0, 2.0]), 1.0)
    assert np.isinf(se[1]) and np.isfinite(se[0])
    lines = identifiability_report(["a", "b"], np.array([1.0, 2.0]), se, np.full((2, 2), np.nan))
    assert any("b is poorly determined" in ln for ln in lines)


def test_identifiability_names_correlated_pairs():
    corr = np.array([[1.0, 0.97, 0.1], [0.97, 1.0, 0.2], [0.1, 0.2, 1.0]])
    lines = identifiability_report(["a", "b", "c"], np.ones(3), np.full(3, 0.01), corr)
    assert len(lines) == 1 and "a and b are strongly correlated" in lines[0]


# --------------------------------------------------------------------------------------------------
# A synthetic bench record of the single-actuator rig, fitted through the solver (each compiles the
# forward-mode Jacobian of the simulation, one to two minutes on 2 cores).
# --------------------------------------------------------------------------------------------------

PATHS = ["actuator.fluid.bulk_modulus", "actuator.cylinder.internal_leak_area", "actuator.ehsv.area_gradient"]


def synthetic_record(seed, truth, ts, inputs, noise=0.01):
    tr = simulate_experiment(Experiment(Rig(), truth, inputs, ts, {}, {}), truth, SolverConfig(adjoint="forward"))
    rng = np.random.default_rng(seed)
    data, sigma = {}, {}
    for c in ("xp_1", "p_a_1", "p_b_1"):
        y = np.asarray(tr.outputs[c])
        sigma[c] = noise * float(np.ptp(y))
        data[c] = jnp.asarray(y + sigma[c] * rng.normal(size=y.shape))
    return data, sigma


@pytest.mark.slow
def test_fit_recovers_rig_parameters_from_30_percent_off():
    truth = replace(RigParams(), "load.stiffness", 2e6)
    ts = jnp.linspace(0.0, 0.3, 1201)
    inputs = RigInputs(current=Sum((Step(0.02, 1e-3), Chirp(amplitude=1.5e-3, f0=5.0, f1=300.0, duration=0.18,
                                                            start=0.1))))
    data, sigma = synthetic_record(1, truth, ts, inputs)
    fps = [FitParameter(p, 1.3 * get(truth, p), 0.2 * get(truth, p), 5 * get(truth, p)) for p in PATHS]
    res = fit([Experiment(Rig(), truth, inputs, ts, data, sigma, name="chirp")], fps, max_iterations=80)
    assert res.converged and res.cost_final < 0.2 * res.cost_initial
    assert res.residual_variance == pytest.approx(1.0, abs=0.1)  # fitted down to the noise
    for p, x, se in zip(PATHS, res.estimates, res.std_errors):
        tv = get(truth, p)
        assert abs(x - tv) <= 0.03 * tv, (p, x, tv)
        assert abs(x - tv) <= 3 * se, (p, x, tv, se)


@pytest.mark.slow
def test_standard_errors_match_the_spread_over_noise_seeds():
    """The Gauss-Newton standard errors against the actual scatter of the estimates over eight noise
    realisations of the same record: within a factor of 2 (the scatter of 8 is itself uncertain by
    about 25 %). The fits reuse one compiled program (same record structure)."""
    truth = replace(RigParams(), "load.stiffness", 2e6)
    ts = jnp.linspace(0.0, 0.3, 1201)  # as test_fit_recovers_rig_parameters_from_30_percent_off
    inputs = RigInputs(current=Sum((Step(0.02, 1e-3), Chirp(amplitude=1.5e-3, f0=5.0, f1=300.0, duration=0.18,
                                                            start=0.1))))
    fps = [FitParameter(p, 1.1 * get(truth, p), 0.2 * get(truth, p), 5 * get(truth, p)) for p in PATHS]
    estimates, ses = [], []
    for seed in range(10, 18):
        data, sigma = synthetic_record(seed, truth, ts, inputs)
        res = fit([Experiment(Rig(), truth, inputs, ts, data, sigma, name="chirp")], fps, max_iterations=40)
        assert res.converged, res.stopped
        estimates.append(res.estimates)
        ses.append(res.std_errors)
    spread = np.std(np.asarray(estimates), axis=0, ddof=1)
    se = np.mean(np.asarray(ses), axis=0)
    for p, a, b in zip(PATHS, spread, se):
        assert 0.5 < a / b < 2.0, (p, a, b)


def lm_and_lbfgs(ts, inputs, seed: int, start: float, max_iterations: int):
    """The rig record's truth and its fits from ``start`` times the truth by Levenberg-Marquardt and by
    optax's L-BFGS, with L-BFGS's way there printed (``-s``)."""
    truth = replace(RigParams(), "load.stiffness", 2e6)
    data, sigma = synthetic_record(seed, truth, ts, inputs)
    fps = [FitParameter(p, start * get(truth, p), 0.2 * get(truth, p), 5 * get(truth, p)) for p in PATHS]
    exps = [Experiment(Rig(), truth, inputs, ts, data, sigma, name="record")]
    lm = fit(exps, fps, max_iterations=max_iterations)
    bfgs = fit(exps, fps, method="lbfgs", max_iterations=max_iterations)
    print(f"L-BFGS: {bfgs.iterations} iterations, {bfgs.stopped}, cost {bfgs.cost_final:.6g} (LM {lm.cost_final:.6g}); "
          f"estimates / LM - 1: {bfgs.estimates / lm.estimates - 1}")
    return truth, lm, bfgs


@pytest.mark.slow
def test_optax_lbfgs_reaches_the_same_minimum_as_lm():
    """optax's L-BFGS on the record of test_fit_recovers_rig_parameters_from_30_percent_off: the same
    estimates as Levenberg-Marquardt to 0.1 %, within 3 % of the truth."""
    inputs = RigInputs(current=Sum((Step(0.02, 1e-3), Chirp(amplitude=1.5e-3, f0=5.0, f1=300.0, duration=0.18,
                                                            start=0.1))))
    truth, lm, bfgs = lm_and_lbfgs(jnp.linspace(0.0, 0.3, 1201), inputs, seed=1, start=1.3, max_iterations=80)
    assert bfgs.cost_final < 0.2 * bfgs.cost_initial
    np.testing.assert_allclose(bfgs.estimates, lm.estimates, rtol=1e-3)
    for p, x in zip(PATHS, bfgs.estimates):
        assert abs(x - get(truth, p)) <= 0.03 * get(truth, p), p


@pytest.mark.slow  # 293 s in a full run on 2 cores (2026-12-20)
def test_optax_lbfgs_reaches_lms_minimum_on_a_short_record():
    """The optax path in the default run: L-BFGS (zoom line search, gradients J^T r from forward mode)
    on a 0.08 s record of the rig reaches Levenberg-Marquardt's minimum, estimates to 1e-3 (measured
    1.4e-5 in 27 iterations; on the 0.3 s record, the slow test above, 7e-5 in 25)."""
    inputs = RigInputs(current=Sum((Step(0.01, 1e-3), Chirp(amplitude=1.5e-3, f0=20.0, f1=300.0, duration=0.05,
                                                            start=0.02))))
    _, lm, bfgs = lm_and_lbfgs(jnp.linspace(0.0, 0.08, 161), inputs, seed=3, start=1.2, max_iterations=60)
    assert lm.converged and bfgs.cost_final < 0.2 * bfgs.cost_initial
    assert bfgs.cost_final <= lm.cost_final * (1 + 1e-6) + 1e-6
    np.testing.assert_allclose(bfgs.estimates, lm.estimates, rtol=1e-3)


def test_sampled_signal_interpolates_a_logged_column():
    from fcsjax.physics.signals import Sampled

    s = Sampled(times=jnp.array([0.0, 0.1, 0.2]), values=jnp.array([0.0, 2e-3, -1e-3]))
    assert float(s(0.05)) == pytest.approx(1e-3) and float(s(0.15)) == pytest.approx(0.5e-3)
    assert float(s(-1.0)) == 0.0 and float(s(1.0)) == -1e-3  # held outside the record
    assert s.jump_times().shape == (0,)


# 65 s of a 2-core default run: slow. The default run checks the forward-mode Jacobian against finite
# differences in tests/test_shooting.py (the assembled Jacobian) and tests/test_transforms.py.
@pytest.mark.slow
def test_jacobian_matches_central_differences():
    """The forward-mode Jacobian of the residuals against central differences in the fitted coordinates
    (at rtol 1e-9, where the differences are accurate to ~1e-5 of the column)."""
    import jax

    from identification.fit import residual_function

    truth = replace(RigParams(), "load.stiffness", 2e6)
    ts = jnp.linspace(0.0, 0.08, 161)
    inputs = RigInputs(current=Sum((Step(0.01, 1e-3), Chirp(amplitude=1.5e-3, f0=20.0, f1=300.0, duration=0.05,
                                                            start=0.02))))
    data, sigma = synthetic_record(2, truth, ts, inputs)
    fps = [FitParameter(p, 1.1 * get(truth, p), 0.2 * get(truth, p), 5 * get(truth, p)) for p in PATHS]
    config = SolverConfig(rtol=1e-9, atol=1e-9, max_steps=200_000, adjoint="forward")
    residuals, _ = residual_function([Experiment(Rig(), truth, inputs, ts, data, sigma)], fps, config)
    u = jnp.asarray([fp.to_u(fp.initial) for fp in fps])
    r_ok = jax.jit(residuals)

    def r(v):
        out, ok = r_ok(v)
        assert bool(ok)
        return np.asarray(out)

    jac = np.asarray(jax.jit(jax.jacfwd(lambda v: residuals(v)[0]))(u))
    h = 1e-4
    for j in range(len(fps)):
        e = np.zeros(len(fps))
        e[j] = h
        fd = (r(u + e) - r(u - e)) / (2 * h)
        np.testing.assert_allclose(jac[:, j], fd, rtol=0, atol=2e-4 * np.max(np.abs(fd)), err_msg=PATHS[j])


def test_a_failing_experiment_is_named_with_where_and_why():
    """At parameters where one experiment's simulation fails, the diagnosis names that experiment (not
    the one that solves), the time its solve stopped, the states furthest from their scales and the
    setting to raise; fit() appends it to "the simulation failed at the initial parameters"."""
    from identification.fit import diagnose

    ts = jnp.linspace(0.0, 0.05, 51)
    quiet = RigInputs(current=Step(0.04, 1e-5))
    busy = RigInputs(current=Step(0.01, 1e-2))
    fp = FitParameter("actuator.fluid.bulk_modulus", 1.4e9, 1e8, 1e10)
    es = [Experiment(Rig(), RigParams(), inp, ts, {"xp_1": jnp.zeros(51)}, {"xp_1": 1e-4}, name=name)
          for inp, name in ((quiet, "quiet"), (busy, "bench-7 step"))]
    lines = diagnose(es, [fp], [1.4e9], SolverConfig(max_steps=40, adjoint="forward"))
    assert len(lines) == 1 and lines[0].startswith("experiment 'bench-7 step': stopped at t = ")
    assert "max_steps" in lines[0] and "states furthest from their scale there" in lines[0]


# --------------------------------------------------------------------------------------------------
# Levenberg-Marquardt's loosened first iterations, on a problem whose "solver error" is known: the
# residuals of a two-exponential model with unit noise, to which an evaluation at tolerance factor k
# adds a fixed error of size proportional to k (what a loosened solve does to the residuals).
# --------------------------------------------------------------------------------------------------


class _Loosenable:
    """``value_jac(u, factor)`` of the problem, recording the factor of every evaluation."""

    def __init__(self, error_per_factor=0.05, fail_below=None, given_fails_below=None):
        rng = np.random.default_rng(7)
        self.t = np.linspace(0.0, 4.0, 400)
        self.truth = np.array([1.0, 0.3])
        self.y = self.model(self.truth) + rng.normal(size=self.t.size)
        self.error = error_per_factor * rng.normal(size=self.t.size)  # the solver's error at factor 1, per unit
        self.fail_below = fail_below  # loosened evaluations at a cost below this fail (not ok)
        self.given_fails_below = given_fails_below  # so do the given tolerances' evaluations
        self.factors = []

    def model(self, u):
        return 30.0 * np.exp(-u[0] * self.t) + 20.0 * np.exp(-3.0 * u[1] * self.t)

    def exact(self, u):
        u = np.asarray(u, dtype=float)
        r = self.model(u) - self.y
        e0, e1 = np.exp(-u[0] * self.t), np.exp(-3.0 * u[1] * self.t)
        return r, np.column_stack([-30.0 * self.t * e0, -60.0 * self.t * e1])

    def __call__(self, u, factor=1.0):
        factor = float(factor)
        self.factors.append(factor)
        r, jac = self.exact(u)
        # At the given tolerances (factor 1) the error is negligible, loosened it is not.
        r = r + (factor - 1.0) * self.error
        cost = 0.5 * float(r @ r)
        ok = not (factor > 1.0 and self.fail_below is not None and cost < self.fail_below)
        ok = ok and not (factor == 1.0 and self.given_fails_below is not None and cost < self.given_fails_below)
        return r, ok, jac


def _minimum(problem):
    from scipy.optimize import least_squares

    sol = least_squares(lambda u: problem.exact(u)[0], np.array([2.0, 1.0]), jac=lambda u: problem.exact(u)[1],
                        xtol=1e-15, ftol=1e-15, gtol=1e-15)
    r, jac = problem.exact(sol.x)
    se = np.sqrt(np.diag(np.linalg.inv(jac.T @ jac)) * float(r @ r) / (r.size - 2))
    return sol.x, se


def test_loosened_first_iterations_end_at_the_minimum_of_the_given_tolerances():
    """From far off (cost ~1e5 against a noise floor of 200), the first iterations run at the loosened
    tolerances, the rest at the given ones: the fit ends within 0.05 standard errors of the exact
    minimum of the unloosened residuals (Levenberg-Marquardt's own stopping tolerance, COST_ATOL), as
    the fit without loosening does, and evaluates at the given tolerances fewer times than it."""
    from identification.fit import FitState, levenberg_marquardt

    problem = _Loosenable()
    best, se = _minimum(problem)
    u0 = jnp.asarray([3.0, 1.2])
    state = FitState()
    u, history, stopped, _ = levenberg_marquardt(problem, u0, 50, 1e-9, 1e-10, None, state=state, coarse_factor=10.0)
    coarse = problem.factors
    plain = _Loosenable()
    u_plain, _, stopped_plain, _ = levenberg_marquardt(plain, u0, 50, 1e-9, 1e-10, None, coarse_factor=1.0)
    assert stopped.kind == stopped_plain.kind == "stationary", (stopped, stopped_plain)
    assert np.all(np.abs(np.asarray(u) - best) < 0.05 * se), (np.asarray(u) - best) / se
    assert np.all(np.abs(np.asarray(u_plain) - best) < 0.05 * se)
    # Loosened, then the given tolerances only: one switch, and the history's loosened entries counted.
    k = coarse.index(1.0)
    assert k >= 2 and set(coarse[:k]) == {10.0} and set(coarse[k:]) == {1.0}, coarse
    n = state.coarse_iterations
    assert n >= 2 and min(history[:n - 1]) > 4.0 * 0.5 * problem.t.size  # loosened while far above the floor
    assert coarse.count(1.0) < len(plain.factors), (coarse, plain.factors)
    assert state.r is not None and np.array_equal(np.asarray(state.u), np.asarray(u))
    np.testing.assert_array_equal(state.r, problem.exact(u)[0])  # the reported residuals are the given tolerances'


def test_a_failing_loosened_simulation_goes_on_at_the_given_tolerances():
    """A loosened evaluation that fails is no stop: the fit goes on at the given tolerances from the
    point it had, to the same minimum; and one that fails at the start is evaluated again at once."""
    from identification.fit import FitState, levenberg_marquardt

    for fail_below, first in ((5e3, [10.0]), (1e9, [10.0, 1.0])):
        problem = _Loosenable(fail_below=fail_below)  # loosened evaluations fail at costs below fail_below
        best, se = _minimum(problem)
        state = FitState()
        u, _, stopped, _ = levenberg_marquardt(problem, jnp.asarray([3.0, 1.2]), 50, 1e-9, 1e-10, None, state=state,
                                               coarse_factor=10.0)
        assert stopped.kind == "stationary", stopped
        assert np.all(np.abs(np.asarray(u) - best) < 0.05 * se)
        assert problem.factors[:len(first)] == first, problem.factors
        k = problem.factors.index(1.0)
        assert set(problem.factors[k:]) == {1.0}
        assert (state.coarse_iterations > 0) == (fail_below < 1e9)


def test_the_given_tolerances_failing_where_the_loosened_solved_is_said_and_kept():
    """Where the loosened fit reaches a point at which the given tolerances' simulation fails, the fit
    stops there and says so (not "at the initial parameters"), returning that point for diagnosis."""
    from identification.fit import FitState, levenberg_marquardt

    problem = _Loosenable(given_fails_below=5e3)
    u0 = jnp.asarray([3.0, 1.2])
    state = FitState()
    u, history, stopped, _ = levenberg_marquardt(problem, u0, 50, 1e-9, 1e-10, None, state=state, coarse_factor=10.0)
    assert stopped.kind == "failed", stopped
    assert stopped.message == "the simulation failed at the given tolerances where the loosened one solved", stopped
    assert not math.isfinite(history[-1]) and state.coarse_iterations >= 1
    assert not np.array_equal(np.asarray(u), np.asarray(u0))
    assert problem.factors[-1] == 1.0 and 0.5 * float(problem.exact(u)[0] @ problem.exact(u)[0]) < 5e3
