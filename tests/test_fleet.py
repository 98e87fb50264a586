"""The population of a fleet (identification.fleet) from units' estimates with known errors: the
Gaussian summaries that each unit's fit hands it, drawn from a known population."""

from __future__ import annotations

import numpy as np
import pytest

from identification import fleet


def _units(rng, n=8, mu=(0.0, 1.0), sigma=(1.0, 0.5), se=((0.3, 1.5), (0.2, 0.6))):
    """n units: true z_i ~ N(mu, diag(sigma^2)), each estimated with its own standard errors (drawn
    from the ranges ``se``) and a correlation of 0.3 between its two errors."""
    mu, sigma = np.asarray(mu), np.asarray(sigma)
    true = mu + sigma * rng.normal(size=(n, 2))
    covs, zhat = [], []
    for i in range(n):
        s = np.array([rng.uniform(*se[0]), rng.uniform(*se[1])])
        c = np.outer(s, s) * np.array([[1.0, 0.3], [0.3, 1.0]])
        covs.append(c)
        zhat.append(rng.multivariate_normal(true[i], c))
    return true, np.array(zhat), np.array(covs)


def test_mean_and_spread_intervals_cover_the_truth():
    """Over 400 fleets of 8 units: the mean's 95 % interval covering the truth about 95 % of the time, the REML
    spread's 95 % interval covering the true spread about 95 % of the time, its square unbiased in
    the mean, and the shrunk units closer to their truth than their own estimates."""
    rng = np.random.default_rng(0)
    mu, sigma = np.array([0.0, 1.0]), np.array([1.0, 0.5])
    inside_mean, inside_std, stds, mse_own, mse_shrunk = [], [], [], [], []
    for _ in range(400):
        true, zhat, covs = _units(rng)
        pop = fleet.population(zhat, covs)
        lo, hi = np.array([fleet.mean_interval(m, s, 8) for m, s in zip(pop.mean, pop.mean_std_error)]).T
        inside_mean.append((lo <= mu) & (mu <= hi))
        inside_std.append((pop.std_interval[:, 0] <= sigma) & (sigma <= pop.std_interval[:, 1]))
        stds.append(pop.std)
        mse_own.append(np.mean((zhat - true) ** 2, axis=0))
        mse_shrunk.append(np.mean((pop.shrunk - true) ** 2, axis=0))
    # 400 draws: a coverage's standard error is 0.011; bounds of about 3 of them
    np.testing.assert_allclose(np.mean(inside_mean, axis=0), 0.95, atol=0.035)
    np.testing.assert_allclose(np.mean(inside_std, axis=0), 0.95, atol=0.035)
    # REML's variance is about unbiased (its spread, a square root, is not: 2000 draws gave +3.6 % and -11 %)
    np.testing.assert_allclose(np.mean(np.square(stds), axis=0), sigma**2, rtol=0.1)
    assert np.all(np.mean(mse_shrunk, axis=0) < 0.8 * np.mean(mse_own, axis=0))


def test_no_spread_when_the_units_agree_within_their_errors():
    """Units that are all the same part, estimated with errors: the spread's interval reaches 0 and the
    shrunk estimates collapse onto the mean."""
    rng = np.random.default_rng(1)
    _, zhat, covs = _units(rng, sigma=(0.0, 0.0))
    pop = fleet.population(zhat, covs)
    assert np.all(pop.std_interval[:, 0] == 0.0)
    assert np.all(pop.std < pop.std_interval[:, 1])
    if np.any(pop.std == 0):
        j = int(np.flatnonzero(pop.std == 0)[0])
        np.testing.assert_allclose(pop.shrunk[:, j], pop.mean[j], atol=1e-12)


def test_well_measured_units_keep_their_estimates():
    rng = np.random.default_rng(2)
    true, zhat, covs = _units(rng, se=((1e-4, 2e-4), (1e-4, 2e-4)))
    pop = fleet.population(zhat, covs)
    np.testing.assert_allclose(pop.shrunk, zhat, atol=1e-5)
    np.testing.assert_allclose(pop.std, np.std(zhat, axis=0, ddof=1), rtol=1e-3)  # REML: the sample spread


def test_correlation_of_the_population():
    """With correlation = True, a population whose two parameters are correlated 0.8 is seen so."""
    rng = np.random.default_rng(3)
    n = 60
    corr = np.array([[1.0, 0.8], [0.8, 1.0]])
    true = rng.multivariate_normal([0.0, 0.0], corr, size=n)
    covs = np.array([np.diag([0.05, 0.05])] * n)
    zhat = np.array([rng.multivariate_normal(t, c) for t, c in zip(true, covs)])
    pop = fleet.population(zhat, covs, correlation=True)
    assert pop.correlation[0, 1] == pytest.approx(0.8, abs=0.1)
    assert fleet.population(zhat, covs).correlation[0, 1] == 0.0


def test_lognormal_description_in_si():
    pop = fleet.Population(mean=np.array([np.log(1.4e9)]), std=np.array([0.05]), mean_std_error=np.array([0.01]),
                           std_interval=np.array([[0.03, 0.09]]), correlation=np.eye(1), covariance=np.eye(1),
                           shrunk=np.zeros((2, 1)), shrunk_cov=np.zeros((2, 1, 1)))
    d = fleet.describe(pop, 0, "lognormal")
    assert d["median"] == pytest.approx(1.4e9)
    assert d["mean"] == pytest.approx(1.4e9 * np.exp(0.05**2 / 2))
    assert d["std"] == pytest.approx(d["mean"] * np.sqrt(np.expm1(0.05**2)))
    assert d["std_interval"][0] < d["std"] < d["std_interval"][1]
    assert d["log_std"] == 0.05


def test_needs_two_units():
    with pytest.raises(ValueError, match="at least 2 units"):
        fleet.population(np.zeros((1, 2)), np.array([np.eye(2)]))
