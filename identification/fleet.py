"""Identification of a fleet: the population that a production line's units are drawn from.

Each unit (a serial number) has its own bench records and its own parameters; the units' parameters
scatter about a population. The model, per population parameter j (a path of the actuator's tree):
``z_ij = g_j(theta_ij) ~ N(mu_j, sigma_j^2)``, with ``g`` the identity for a ``normal`` parameter and
``log`` for a ``lognormal`` one (a spread in per cent), optionally correlated between parameters.

The scheme is empirical Bayes with a Laplace approximation of each unit's likelihood:

1. Each unit is fitted alone (:func:`identification.fit.fit`, its own experiment file): its estimate
   ``zhat_i`` and covariance ``C_i`` (Gauss-Newton) of the population parameters, in ``z``. Near its
   estimate the unit's likelihood is ``N(zhat_i; z_i, C_i)``.
2. Then ``zhat_i ~ N(mu, Sigma + C_i)`` exactly, marginally over the unit's true ``z_i``. Each
   parameter's ``mu_j`` and ``sigma_j`` are estimated by restricted maximum likelihood (REML) of its
   components: unbiased for few units (maximum likelihood underestimates a spread by about
   ``sqrt((n-1)/n)``), ``mu_j`` the generalised least-squares mean. ``mean_std_error`` is
   ``(sum_i 1/(sigma_j^2 + C_i,jj))^-1/2`` times the (modified) Knapp-Hartung factor, so that with few
   units it allows for the spread being estimated too, and ``mean_interval`` uses Student's t with
   ``n - 1`` degrees of freedom; ``std_interval`` the 95 % REML profile-likelihood interval
   of ``sigma_j`` (its lower end 0 where no spread can be told from the units' own errors). With
   ``correlation``, the correlations come from the EM fixed point of the full covariance, scaled to
   the REML spreads.
3. Each unit is shrunk towards the population: its posterior ``z_i | data`` has mean
   ``mu + Sigma (Sigma + C_i)^-1 (zhat_i - mu)`` and covariance ``Sigma - Sigma (Sigma + C_i)^-1 Sigma``
   (the form that holds with a zero spread too). A unit whose records pin its parameters down keeps
   its own estimate; one with poor records borrows from the fleet.

The Laplace step is exact when each unit's likelihood is Gaussian in ``z`` (a well-determined fit);
for a unit whose records hardly see a parameter (a standard error comparable with the population's
spread and a strongly curved likelihood) it is an approximation. The units are refitted neither with
the population prior nor jointly: one fit per unit, then the population, in numpy.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

DISTRIBUTIONS = ("normal", "lognormal")
CONFIDENCE = 0.95


@dataclasses.dataclass(frozen=True)
class Population:
    """The estimated population, in the transformed coordinate ``z`` (``log`` for lognormal).

    ``mean``, ``std`` (p,), ``mean_std_error`` (p,), ``std_interval`` (p, 2), ``correlation`` (p, p),
    ``covariance`` (p, p: the population's Sigma), and per unit the posterior ``shrunk`` (n, p) and
    ``shrunk_cov`` (n, p, p)."""

    mean: np.ndarray
    std: np.ndarray
    mean_std_error: np.ndarray
    std_interval: np.ndarray
    correlation: np.ndarray
    covariance: np.ndarray
    shrunk: np.ndarray
    shrunk_cov: np.ndarray


def to_z(x, distribution: str):
    return np.log(x) if distribution == "lognormal" else np.asarray(x, dtype=float)


def from_z(z, distribution: str):
    return np.exp(z) if distribution == "lognormal" else np.asarray(z, dtype=float)


def z_covariance(x: np.ndarray, cov: np.ndarray, distributions) -> np.ndarray:
    """A covariance of parameters ``x`` (SI) carried to ``z`` (first order: divided by ``x`` where log)."""
    d = np.array([1.0 / x[j] if dist == "lognormal" else 1.0 for j, dist in enumerate(distributions)])
    return cov * np.outer(d, d)


def _reml(zhat: np.ndarray, c: np.ndarray, s2: float) -> tuple[float, float]:
    """REML log-likelihood of one component at spread^2 ``s2``, and the GLS mean there."""
    v = s2 + c
    w = 1.0 / v
    mu = float(np.sum(w * zhat) / np.sum(w))
    ll = -0.5 * (np.sum(np.log(v)) + np.sum(w * (zhat - mu) ** 2) + math.log(np.sum(w)))
    return float(ll), mu


def _spread(zhat: np.ndarray, c: np.ndarray) -> tuple[float, float, float, float]:
    """REML spread of one parameter over the units: ``(sigma, mu, mean_se, (lo, hi))``."""
    from scipy.optimize import brentq, minimize_scalar
    from scipy.stats import chi2

    scale = max(float(np.std(zhat)), float(np.sqrt(np.max(c))), 1e-300)
    f = lambda ls: -_reml(zhat, c, (scale * math.exp(ls)) ** 2)[0]  # noqa: E731 - over log(sigma / scale)
    grid = np.linspace(-12.0, 4.0, 161)
    vals = np.array([f(g) for g in grid])
    k = int(np.argmin(vals))
    best_ll0 = -_reml(zhat, c, 0.0)[0]
    if k == 0 and best_ll0 <= vals[0]:
        sigma = 0.0
        ll_max = -best_ll0
    else:
        lo, hi = grid[max(k - 1, 0)], grid[min(k + 1, grid.size - 1)]
        res = minimize_scalar(f, bounds=(lo, hi), method="bounded", options=dict(xatol=1e-10))
        sigma = scale * math.exp(float(res.x))
        ll_max = -float(res.fun)
        if -best_ll0 >= ll_max:
            sigma, ll_max = 0.0, -best_ll0
    _, mu = _reml(zhat, c, sigma**2)
    w = 1.0 / (sigma**2 + c)
    # The GLS error 1/sqrt(sum w) takes the spread as known; with few units it is not, and that error
    # covers the mean less often than it says (0.89 for "2 standard errors" of 8 units). The
    # Knapp-Hartung factor, the units' own weighted scatter about the mean, carries that uncertainty
    # (never below 1: the modified form), and the interval takes Student's t with n - 1 dof.
    q = float(np.sum(w * (zhat - mu) ** 2)) / max(zhat.size - 1, 1)
    mean_se = float(math.sqrt(max(q, 1.0) / np.sum(w)))
    cut = 0.5 * float(chi2.ppf(CONFIDENCE, 1))
    g = lambda s: _reml(zhat, c, s**2)[0] - (ll_max - cut)  # noqa: E731 - > 0 inside the interval
    lower = 0.0
    if sigma > 0 and g(0.0) < 0:
        lower = brentq(g, 0.0, sigma, xtol=1e-14 * scale)
    upper_end = max(sigma, scale) * 2.0
    while g(upper_end) > 0 and upper_end < 1e6 * scale:
        upper_end *= 2.0
    upper = brentq(g, sigma, upper_end, xtol=1e-14 * scale)
    return sigma, mu, mean_se, (lower, upper)


def mean_interval(mu: float, se: float, n: int) -> tuple[float, float]:
    """The 95 % interval of a population mean (z) from ``n`` units: Student's t with n - 1 dof."""
    from scipy.stats import t

    k = float(t.ppf(0.5 + CONFIDENCE / 2, max(n - 1, 1)))
    return mu - k * se, mu + k * se


def _em_correlation(zhat, covs, mu, sigma, iterations=200) -> np.ndarray:
    """Correlations of the population from the EM fixed point of its full covariance (the spreads kept
    at their REML values)."""
    n, p = zhat.shape
    d = np.diag(sigma)
    corr = np.eye(p)
    for _ in range(iterations):
        big = d @ corr @ d
        acc = np.zeros((p, p))
        for z, c in zip(zhat, covs):
            gain = big @ np.linalg.pinv(big + c)
            m = mu + gain @ (z - mu)
            acc += np.outer(m - mu, m - mu) + big - gain @ big
        full = acc / n
        sd = np.sqrt(np.clip(np.diag(full), 1e-300, None))
        new = np.clip(full / np.outer(sd, sd), -0.99, 0.99)
        np.fill_diagonal(new, 1.0)
        if np.max(np.abs(new - corr)) < 1e-10:
            corr = new
            break
        corr = new
    return np.where(np.outer(sigma, sigma) > 0, corr, np.eye(p))


def population(zhat: np.ndarray, covs: np.ndarray, correlation: bool = False) -> Population:
    """The population of the units' estimates ``zhat`` (n, p) with covariances ``covs`` (n, p, p), in z."""
    zhat = np.asarray(zhat, dtype=float)
    covs = np.asarray(covs, dtype=float)
    n, p = zhat.shape
    if n < 2:
        raise ValueError(f"a population needs at least 2 units, got {n}")
    mean, std, se, interval = np.zeros(p), np.zeros(p), np.zeros(p), np.zeros((p, 2))
    for j in range(p):
        std[j], mean[j], se[j], interval[j] = _spread(zhat[:, j], covs[:, j, j])
    corr = _em_correlation(zhat, covs, mean, std) if correlation else np.eye(p)
    sigma = np.diag(std) @ corr @ np.diag(std)
    shrunk, shrunk_cov = np.zeros((n, p)), np.zeros((n, p, p))
    for i in range(n):
        gain = sigma @ np.linalg.pinv(sigma + covs[i])
        shrunk[i] = mean + gain @ (zhat[i] - mean)
        shrunk_cov[i] = sigma - gain @ sigma
    return Population(mean=mean, std=std, mean_std_error=se, std_interval=interval, correlation=corr,
                      covariance=sigma, shrunk=shrunk, shrunk_cov=shrunk_cov)


def describe(pop: Population, j: int, distribution: str) -> dict:
    """Parameter ``j`` of the population in SI (JSON-ready): for a normal parameter the mean and spread
    of the values; for a lognormal one its median, the mean and standard deviation of the values, and
    the spread of their log (``log_std``, with its interval)."""
    mu, s, se, (lo, hi) = pop.mean[j], pop.std[j], pop.mean_std_error[j], pop.std_interval[j]
    if distribution == "normal":
        return dict(distribution=distribution, mean=float(mu), std=float(s), mean_std_error=float(se),
                    std_interval=[float(lo), float(hi)])
    median = math.exp(mu)
    mean = median * math.exp(0.5 * s * s)
    sd = lambda ls: median * math.exp(0.5 * ls * ls) * math.sqrt(math.expm1(ls * ls))  # noqa: E731 - of the values
    return dict(distribution=distribution, mean=float(mean), std=float(sd(s)), median=float(median),
                mean_std_error=float(mean * se), std_interval=[float(sd(lo)), float(sd(hi))],
                log_std=float(s), log_std_interval=[float(lo), float(hi)])
