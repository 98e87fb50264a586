"""The in-service estimator (identification.track): on a model linear in the parameters it is the
Kalman filter, checked against the textbook filter written out here; its innovation statistic and
alarms against their distributions."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from identification import track


def _kalman(m, P, Q, H, y, R):
    """The textbook Kalman filter's predict and update (random-walk parameters, y = H z + v, v ~ N(0, R))."""
    P = P + Q
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    m = m + K @ (y - H @ m)
    P = (np.eye(len(m)) - K @ H) @ P
    return m, P


def test_on_a_linear_model_it_is_the_kalman_filter():
    rng = np.random.default_rng(2)
    p, n, records = 3, 40, 12
    drifts = [track.Drift("random_walk", 0.05), track.Drift("constant"), track.Drift("random_walk", 0.01)]
    Q = np.diag([d.variance() for d in drifts])
    m0, P0 = np.array([0.1, -0.2, 0.3]), np.diag([0.2, 0.1, 0.3]) ** 2
    truth = m0 + rng.normal(size=p) * np.sqrt(np.diag(P0))
    ours, ref = (m0, P0), (m0, P0)
    for _ in range(records):
        truth = truth + rng.normal(size=p) * np.sqrt(np.diag(Q))
        H = rng.normal(size=(n, p))
        sigma = 0.5 + rng.uniform(size=n)
        y = H @ truth + sigma * rng.normal(size=n)
        ref = _kalman(*ref, Q, H, y, np.diag(sigma**2))
        prior = track.predict(*ours, drifts)
        up = track.update(*prior, lambda z, H=H, y=y, sigma=sigma: ((H @ z - y) / sigma, H / sigma[:, None]))
        ours = (up.mean, up.cov)
        np.testing.assert_allclose(up.mean, ref[0], rtol=0, atol=1e-8)
        np.testing.assert_allclose(up.cov, ref[1], rtol=0, atol=1e-8 * np.max(np.abs(ref[1])))
        assert up.iterations <= 2 and up.converged  # linear: the first step is the minimum, the second finds nothing
    stalled = track.update(m0, P0, lambda z: (np.exp(z) - 5.0, np.diag(np.exp(z))), max_iterations=1)
    assert not stalled.converged and stalled.iterations == 1  # a budget that ends the update says so
    assert np.all(np.abs(ours[0] - truth) < 4 * np.sqrt(np.diag(ours[1])))


