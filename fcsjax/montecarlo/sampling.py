"""Drawing the samples: the unit hypercube (plain random, Latin hypercube or scrambled Sobol, from
scipy.stats.qmc) mapped to normal scores, correlated by the Cholesky factor of the correlation matrix,
mapped back to uniforms and to each variable by the inverse CDF of its distribution. (With
correlations the Latin hypercube's strata hold only approximately.)
"""

from __future__ import annotations

import warnings

import numpy as np

from fcsjax.montecarlo.spec import METHODS, MonteCarloError, Spec, ToleranceError


def unit_samples(method: str, n: int, d: int, seed: int) -> np.ndarray:
    """``(n, d)`` points of the open unit hypercube by ``method`` (random, lhs, sobol)."""
    from scipy.stats import qmc

    if method == "random":
        u = np.random.default_rng(seed).random((n, d))
    elif method == "lhs":
        u = qmc.LatinHypercube(d=d, seed=np.random.default_rng(seed)).random(n)
    elif method == "sobol":
        with warnings.catch_warnings():  # n need not be a power of two
            warnings.simplefilter("ignore", UserWarning)
            u = qmc.Sobol(d=d, scramble=True, seed=np.random.default_rng(seed)).random(n)
    else:
        raise ToleranceError(f"unknown sampling method {method!r} (choose from {', '.join(METHODS)})")
    eps = 1e-12
    return np.clip(u, eps, 1 - eps)


def uniforms(spec: Spec, n: int, seed: int | None = None) -> np.ndarray:
    """``(n, k)`` uniform scores of the spec's ``k`` variables, correlated as the spec says (``seed``:
    the spec's own by default)."""
    from scipy import stats

    if n < 1:
        raise MonteCarloError(f"n = {n}: at least one sample")
    k = len(spec.variables)
    u = unit_samples(spec.method, n, k, spec.seed if seed is None else seed)
    if not np.allclose(spec.correlation, np.eye(k)):
        z = stats.norm.ppf(u) @ np.linalg.cholesky(spec.correlation).T
        u = np.clip(stats.norm.cdf(z), 1e-12, 1 - 1e-12)
    return u


def scores(spec: Spec, n: int, seed: int | None = None) -> np.ndarray:
    """``(n, k)`` standard scores of the variables (:meth:`Variable.standard` of :func:`uniforms`): the
    fixed draws that tolerance allocation scales by the widths."""
    u = uniforms(spec, n, seed)
    return np.stack([v.standard(u[:, j]) for j, v in enumerate(spec.variables)], axis=1)


def sample(spec: Spec, n: int) -> np.ndarray:
    """``(n, k)`` SI values of the spec's ``k`` variables: the same seed and ``n`` give the same values."""
    u = uniforms(spec, n)
    return np.stack([v.values(u[:, j]) for j, v in enumerate(spec.variables)], axis=1)
