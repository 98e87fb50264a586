"""Quantiles: the smooth (Harrell-Davis) estimate with its weights, and a distribution-free interval."""

from __future__ import annotations

import numpy as np

from fcsjax.montecarlo.allocation.limit import AllocationError

# --------------------------------------------------------------------------------------------------
# Quantiles
# --------------------------------------------------------------------------------------------------


def quantile_weights(n: int, p: float) -> np.ndarray:
    """Harrell-Davis weights of the order statistics ``x_(1..n)`` for the ``p``-quantile (0 < p < 1):
    ``w_i = I(i/n) - I((i-1)/n)``, ``I`` the regularised incomplete Beta function with ``a = (n+1) p``,
    ``b = (n+1)(1-p)``."""
    from scipy import special

    if n < 1:
        raise AllocationError("no samples to take a quantile of")
    a, b = (n + 1) * p, (n + 1) * (1 - p)
    edges = special.betainc(a, b, np.arange(n + 1) / n)
    return np.diff(edges)


def smooth_quantile(x, p: float) -> tuple[float, np.ndarray]:
    """The Harrell-Davis ``p``-quantile of ``x`` and each element's weight in it (same order as ``x``):
    ``q = sum(w * x)``, so ``dq/dx = w`` wherever no two elements tie."""
    x = np.asarray(x, dtype=float)
    order = np.argsort(x, kind="stable")
    w = np.empty_like(x)
    w[order] = quantile_weights(x.size, p)
    return float(np.dot(w, x)), w


def quantile_interval(x, p: float, level: float = 0.95) -> tuple[float, float]:
    """A distribution-free ``level`` confidence interval of the ``p``-quantile of the population ``x``
    was drawn from: the order statistics ``x_(l), x_(u)`` with ``l, u`` the binomial ``(n, p)``
    quantiles at ``(1 -+ level) / 2`` (coverage at least ``level`` up to the binomial's discreteness)."""
    from scipy import stats

    x = np.sort(np.asarray(x, dtype=float))
    n = x.size
    lo = int(stats.binom.ppf((1 - level) / 2, n, p))
    hi = int(stats.binom.ppf((1 + level) / 2, n, p)) + 1
    return float(x[max(lo, 1) - 1]), float(x[min(hi, n) - 1])