def test_a_trend_is_the_local_linear_trend_kalman_filter():
    """A parameter with drift "trend" (its rate a second state) on a linear model, records at uneven
    flights: the filter's estimates and covariances are the textbook Kalman filter's on the augmented
    state (F = [[1, gap], [0, 1]], the rate's column of H zero) to 1e-8, its rate converges on the
    true one, and the forecast is the textbook prediction ``gap`` flights on."""
    rng = np.random.default_rng(11)
    drifts = [track.Drift("trend", rate=0.01, trend=0.05, trend_change=0.002), track.Drift("random_walk", 0.02)]
    m, P = track.initial_state(np.array([0.3, -1.0]), np.diag([0.1**2, 0.2**2]), drifts)
    assert m.shape == (3,) and P[2, 2] == pytest.approx(0.05**2) and track.trend_index(drifts) == {0: 2}
    ref_m, ref_P = m.copy(), P.copy()
    flights = [1.0, 2.0, 4.0, 5.0, 9.0, 10.0, 11.0, 14.0]
    previous = flights[0]
    for f in flights:
        gap = f - previous
        previous = f
        F = np.array([[1.0, 0.0, gap], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
        Q = np.diag([0.01**2 * gap, 0.02**2 * gap, 0.002**2 * gap])
        ref_m, ref_P = F @ ref_m, F @ ref_P @ F.T + Q
        m, P = track.predict(m, P, drifts, records=gap)
        np.testing.assert_allclose(m, ref_m, atol=1e-12)
        np.testing.assert_allclose(P, ref_P, atol=1e-14)
        H = np.zeros((20, 3))
        H[:, :2] = rng.normal(size=(20, 2)) * 30.0
        y = H[:, :2] @ np.array([0.3 + 0.04 * f, -1.0]) + rng.normal(size=20)
        S = H @ ref_P @ H.T + np.eye(20)
        K = ref_P @ H.T @ np.linalg.inv(S)
        ref_m, ref_P = ref_m + K @ (y - H @ ref_m), (np.eye(3) - K @ H) @ ref_P
        up = track.update(m, P, lambda v, H=H, y=y: (H @ v - y, H), max_iterations=1)
        np.testing.assert_allclose(up.mean, ref_m, rtol=0, atol=1e-8)
        np.testing.assert_allclose(up.cov, ref_P, rtol=0, atol=1e-8 * np.max(np.abs(ref_P)))
        m, P = up.mean, up.cov
    assert abs(m[2] - 0.04) < 3 * np.sqrt(P[2, 2]) and np.sqrt(P[2, 2]) < 0.02
    zf, sf = track.forecast(m, P, 0, drifts[0], 6.0, 2)
    F = np.array([[1.0, 0.0, 6.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    assert zf == pytest.approx((F @ m)[0], rel=1e-12)
    # the rate's random walk over the span adds trend_change^2 h^3 / 3 to the parameter's variance
    var = (F @ P @ F.T)[0, 0] + 0.01**2 * 6.0 + 0.002**2 * 6.0**3 / 3.0
    assert sf == pytest.approx(np.sqrt(var), rel=1e-12)
    with pytest.raises(ValueError, match="a trend drift needs its trend's prior spread"):
        track.Drift("trend", 0.01)
    with pytest.raises(ValueError, match="only a trend drift has a trend"):
        track.Drift("random_walk", 0.01, trend=0.1)


def test_the_innovation_statistic_follows_its_chi_squared_law():
    """NIS = e^T (J P J^T + I)^-1 e at the prior mean: mean dof and variance 2 dof over many records
    of a model whose prior and noise are what they say."""
    rng = np.random.default_rng(3)
    p, n = 2, 30
    m, P = np.zeros(p), np.diag([0.3, 0.2]) ** 2
    values = []
    for _ in range(2000):
        z = m + rng.normal(size=p) * np.sqrt(np.diag(P))
        H = rng.normal(size=(n, p))
        y = H @ z + rng.normal(size=n)
        up = track.update(m, P, lambda v, H=H, y=y: (H @ v - y, H), max_iterations=1)
        values.append(up.nis)
        assert up.dof == n
    values = np.asarray(values)
    assert np.mean(values) == pytest.approx(n, rel=0.03)
    assert np.var(values) == pytest.approx(2 * n, rel=0.15)


def test_a_nonlinear_record_is_iterated_to_its_maximum_a_posteriori():
    """A model exponential in z: Gauss-Newton reaches the stationary point of prior plus likelihood."""
    rng = np.random.default_rng(4)
    t = np.linspace(0.0, 1.0, 50)
    truth = np.log(2.0)
    y = np.exp(truth) * t + 0.01 * rng.normal(size=t.size)

    def evaluate(z):
        return (np.exp(z[0]) * t - y) / 0.01, (np.exp(z[0]) * t / 0.01)[:, None]

    m, P = np.array([np.log(1.5)]), np.array([[0.2**2]])
    tight = track.update(m, P, evaluate, tol=1e-9, max_iterations=50)
    r0, J0 = evaluate(m)
    r, J = evaluate(tight.mean)
    gradient = J.T @ r + np.linalg.solve(P, tight.mean - m)  # of the objective: zero at the maximum
    assert abs(gradient[0]) < 1e-9 * abs((J0.T @ r0)[0]) and tight.iterations > 2 and tight.converged
    assert abs(tight.mean[0] - truth) < 3 * tight.std_errors[0]
    # At the default tolerance it stops within 1/20 of a standard error of that maximum, in fewer steps.
    up = track.update(m, P, evaluate)
    assert up.converged and up.iterations < tight.iterations
    assert abs(up.mean[0] - tight.mean[0]) < 0.05 * tight.std_errors[0]


def test_a_step_that_turns_back_is_halved():
    """A likelihood far from quadratic where Gauss-Newton alone swings about the maximum without end
    (its curvature at the maximum is far above J^T J's): the halving after each reversal stops it
    there."""
    def evaluate(z):  # r = z^(1/3) scaled: its Gauss-Newton map z -> -2 z swings outwards from 0
        c = np.cbrt(z[0])
        return np.array([c]), np.array([[1.0 / (3.0 * max(c * c, 1e-300))]])

    m, P = np.array([1.0]), np.array([[1e6]])
    up = track.update(m, P, evaluate, tol=1e-3, max_iterations=60)
    assert up.converged and abs(up.mean[0]) < 1e-2
    swinging = [m[0]]
    for _ in range(6):  # plain Gauss-Newton, for the record: |z| doubles each step
        z = np.array([swinging[-1]])
        r, J = evaluate(z)
        swinging.append(z[0] - np.linalg.solve(J.T @ J + 1e-6, J.T @ r + 1e-6 * (z - m))[0])
    assert abs(swinging[-1]) > 30 * abs(swinging[0])


def test_alarms_at_their_false_alarm_probability():
    rng = np.random.default_rng(5)
    alpha, centre, spread, se = 0.01, 0.3, 0.05, 0.02
    z = centre + rng.normal(size=200_000) * np.hypot(spread, se)
    rate = np.mean([track.band_alarm(v, se, centre, spread, alpha)[0] for v in z[:20_000]])
    assert rate == pytest.approx(alpha, abs=0.003)
    limit = 1.0
    at_limit = limit + se * rng.normal(size=20_000)
    assert np.mean([track.limit_alarm(v, se, limit, alpha)[0] for v in at_limit]) == pytest.approx(alpha, abs=0.003)
    assert track.limit_alarm(1.2, 0.02, 1.0, alpha)[0] and not track.limit_alarm(1.2, 0.02, 1.0, alpha, upper=False)[0]


def test_bad_inputs_are_refused_in_one_line():
    with pytest.raises(ValueError, match="drift 'linear': one of random_walk, constant"):
        track.Drift("linear", 0.1)
    with pytest.raises(ValueError, match="a constant parameter has no drift rate"):
        track.Drift("constant", 0.1)
    with pytest.raises(ValueError, match="cannot come before"):
        track.predict(np.zeros(1), np.eye(1), [track.Drift()], records=-1)
    with pytest.raises(ValueError, match="not finite"):
        track.update(np.zeros(1), np.eye(1), lambda z: (np.array([np.nan]), np.ones((1, 1))))


# The rig's residuals and forward-mode Jacobian to compile (75 s of a 2-core run): slow. The default
# run checks the estimator itself on the linear model above.
@pytest.mark.slow
def test_a_rig_whose_bulk_modulus_drops_is_tracked_through_the_model():
    """Six short rig records (the fit tests' record shape) of a unit whose bulk modulus drops by 25 %
    after the third, its leak area and area gradient constant: tracked from the population's prior
    with the model's exact sensitivities, every estimate within 3 standard errors of its truth, no
    band alarm before the drop and one on the bulk modulus after it."""
    import jax.numpy as jnp
    from test_fit_batch import INPUTS, TS
    from test_identification import PATHS, synthetic_record

    from fcsjax import Rig, RigParams
    from fcsjax.physics.params import get, replace
    from identification.fit import Experiment

    nominal = replace(RigParams(), "load.stiffness", 2e6)
    dists = ["lognormal", "lognormal", "normal"]
    centre = np.array([np.log(get(nominal, PATHS[0])), np.log(get(nominal, PATHS[1])), get(nominal, PATHS[2])])
    spread = np.array([0.05, 0.2, 0.02 * get(nominal, PATHS[2])])
    drifts = [track.Drift("random_walk", 0.05), track.Drift("random_walk", 0.05), track.Drift("constant")]
    m, P = centre.copy(), np.diag(spread**2)
    for k in range(6):
        truth = replace(nominal, PATHS[0], get(nominal, PATHS[0]) * (0.75 if k >= 3 else 1.0))
        data, sigma = synthetic_record(10 + k, truth, TS, INPUTS)
        e = Experiment(Rig(), nominal, INPUTS, jnp.asarray(TS), data, sigma, name=f"record {k}")
        m, P = track.predict(m, P, drifts)
        up = track.update(m, P, track.record_evaluator([e], PATHS, dists, centre, spread))
        m, P = up.mean, up.cov
        true_z = np.array([np.log(get(truth, PATHS[0])), np.log(get(truth, PATHS[1])), get(truth, PATHS[2])])
        assert np.all(np.abs(m - true_z) <= 3 * up.std_errors), (k, m, true_z, up.std_errors)
        alarm = track.band_alarm(m[0], up.std_errors[0], centre[0], spread[0], 0.01)[0]
        assert alarm == (k >= 3), (k, m[0] - centre[0], up.std_errors[0])
        # the innovation: what the model and its sigmas say, except at the drop, which it flags
        consistent = up.nis < up.dof + 5 * np.sqrt(2 * up.dof)
        assert consistent == (k != 3), (k, up.nis, up.dof)


# --------------------------------------------------------------------------------------------------
# The track file and the command
# --------------------------------------------------------------------------------------------------

FLEET = Path(__file__).resolve().parents[1] / "identification" / "example_fleet"

TRACK_TOML = """\
[track]
description = "a unit's records"
prior = "fleet.json"
false_alarm = 0.01

[parameters."actuator.fluid.bulk_modulus"]
drift = "random_walk"
rate = "3 %"
lower_limit = "0.9 GPa"

[parameters."actuator.ehsv.area_gradient"]
drift = "constant"

[record]
rig = "single-actuator"
line_modes = 1
inputs = { current_1 = "current_1" }
fit = { xp_1 = "2 %", p_a_1 = "2 %", p_b_1 = "2 %" }
[record.parameters]
actuator.supply.pressure = "3000 psi"
actuator.supply.line_length = "2 m"
actuator.supply.return_line_length = "2 m"
load.stiffness = "2e6 N/m"

[[records]]
csv = "SN0001.csv"
flight = 1

[[records]]
csv = "SN0001.csv"
flight = 2
"""

FLEET_JSON = {"population": {
    "actuator.fluid.bulk_modulus": {"distribution": "lognormal", "median": 1.3e9, "log_std": 0.05, "unit": "Pa"},
    "actuator.ehsv.area_gradient": {"distribution": "normal", "mean": 0.0135, "std": 3e-4, "unit": "m"}}}


@pytest.fixture
def track_dir(tmp_path):
    import json
    import shutil

    shutil.copy(FLEET / "SN0001.csv", tmp_path / "SN0001.csv")
    (tmp_path / "fleet.json").write_text(json.dumps(FLEET_JSON))
    (tmp_path / "track.toml").write_text(TRACK_TOML)
    return tmp_path


def test_a_track_file_is_read(track_dir):
    t = track.load_track(track_dir / "track.toml")
    bm, ag = t.parameters
    assert (bm.distribution, ag.distribution) == ("lognormal", "normal")
    assert bm.centre == pytest.approx(np.log(1.3e9)) and bm.spread == 0.05 and bm.drift == track.Drift("random_walk", 0.03)
    assert bm.lower_limit == pytest.approx(0.9e9) and ag.drift == track.Drift("constant") and ag.unit == "m"
    assert [r.flight for r in t.records] == [1.0, 2.0] and len(t.records[0].experiments) == 1
    assert set(t.records[0].experiments[0].data) == {"xp_1", "p_a_1", "p_b_1"}


OWN_PRIOR = """
[parameters."actuator.fluid.air_fraction"]
prior = { distribution = "lognormal", median = "0.001", log_std = 1.5 }
drift = "random_walk"
rate = "50 %"
upper_limit = "0.02"

[parameters."actuator.cylinder.internal_leak_area"]
prior = { distribution = "normal", mean = "6e-8 m^2", std = "1e-8 m^2" }
drift = "constant"
"""


def test_a_parameter_the_prior_file_lacks_is_tracked_from_its_own_prior(track_dir):
    f = track_dir / "track.toml"
    f.write_text(TRACK_TOML.replace("[record]\n", OWN_PRIOR + "\n[record]\n"))
    t = track.load_track(f)
    air, leak = t.parameters[2:]
    assert (air.distribution, air.centre, air.spread, air.unit) == ("lognormal", pytest.approx(np.log(1e-3)), 1.5, "1")
    assert air.drift == track.Drift("random_walk", 0.5) and air.upper_limit == 0.02
    assert (leak.distribution, leak.centre, leak.spread, leak.unit) == ("normal", 6e-8, 1e-8, "m^2")
    # and with every parameter its own, no prior file at all
    f.write_text(TRACK_TOML.replace('prior = "fleet.json"\n', "").replace(
        '[parameters."actuator.fluid.bulk_modulus"]\n',
        '[parameters."actuator.fluid.bulk_modulus"]\nprior = { distribution = "lognormal", median = "1.3 GPa", log_std = 0.05 }\n').replace(
        '[parameters."actuator.ehsv.area_gradient"]\n',
        '[parameters."actuator.ehsv.area_gradient"]\nprior = { distribution = "normal", mean = "13.5 mm", std = "0.3 mm" }\n'))
    t = track.load_track(f)
    assert t.prior == "" and t.parameters[0].centre == pytest.approx(np.log(1.3e9)) and t.parameters[1].spread == pytest.approx(3e-4)


def test_a_population_toml_is_a_prior_as_its_fleet_json_is(track_dir):
    """fcsjax fit-fleet's population.toml (its tolerance file for the Monte Carlo, with the plant's
    parameters at the population's centre beside it) gives the same prior as its fleet.json."""
    from fcsjax.files.parameters import dumps
    from fcsjax.physics import params as params_tree

    p = params_tree.Params()
    for k in (1, 2):
        p = params_tree.replace(p, f"actuator_{k}.fluid.bulk_modulus", 1.3e9)
        p = params_tree.replace(p, f"actuator_{k}.ehsv.area_gradient", 0.0135)
    (track_dir / "population_parameters.toml").write_text(dumps(p))
    (track_dir / "population.toml").write_text(
        'parameters = "population_parameters.toml"\n\n[[tolerance]]\npath = "actuator.fluid.bulk_modulus"\n'
        'distribution = "lognormal"\nsigma = 0.05\n\n[[tolerance]]\npath = "actuator.ehsv.area_gradient"\n'
        'distribution = "normal"\nsigma = "0.0003 m"\n')
    f = track_dir / "track.toml"
    from_json = track.load_track(f).parameters
    f.write_text(TRACK_TOML.replace('prior = "fleet.json"', 'prior = "population.toml"'))
    from_toml = track.load_track(f).parameters
    for a, b in zip(from_json, from_toml):
        assert (a.path, a.distribution, a.unit) == (b.path, b.distribution, b.unit)
        assert a.centre == pytest.approx(b.centre, rel=1e-12) and a.spread == pytest.approx(b.spread, rel=1e-12)
    (track_dir / "population.toml").write_text('parameters = "population_parameters.toml"\n[[tolerance]]\n'
                                               'path = "actuator.fluid.bulk_modulus"\ndistribution = "uniform"\n'
                                               'half_width = "0.05 GPa"\n')
    with pytest.raises(track.TrackError, match=r"track\.prior: .*a uniform tolerance is no prior here"):
        track.load_track(f)


def _own(prior: str):
    return lambda t: t.replace("[record]\n", f'[parameters."actuator.fluid.air_fraction"]\nprior = {prior}\n'
                                               'drift = "constant"\n\n[record]\n')


BAD = {
    "own prior, unknown parameter": (lambda t: t.replace("[record]\n", '[parameters."actuator.fluid.airx"]\nprior = '
                                                         '{ distribution = "normal", mean = "0", std = "1" }\n'
                                                         'drift = "constant"\n\n[record]\n'),
                                     r"parameters\.\"actuator\.fluid\.airx\"\.prior: unknown parameter"),
    "own prior, negative median": (_own('{ distribution = "lognormal", median = "-0.1", log_std = 1 }'),
                                   r"prior\.median: a lognormal prior's median must be positive"),
    "own prior, normal with a median": (_own('{ distribution = "normal", median = "0.1", std = "1" }'),
                                        r"prior\.median: unknown key"),
    "own prior, not a table": (_own('"lognormal"'), r"\.prior: expected a table"),
    "own prior, zero log_std": (_own('{ distribution = "lognormal", median = "0.1", log_std = 0 }'),
                                r"prior\.log_std: 0 must be positive"),
    "no prior file and none of its own": (lambda t: t.replace('prior = "fleet.json"\n', ""),
                                          r"track\.prior: missing \(required\): the prior file, or a prior table for "
                                          r"actuator\.ehsv\.area_gradient, actuator\.fluid\.bulk_modulus"),
    "trend of a random walk": (lambda t: t.replace('rate = "3 %"', 'rate = "3 %"\ntrend = "1 %"'),
                               r'bulk_modulus"\.trend: only a drift = "trend" parameter has it'),
    "trend without its spread": (lambda t: t.replace('drift = "random_walk"\nrate = "3 %"', 'drift = "trend"'),
                                 r'bulk_modulus"\.trend: missing \(required\)'),
    "forecast without a limit": (lambda t: t.replace('drift = "constant"', 'drift = "trend"\ntrend = "0.1 mm"\nhorizon = 5'),
                                 r'area_gradient"\.horizon: a forecast needs a lower_limit or upper_limit'),
    "zero horizon": (lambda t: t.replace('rate = "3 %"', 'rate = "3 %"').replace('drift = "random_walk"\nrate = "3 %"',
                                                                               'drift = "trend"\ntrend = "2 %"\nhorizon = 0'),
                     r'bulk_modulus"\.horizon: 0 must be positive'),
    "prior lacks a parameter": (lambda t: t.replace("actuator.ehsv.area_gradient", "actuator.cylinder.internal_leak_area"),
                                r'parameters\."actuator\.cylinder\.internal_leak_area": the prior .*fleet\.json does not '
                                r"name actuator\.cylinder\.internal_leak_area"),
    "out of order": (lambda t: t.replace("flight = 2", "flight = 1"),
                     r"records\[2\]\.flight: 1 is not after the record before it \(1\): records must be in flight order"),
    "no prior file": (lambda t: t.replace('prior = "fleet.json"', 'prior = "none.json"'),
                      r"track\.prior: no such file"),
    "rate of a constant": (lambda t: t.replace('drift = "constant"', 'drift = "constant"\nrate = "1 mm"'),
                           "a constant parameter has no drift rate"),
    "relative rate": (lambda t: t.replace('rate = "3 %"', 'rate = "3"'), "expected a percentage per flight"),
    "unknown key": (lambda t: t.replace("[track]", "[track]\nwindow = 3"), r"track\.window: unknown key"),
    "bad record": (lambda t: t.replace('csv = "SN0001.csv"\nflight = 2', 'csv = "SN0009.csv"\nflight = 2'),
                   r"records\[2\].*SN0009\.csv"),
    "malformed": (lambda t: t + "[[records]\n", "malformed TOML"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_track_files_are_one_line_errors_and_write_nothing(track_dir, capsys, case):
    from fcsjax.cli import main

    edit, pattern = BAD[case]
    f = track_dir / "track.toml"
    f.write_text(edit(f.read_text()))
    assert main(["track", str(f), "--out", str(track_dir / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("fcsjax: error: "), err
    import re

    assert re.search(pattern, err[0]), (pattern, err[0])
    assert not (track_dir / "out").exists()


def test_the_command_writes_the_track_and_its_alarms(track_dir, capsys, monkeypatch):
    """``fcsjax track`` with each record's model evaluation stood in for (bound to the real
    record_evaluator's signature) by a linear model whose bulk modulus falls through its lower limit
    at the second record: a line per record, the alarms named, track.json and track.png written."""
    import json

    from standins import stand_in

    from fcsjax.cli import main
    from identification.track import run as track_run

    calls = []

    def evaluator(experiments, paths, distributions, centre, spread, config=None):
        calls.append(len(calls))
        truth = np.array([np.log(1.3e9), 0.0135]) if len(calls) == 1 else np.array([np.log(0.6e9), 0.0135])
        H = np.diag([200.0, 1e5])
        return lambda z: (H @ (np.asarray(z) - truth), H)

    stand_in(monkeypatch, track_run, "record_evaluator", evaluator)
    out = track_dir / "out"
    assert main(["track", str(track_dir / "track.toml"), "--out", str(out)]) == 0, capsys.readouterr().err
    printed = capsys.readouterr().out
    assert calls == [0, 1] and "flight 1: bulk_modulus 1.3e+09" in printed
    assert "ALARM flight 2: actuator.fluid.bulk_modulus lower limit" in printed
    assert "ALARM flight 2: actuator.fluid.bulk_modulus band" in printed and "ALARM flight 1" not in printed
    doc = json.loads((out / "track.json").read_text())
    assert doc["n_records"] == 2 and doc["false_alarm"] == 0.01
    assert doc["sequence_false_alarm"] == pytest.approx(1 - 0.99**2)
    bm = doc["records"][1]["parameters"]["actuator.fluid.bulk_modulus"]
    # the scalar Kalman filter on the log bulk modulus: prior 0.05, measured to 1/200, drift 0.03
    p1 = 1 / (1 / 0.05**2 + 200.0**2)
    gain = (p1 + 0.03**2) / (p1 + 0.03**2 + 1 / 200.0**2)
    z1 = np.log(1.3e9)  # the first record's truth is the prior's centre
    assert bm["estimate"] == pytest.approx(np.exp(z1 + gain * (np.log(0.6e9) - z1)), rel=1e-9)
    assert set(bm["alarms"]) == {"band", "lower_limit"}
    assert {(a["parameter"], a["kind"]) for a in doc["first_alarms"]} == {
        ("actuator.fluid.bulk_modulus", "band"), ("actuator.fluid.bulk_modulus", "lower_limit")}
    assert (out / "track.png").stat().st_size > 1000


def test_a_trend_forecasts_its_limit_before_it_is_reached(track_dir, capsys, monkeypatch):
    """The bulk modulus falling 5 % a flight from 1.3 GPa (the records' evaluation stood in for, bound to
    record_evaluator's signature, by a linear model of it), tracked as a trend with a 5-flight horizon
    against its 0.9 GPa lower limit (reached at flight 7.35): the forecast alarm comes flights before the
    limit's own, track.json gives the trend (about -0.05 a flight in the log) and the flight the limit
    is expected at, and the command prints both alarms."""
    import json

    from standins import stand_in

    from fcsjax.cli import main
    from identification.track import run as track_run

    calls = []

    def evaluator(experiments, paths, distributions, centre, spread, config=None):
        calls.append(len(calls))
        truth = np.array([np.log(1.3e9) - 0.05 * len(calls), 0.0135])  # flight k has 1.3 GPa x exp(-0.05 k)
        H = np.diag([200.0, 1e5])
        return lambda z: (H @ (np.asarray(z) - truth), H)

    stand_in(monkeypatch, track_run, "record_evaluator", evaluator)
    text = TRACK_TOML.replace('drift = "random_walk"\nrate = "3 %"\nlower_limit = "0.9 GPa"',
                              'drift = "trend"\ntrend = "10 %"\nlower_limit = "0.9 GPa"\nhorizon = 5')
    text = text.split("[[records]]")[0] + "".join(f'[[records]]\ncsv = "SN0001.csv"\nflight = {k}\n\n' for k in range(1, 13))
    f = track_dir / "track.toml"
    f.write_text(text)
    out = track_dir / "out"
    assert main(["track", str(f), "--out", str(out)]) == 0, capsys.readouterr().err
    printed = capsys.readouterr().out
    doc = json.loads((out / "track.json").read_text())
    bm = "actuator.fluid.bulk_modulus"
    first = {a["kind"]: a["flight"] for a in reversed(doc["alarms"]) if a["parameter"] == bm}
    assert {"forecast_lower_limit", "lower_limit"} <= set(first), first
    assert first["forecast_lower_limit"] <= first["lower_limit"] - 3 and first["lower_limit"] >= 7.35, first
    last = doc["records"][-1]["parameters"][bm]
    assert last["trend_per_flight"] == pytest.approx(-0.05, abs=3 * last["trend_std_error"])
    at_5 = doc["records"][4]["parameters"][bm]["limit_expected_at_flight"]
    assert at_5 == pytest.approx(np.log(1.3 / 0.9) / 0.05, abs=1.0)  # 7.35 flights
    assert "forecast lower limit" in printed and "(trend -" in printed and "its limit expected at flight 7)" in printed
    # with an upper limit beside it, the crossing is still the lower one's, the limit the trend heads for
    f.write_text(text.replace('lower_limit = "0.9 GPa"', 'lower_limit = "0.9 GPa"\nupper_limit = "2 GPa"'))
    calls.clear()
    assert main(["track", str(f), "--out", str(track_dir / "out2")]) == 0, capsys.readouterr().err
    both = json.loads((track_dir / "out2" / "track.json").read_text())
    assert both["records"][4]["parameters"][bm]["limit_expected_at_flight"] == pytest.approx(at_5, rel=1e-12)


def test_a_record_the_model_cannot_follow_is_named_and_nothing_is_written(track_dir, capsys, monkeypatch):
    """The second record's solve fails (its evaluation stood in for, bound to record_evaluator's
    signature, raising as the real one does): one line naming the record and flight, exit 2, no
    output folder."""
    from standins import stand_in

    from fcsjax.cli import main
    from identification.track import run as track_run

    calls = []

    def evaluator(experiments, paths, distributions, centre, spread, config=None):
        calls.append(len(calls))
        if len(calls) == 2:
            def fails(z):
                raise ValueError("the model could not follow the record (the solver failed)")
            return fails
        return lambda z: (np.asarray(z) - np.asarray(centre), np.eye(len(paths)))

    stand_in(monkeypatch, track_run, "record_evaluator", evaluator)
    out = track_dir / "out"
    assert main(["track", str(track_dir / "track.toml"), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("fcsjax: error: "), err
    assert "records[2] (SN0001.csv, flight 2): the model could not follow the record" in err[0]
    assert not out.exists()


@pytest.mark.slow  # the record's residuals and Jacobian to compile
def test_the_command_tracks_a_bench_record_through_the_model(track_dir, capsys):
    """``fcsjax track`` for real on the example fleet's unit SN0001's bench record, its three fitted
    parameters tracked from the fleet's population: no alarm, each estimate within 3 standard errors of
    the unit's truth, and the record's innovation what its sigmas say."""
    import json

    from fcsjax.cli import main

    prior = json.loads((track_dir / "fleet.json").read_text())
    prior["population"]["actuator.cylinder.internal_leak_area"] = {"distribution": "lognormal", "median": 5e-8,
                                                                   "log_std": 0.2, "unit": "m^2"}
    (track_dir / "fleet.json").write_text(json.dumps(prior))
    text = TRACK_TOML.replace("[record]\n", '[parameters."actuator.cylinder.internal_leak_area"]\n'
                              'drift = "random_walk"\nrate = "3 %"\n\n[record]\n')
    (track_dir / "track.toml").write_text(text[:text.index("[[records]]\ncsv = \"SN0001.csv\"\nflight = 2")])
    out = track_dir / "out"
    assert main(["track", str(track_dir / "track.toml"), "--out", str(out)]) == 0, capsys.readouterr().err
    doc = json.loads((out / "track.json").read_text())
    truth = json.loads((FLEET / "truth.json").read_text())["units"]["SN0001"]
    assert doc["alarms"] == [] and doc["n_records"] == 1
    (record,) = doc["records"]
    assert len(record["parameters"]) == 3
    for path, e in record["parameters"].items():
        assert abs(e["estimate"] - truth[path]) <= 3 * e["std_error"], (path, e, truth[path])
    assert abs(record["nis"] - record["dof"]) < 5 * np.sqrt(2 * record["dof"])


EXAMPLE = Path(__file__).resolve().parents[1] / "identification" / "example_track"


def test_the_shipped_example_finds_the_air_and_follows_the_leak(tmp_path, capsys):
    """The README's line on the shipped example (identification/example_track/, made by
    make_track.py; 40 closed-loop records): the air's first alarm within 5 records of its onset
    (record 25) and no alarm of any parameter before it; the leak area within 2 standard errors of its
    truth at every record; the air and the bulk modulus within 3 of theirs from the onset on; the
    leak's trend within 2 standard errors of its 1 % a flight at the end, its limit forecast beyond the
    records."""
    import json

    from fcsjax.cli import main

    truth = json.loads((EXAMPLE / "truth.json").read_text())
    onset = truth["onset"]
    out = tmp_path / "track-example"
    assert main(["track", str(EXAMPLE / "track.toml"), "--out", str(out)]) == 0, capsys.readouterr().err
    doc = json.loads((out / "track.json").read_text())
    assert len(doc["records"]) == 40
    air = [a["record"] for a in doc["alarms"] if a["parameter"] == "actuator.fluid.air_fraction"]
    assert air and onset <= min(air) <= onset + 5, air
    assert not [a for a in doc["alarms"] if a["record"] < onset], doc["alarms"]
    for k, (rec, t) in enumerate(zip(doc["records"], truth["drifting"]), start=1):
        for p, bound in (("actuator.cylinder.internal_leak_area", 2), ("actuator.fluid.air_fraction", 3),
                         ("actuator.fluid.bulk_modulus", 3)):
            if p == "actuator.fluid.air_fraction" and k < onset:
                continue  # no air: its log has no truth to be near
            e = rec["parameters"][p]
            assert abs(e["estimate"] - t[p]) <= bound * e["std_error"], (rec["flight"], p, e, t[p])
        assert rec["converged"], rec["flight"]
    # the leak's trend (1 % a flight: 0.00995 in its log) and where it meets its limit (flight 96.9)
    last = doc["records"][-1]["parameters"]["actuator.cylinder.internal_leak_area"]
    assert abs(last["trend_per_flight"] - np.log(1.01)) <= 2 * last["trend_std_error"], last
    assert 40 < last["limit_expected_at_flight"] < 200


@pytest.mark.slow  # 40 closed-loop records through the model: about 1.5 minutes on 2 cores
def test_the_shipped_examples_twin_raises_nothing(tmp_path, capsys):
    """The example's no-drift twin (the same unit and manoeuvres, nothing drifting): no alarm over its
    40 records."""
    import json

    from fcsjax.cli import main

    assert main(["track", str(EXAMPLE / "twin" / "track.toml"), "--out", str(tmp_path / "twin")]) == 0
    doc = json.loads((tmp_path / "twin" / "track.json").read_text())
    assert len(doc["records"]) == 40 and doc["alarms"] == []
