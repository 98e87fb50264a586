"""The fit's global minimum and its verdict (identification.fit: global_step, noise_test, verdict).

The record: the single-actuator rig with 3 m hoses (three quarter-wave modes per line, the first near
85 Hz at the true 0.93 GPa, inside the record's 5-150 Hz multisine), 0.3 s, 0.5 % noise on the ram
position and both chamber pressures. The quarter-wave modes move through the band with the bulk
modulus, so the cost has several minima along it: from each corner of the 0.5x / 2x box on the
bulk modulus, the piston's leak area and the valve's area gradient, single shooting stops at 0.44x or
2.1-2.5x the bulk modulus with residual variances of 31-72 (measured when the test was written).
"""

from __future__ import annotations

import itertools

import jax.numpy as jnp
import numpy as np
import pytest

from fcsjax.physics.params import get, replace
from fcsjax.physics.signals import Multisine, Step, Sum
from fcsjax.physics.system import Rig, RigInputs, RigParams
from fcsjax.solve.simulate import SolverConfig
from identification.fit import (
    BUDGET,
    CONVERGED,
    FAILED,
    INTERRUPTED,
    LOCAL_MINIMUM,
    MODEL_ERROR,
    STATIONARY,
    Experiment,
    FitParameter,
    Stop,
    fit,
    line_minima,
    noise_test,
    scan_points,
    simulate_experiment,
    verdict,
)

PATHS = ("actuator.fluid.bulk_modulus", "actuator.cylinder.internal_leak_area", "actuator.ehsv.area_gradient")
BOUNDS = ((0.2e9, 5e9), (1e-9, 1e-6), (2e-3, 60e-3))
DURATION = 0.3


def _truth(**more):
    p = RigParams()
    for k, v in {"actuator.supply.line_length": 3.0, "actuator.supply.return_line_length": 3.0,
                 "load.stiffness": 2e6, "actuator.fluid.bulk_modulus": 0.93e9, **more}.items():
        p = replace(p, k, v)
    return p


def _record(truth, seed=5, name="rig"):
    ts = jnp.linspace(0.0, DURATION, 301)
    inputs = RigInputs(current=Sum((Step(0.0105, 0.6e-3), Multisine(0.2e-3, 5.0, 150.0, 8, 0.02),
                                    Step(DURATION / 2 + 5e-4, -0.8e-3))))
    tr = simulate_experiment(Experiment(Rig(), truth, inputs, ts, {}, {}), truth, SolverConfig(adjoint="forward"))
    assert bool(tr.ok)
    rng = np.random.default_rng(seed)
    data, sigma = {}, {}
    for c in ("xp_1", "p_a_1", "p_b_1"):
        v = np.asarray(tr.outputs[c])
        sigma[c] = 0.005 * float(np.ptp(v))
        data[c] = v + sigma[c] * rng.normal(size=v.shape)
    # the fit's own parameter tree: the nominal rig with the hoses and the spring, no "truth" in it
    return Experiment(Rig(), _truth(), inputs, ts, data, sigma, name=name)


@pytest.fixture(scope="module")
def record():
    return _record(_truth())


def _start(corner):
    truth = _truth()
    return [FitParameter(p, f * float(get(truth, p)), lo, hi) for p, f, (lo, hi) in zip(PATHS, corner, BOUNDS)]


CORNERS = tuple(itertools.product((0.5, 2.0), repeat=3))
# The default run: the half fraction of the corners with an odd number of factors at 0.5 (each factor
# at each level twice, every pair of factors at every pair of levels once; the worst, 0.5 everywhere,
# among them); all eight with --runslow (208 s on 2 cores in the 2026-12-24 full run).
HALF = tuple(c for c in CORNERS if sum(f == 0.5 for f in c) % 2 == 1)


@pytest.mark.parametrize("corners", [pytest.param(HALF, id="half-fraction"),
                                     pytest.param(CORNERS, id="all-eight", marks=pytest.mark.slow)])
