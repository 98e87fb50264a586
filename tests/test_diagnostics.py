"""Model-error diagnostics (identification.diagnostics) on problems whose answers are known: a linear
least-squares fit of several experiments with shared and own parameters, where each experiment's own
estimate is an exact refit and the score statistic's distribution is chi-squared; and white and
coloured residual series."""

from __future__ import annotations

import numpy as np
import pytest

from identification import diagnostics


def _linear_problem(rng, shift=0.0, n=200, sigma=1.0):
    """Three experiments y_k = A_k theta_k + offset_k + noise (theta shared, offset per experiment),
    fitted jointly by least squares: returns what the fit would hand the diagnostics, and each
    experiment's own least-squares fit of (theta, offset)."""
    theta = np.array([2.0, -1.0])
    blocks, ys, own = [], [], []
    for k in range(3):
        a = rng.normal(size=(n, 2)) * (1.0 + k)
        t_k = theta + (shift * np.array([1.0, 0.0]) if k == 2 else 0.0)
        y = a @ t_k + 0.5 * k + sigma * rng.normal(size=n)
        blocks.append(a)
        ys.append(y)
        own.append(np.linalg.lstsq(np.column_stack([a, np.ones(n)]), y, rcond=None)[0])
    # the joint design: columns theta (2), offset_1..3; residuals normalised by sigma
    jac = np.zeros((3 * n, 5))
    for k, a in enumerate(blocks):
        jac[k * n:(k + 1) * n, :2] = a / sigma
        jac[k * n:(k + 1) * n, 2 + k] = 1.0 / sigma
    y = np.concatenate(ys) / sigma
    x = np.linalg.lstsq(jac, y, rcond=None)[0]
    r = jac @ x - y
    s2 = float(r @ r) / (r.size - x.size)
    rows = [slice(k * n, (k + 1) * n) for k in range(3)]
    return dict(jac_x=jac, r=r, x=x, s2=s2, rows=rows, local_columns=[[2], [3], [4]], n_shared=2,
                names=["a", "b", "o1", "o2", "o3"], experiment_names=["e1", "e2", "e3"]), own


def test_own_estimates_are_each_experiments_refit_in_a_linear_model():
    rng = np.random.default_rng(0)
    args, own = _linear_problem(rng, shift=0.3)
    c = diagnostics.consistency(**args)
    for name, ref in zip(["e1", "e2", "e3"], own):
        got = [c["experiments"][name][p]["estimate"] for p in ("a", "b")]
        np.testing.assert_allclose(got, ref[:2], rtol=1e-9)
    assert c["dof"] == 4  # 3 experiments x 2 shared - 2


def test_score_statistic_is_chi_squared_when_the_experiments_agree():
    """Under agreement the statistic's mean is its degrees of freedom and its p-values are uniform;
    a shift of the third experiment's parameter by many of its standard errors is flagged."""
    rng = np.random.default_rng(6)
    qs, ps = [], []
    for _ in range(1000):
        c = diagnostics.consistency(**_linear_problem(rng, n=60)[0])
        qs.append(c["statistic"])
        ps.append(c["p_value"])
    # bounds of about 3 standard errors of 1000 draws (the mean's 0.09, the fraction's 0.0095)
    assert np.mean(qs) == pytest.approx(4.0, abs=0.3)
    assert np.mean(np.asarray(ps) < 0.1) == pytest.approx(0.1, abs=0.03)
    flagged = diagnostics.consistency(**_linear_problem(rng, shift=1.0, n=60)[0])  # about 14 SE
    assert not flagged["consistent"] and flagged["p_value"] < 1e-6
    assert flagged["worst"]["parameter"] == "a" and flagged["worst"]["experiment"] == "e3"
    assert abs(flagged["worst"]["z"]) > 4


def test_a_parameter_one_experiment_does_not_see():
    """An experiment that does not excite a shared parameter reports no estimate of it (not a number
    from the joint fit), and the degrees of freedom count only what each experiment determines."""
    rng = np.random.default_rng(2)
    args, _ = _linear_problem(rng)
    jac = args["jac_x"].copy()
    jac[args["rows"][0], 1] = 0.0  # e1 does not see b
    args["jac_x"] = jac
    c = diagnostics.consistency(**args)
    assert c["experiments"]["e1"]["b"]["estimate"] is None
    assert c["experiments"]["e1"]["a"]["estimate"] is not None
    assert c["dof"] == 3


def test_needs_two_experiments():
    rng = np.random.default_rng(3)
    args, _ = _linear_problem(rng)
    args.update(rows=args["rows"][:1], local_columns=[[2]], experiment_names=["e1"])
    assert diagnostics.consistency(**args)["applicable"] is False


def test_whiteness_of_white_and_coloured_residuals():
    rng = np.random.default_rng(4)
    white = rng.normal(size=2000)
    w = diagnostics.whiteness(white, 1e-3)
    assert w["white"] and abs(w["lag1_autocorrelation"]) < 0.1 and w["lags"] == diagnostics.MAX_LAGS
    # the same noise through a first-order lag (a model error follows the input: correlated)
    coloured = np.zeros_like(white)
    for k in range(1, white.size):
        coloured[k] = 0.6 * coloured[k - 1] + white[k]
    c = diagnostics.whiteness(coloured, 1e-3)
    assert not c["white"] and c["lag1_autocorrelation"] == pytest.approx(0.6, abs=0.06)
    # a residual that is a 37 Hz sine plus noise: its spectrum peaks there
    t = np.arange(2000) * 1e-3
    s = diagnostics.whiteness(white + 2 * np.sin(2 * np.pi * 37 * t), 1e-3)
    assert not s["white"] and s["spectrum_peak_Hz"] == pytest.approx(37, abs=4)