def test_every_corner_start_reaches_the_global_minimum_and_single_shooting_alone_does_not(record, corners):
    truth = np.array([float(get(_truth(), p)) for p in PATHS])
    results = {c: fit([record], _start(c), max_iterations=30) for c in corners}
    ref = min(results.values(), key=lambda r: r.cost_final)
    for corner, res in results.items():
        assert res.status == CONVERGED and res.converged, (corner, res.status, res.reason)
        assert np.all(np.abs(res.estimates - ref.estimates) < ref.std_errors), (corner, res.estimates, ref.estimates)
        assert res.noise["consistent"] and res.residual_variance < res.noise["variance_limit"]
    assert np.all(np.abs(ref.estimates - truth) < 4 * ref.std_errors), (ref.estimates, truth, ref.std_errors)
    # every corner's first descent stopped in a local minimum: the global step moved each one on
    assert all(r.global_search is not None and r.global_search["improved"] for r in results.values())

    worst = (0.5, 0.5, 0.5)
    alone = fit([record], _start(worst), max_iterations=30, global_search="off")
    assert alone.global_search is None
    assert alone.status == LOCAL_MINIMUM and not alone.converged, alone.reason
    assert abs(alone.estimates[0] / truth[0] - 1) > 0.3  # stalled far off ...
    assert abs(alone.estimates[0] - ref.estimates[0]) > 50 * ref.std_errors[0]  # ... by many standard errors
    assert alone.residual_variance > 10 * alone.noise["variance_limit"]
    assert "no global step ran" in alone.reason and "shooting_segments" in alone.next
    # the global step's first descent is single shooting's own: it started where `alone` stopped
    assert results[worst].global_search["first_cost"] == pytest.approx(alone.cost_final, rel=1e-9)


def test_a_record_the_model_cannot_follow_ends_model_error_suspected(record):
    """The record's spring is 1.5x the one the fit's tree says (a rig misdescribed): no start of the
    bulk modulus, leak and valve gradient can follow it, and the verdict says so after the global step."""
    other = _record(_truth(**{"load.stiffness": 3e6}), seed=6, name="stiff")
    res = fit([other], _start((1.0, 1.0, 1.0)), max_iterations=30)
    assert res.status == MODEL_ERROR and not res.converged, (res.status, res.reason)
    assert res.global_search is not None and res.global_search["evaluations"] >= 3 * 20
    assert "found no lower minimum" in res.reason and "the model lacks something" in res.reason
    assert res.next and not res.noise["consistent"]


def test_the_noise_test_and_the_verdict_on_known_residuals():
    rng = np.random.default_rng(0)
    r = rng.normal(size=3000)
    good = noise_test(r, 3)
    assert good["consistent"] and good["dof"] == 2997 and 0.9 < good["residual_variance"] < 1.1
    assert 1.05 < good["variance_limit"] < 1.1  # the chi-squared quantile at 1e-3 on 2997 dof: 1.083
    bad = noise_test(1.2 * r, 3)
    assert not bad["consistent"] and bad["p_value"] < 1e-10
    assert not noise_test(np.full(10, np.nan), 1)["consistent"]
    at_min = Stop(STATIONARY, "cost changed less than rtol")
    assert verdict(at_min, good, None)["status"] == CONVERGED
    assert verdict(at_min, bad, None)["status"] == LOCAL_MINIMUM
    searched = dict(evaluations=60, refinements=2, improved=False, first_cost=1.0)
    assert verdict(at_min, bad, searched)["status"] == MODEL_ERROR
    assert verdict(Stop(BUDGET, "30 iterations"), good, None)["status"] == "budget_exhausted"
    assert verdict(Stop(INTERRUPTED, "interrupted"), good, None)["status"] == "interrupted"
    assert verdict(Stop(FAILED, "the simulation failed"), bad, None)["status"] == "simulation_failed"
    with pytest.raises(ValueError, match="unknown stop kind"):
        Stop("fine", "?")


def test_the_scan_lines_and_their_other_minima():
    u = np.array([0.3, -1.0])
    rows = scan_points(u, 5)
    assert rows.shape == (10, 2)
    assert np.all(rows[:5, 1] == -1.0) and np.all(rows[5:, 0] == 0.3)  # one coordinate moved at a time
    s = 1.0 / (1.0 + np.exp(-rows[:5, 0]))
    np.testing.assert_allclose(s, [0.1, 0.3, 0.5, 0.7, 0.9])  # evenly over the bounds' logistic
    # line 0: dips at places 0, 2 and 4, u's own at 2 (u = 0.3 -> s 0.57, nearest 0.5);
    # line 1: one dip, u's own (u = -1 -> s 0.27, place 1)
    costs = np.array([5.0, 7.0, 1.0, 9.0, 3.0, 8.0, 2.0, 4.0, 6.0, 9.0])
    assert line_minima(costs, u, 5) == [4, 0]
