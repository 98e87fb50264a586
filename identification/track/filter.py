"""The in-service estimator: each tracked parameter's estimate along a sequence of records of one unit, by a
recursive Bayesian estimator over the records (issue 39: this module is its estimator; the
``fcsjax track`` command, its file and its example build on it).

The estimator is an iterated extended Kalman filter on the parameters, in the coordinate ``z`` the
fleet's population uses (:func:`identification.fleet.to_z`: the log of a lognormal parameter, the
value of a normal one), so that its prior is the population's (or a unit's own fit) as it stands:

- between records, each parameter drifts as its :class:`Drift` says: a random walk adds ``rate^2``
  per record to its variance (``constant`` adds nothing);
- at a record, the estimate is the maximum of the Gaussian prior times the record's likelihood,
  found by Gauss-Newton from the prior mean on ``0.5 |r(z)|^2 + 0.5 (z - m)^T P^-1 (z - m)``, ``r``
  the record's weighted residuals (residual over its sigma) and ``J`` their exact Jacobian (the
  differentiable model's forward-mode sensitivities); the posterior covariance is
  ``(J^T J + P^-1)^-1`` there. On a model linear in ``z`` the first iteration is the Kalman filter's
  update exactly (tests/test_track.py, against the textbook filter), and the iterations after it
  change nothing.

Why this and not a sliding-window refit: the filter carries everything the past records said in
``(m, P)``, so a record costs one or a few evaluations of its own residuals and Jacobian (the same
program ``fcsjax fit`` compiles for records shaped alike), and its prior is exactly the population
band the alarms are stated against; a window forgets at a rate nobody chose. What it assumes: the
record's noise is what its sigmas say (the normalised innovation squared, :attr:`Update.nis`, tests
that per record), each record's likelihood is near-Gaussian in ``z`` about the estimate, and the
drift is a random walk no faster than its rate.

Alarms (:func:`band_alarm`, :func:`limit_alarm`) are per record and parameter, at a stated false-alarm
probability per test: over N records of a unit that has not drifted the chance of at least one false
alarm is about ``1 - (1 - alpha)^N`` per parameter (the tests are correlated, so this bounds it from
above).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np

DRIFTS = ("random_walk", "constant", "trend")


@dataclasses.dataclass(frozen=True)
class Drift:
    """How a parameter may change between two records, in ``z`` per flight (for a lognormal parameter
    0.02 is about 2 % a flight): ``random_walk`` with ``rate`` the standard deviation of its change;
    ``constant``; or ``trend``: it moves at a rate of its own that the filter estimates (a second state,
    its prior ``N(0, trend^2)``, itself a random walk of ``trend_change`` a flight), plus a random walk
    of ``rate``: the local linear trend model, whose rate lets the filter forecast when the parameter
    will reach a limit."""

    kind: str = "constant"
    rate: float = 0.0
    trend: float = 0.0
    trend_change: float = 0.0

    def __post_init__(self):
        if self.kind not in DRIFTS:
            raise ValueError(f"drift {self.kind!r}: one of {', '.join(DRIFTS)}")
        for name in ("rate", "trend", "trend_change"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"drift {name} {v!r}: a finite value >= 0")
        if self.kind == "constant" and self.rate != 0.0:
            raise ValueError("a constant parameter has no drift rate")
        if self.kind != "trend" and (self.trend or self.trend_change):
            raise ValueError("only a trend drift has a trend")
        if self.kind == "trend" and not self.trend > 0.0:
            raise ValueError("a trend drift needs its trend's prior spread (> 0)")

    def variance(self, records: float = 1.0) -> float:
        return self.rate**2 * records if self.kind in ("random_walk", "trend") else 0.0


def trend_index(drifts) -> dict:
    """Where each trend parameter's rate sits in the filter's state: ``{parameter index: state index}``
    (the rates after the parameters, in order)."""
    p = len(drifts)
    out = {}
    for j, d in enumerate(drifts):
        if d.kind == "trend":
            out[j] = p + len(out)
    return out


def initial_state(mean, cov, drifts):
    """The filter's state and covariance at the prior: the parameters' ``(mean, cov)`` and each trend
    parameter's rate at 0 with variance ``trend^2``."""
    mean, cov = np.asarray(mean, dtype=float), np.asarray(cov, dtype=float)
    idx = trend_index(drifts)
    n = len(drifts) + len(idx)
    m, P = np.zeros(n), np.zeros((n, n))
    m[: len(drifts)], P[: len(drifts), : len(drifts)] = mean, cov
    for j, k in idx.items():
        P[k, k] = drifts[j].trend ** 2
    return m, P


def predict(mean, cov, drifts, records: float = 1.0):
    """The prior at the next record, ``records`` flights on (1 for the next one): each parameter's
    variance grown by its random walk, and a trend parameter moved by its rate (``z += records r``),
    its rate's variance grown by ``trend_change^2 records``. Without trend parameters the mean is kept."""
    mean, cov = np.asarray(mean, dtype=float), np.array(cov, dtype=float)
    if records < 0:
        raise ValueError(f"records {records}: a record cannot come before the one it follows")
    idx = trend_index(drifts)
    q = [d.variance(records) for d in drifts] + [0.0] * len(idx)
    F = np.eye(mean.size)
    for j, k in idx.items():
        F[j, k] = records
        q[k] = drifts[j].trend_change ** 2 * records
    return F @ mean, F @ cov @ F.T + np.diag(q)


def forecast(mean, cov, j: int, drift: Drift, flights: float, k: int | None) -> tuple[float, float]:
    """Parameter ``j``'s ``z`` expected ``flights`` on and its standard deviation, from the filter's
    state (its rate at state index ``k``, None for none): ``m_j + flights m_k``, with the variance of
    both, their covariance, and the random walks over the span."""
    m, P = np.asarray(mean, dtype=float), np.asarray(cov, dtype=float)
    h = float(flights)
    if k is None:
        return float(m[j]), math.sqrt(P[j, j] + drift.variance(h))
    var = P[j, j] + 2 * h * P[j, k] + h * h * P[k, k] + drift.variance(h) + drift.trend_change**2 * h**3 / 3.0
    return float(m[j] + h * m[k]), math.sqrt(var)


@dataclasses.dataclass(frozen=True)
class Update:
    """A record's update: the posterior ``mean`` and ``cov`` (in ``z``), the Gauss-Newton
    ``iterations`` taken and whether the last step was below the tolerance (``converged``; False: the
    iteration budget ended it, the estimate not yet at the record's maximum), the record's ``cost`` (0.5 |r|^2) at the posterior mean, and the normalised
    innovation squared ``nis`` (the residuals at the prior mean against their predicted covariance
    ``J P J^T + I``) with its ``dof`` (the number of residuals): near ``dof`` where the model and its
    sigmas hold."""

    mean: np.ndarray
    cov: np.ndarray
    iterations: int
    converged: bool
    cost: float
    nis: float
    dof: int

    @property
    def std_errors(self) -> np.ndarray:
        return np.sqrt(np.diag(self.cov))


def update(mean, cov, evaluate: Callable, max_iterations: int = 8, tol: float = 0.05) -> Update:
    """The posterior after one record whose weighted residuals and their Jacobian at ``z`` are
    ``evaluate(z) -> (r, J)`` (numpy arrays, ``(n,)`` and ``(n, p)``), from the prior ``(mean, cov)``.
    Gauss-Newton from the prior mean (a step that turns back on the one before it halved) until a step is below ``tol`` times the posterior's standard deviations (a change no estimate could tell from its error; or ``max_iterations``). The default,
    1/20 of a standard error, is above the jitter a step-size-controlled solve puts into the residuals:
    on the shipped example at the solver's default tolerances the steps after the second iteration
    wander by 0.002-0.02 standard errors without settling, so a tighter ``tol`` spends iterations on
    the solver's noise (and ends at ``max_iterations``, not converged). ValueError
    where the record's residuals are not finite."""
    m, P = np.asarray(mean, dtype=float), np.asarray(cov, dtype=float)
    Pinv = np.linalg.inv(P)
    z = m.copy()
    r, J = (np.asarray(x, dtype=float) for x in evaluate(z))
    if not (np.all(np.isfinite(r)) and np.all(np.isfinite(J))):
        raise ValueError("the record's residuals at the prior mean are not finite (the model could not follow it)")
    # The innovation at the prior mean, by Woodbury: e^T (J P J^T + I)^-1 e.
    Je = J.T @ r
    nis = float(r @ r - Je @ np.linalg.solve(Pinv + J.T @ J, Je))
    dof = int(r.size)
    iterations, converged, previous = 0, False, None
    while True:
        A = J.T @ J + Pinv
        g = J.T @ r + Pinv @ (z - m)
        step = np.linalg.solve(A, g)
        if np.all(np.abs(step) <= tol * np.sqrt(np.diag(np.linalg.inv(A)))):
            z, converged = z - step, True  # a step no estimate could tell from its error: taken unevaluated
            break
        if iterations == max_iterations:
            break
        if previous is not None and step @ A @ previous < 0:
            # The step turns back on the last one: Gauss-Newton overshot, as it does where the record's
            # likelihood is far from quadratic (a parameter the record barely sees, like the air of a
            # healthy unit, in its log) and would swing about the maximum: half of it.
            step = 0.5 * step
        iterations += 1
        z = z - step
        r, J = (np.asarray(x, dtype=float) for x in evaluate(z))
        if not (np.all(np.isfinite(r)) and np.all(np.isfinite(J))):
            raise ValueError("the record's residuals are not finite at the updated parameters")
        previous = step
    post = np.linalg.inv(J.T @ J + Pinv)
    return Update(mean=z, cov=0.5 * (post + post.T), iterations=iterations, converged=converged, cost=0.5 * float(r @ r), nis=nis,
                  dof=dof)


def normal_quantile(p: float) -> float:
    """The standard normal's ``p`` quantile (0 < p < 1)."""
    from statistics import NormalDist

    return NormalDist().inv_cdf(p)


def band_alarm(z, se, centre, spread, alpha: float) -> tuple[bool, float, float]:
    """Whether an estimate ``z`` (standard error ``se``) has left its population's band (``centre``,
    ``spread`` in ``z``) at a false-alarm probability ``alpha`` per test for a unit drawn from the
    population: ``|z - centre| / sqrt(spread^2 + se^2)`` against the two-sided normal threshold.
    Returns ``(alarm, statistic, threshold)``."""
    stat = abs(float(z) - float(centre)) / math.sqrt(float(spread) ** 2 + float(se) ** 2)
    threshold = normal_quantile(1.0 - alpha / 2.0)
    return stat > threshold, stat, threshold


def limit_alarm(z, se, limit, alpha: float, upper: bool = True) -> tuple[bool, float, float]:
    """Whether an estimate ``z`` (standard error ``se``) is beyond ``limit`` (in ``z``; above it where
    ``upper``) with confidence ``1 - alpha``: ``(z - limit) / se`` (or its negative) against the one-sided
    normal threshold. Returns ``(alarm, statistic, threshold)``."""
    stat = (float(z) - float(limit)) / float(se)
    stat = stat if upper else -stat
    threshold = normal_quantile(1.0 - alpha)
    return stat > threshold, stat, threshold


# --------------------------------------------------------------------------------------------------
# Records through the model
# --------------------------------------------------------------------------------------------------

#: How far the fit's bounded coordinate reaches about a tracked parameter's prior centre: 1e3 times
#: either way for a lognormal one (z +- 6.9), 1e3 prior standard deviations for a normal one. The
#: estimator works in ``z``; the bounds only carry the fit's residual function, far from any estimate.
REACH = 1e3


def record_evaluator(experiments, paths, distributions, centre, spread, config=None) -> Callable:
    """``evaluate(z) -> (r, J)`` for :func:`update`: a record's (its ``experiments``') weighted
    residuals and their exact Jacobian with respect to the tracked parameters' ``z`` (``paths``, their
    ``distributions``, each ``normal`` or ``lognormal``), through the fit's residual function (the
    same compiled program as ``fcsjax fit`` on records shaped alike). ``centre`` and ``spread`` (in
    ``z``) place the fit's bounds (:data:`REACH`). ValueError where the model cannot follow the record
    at ``z`` (the solver fails)."""
    import jax
    import jax.numpy as jnp

    from identification.fit import FitParameter, residual_function
    from identification.fit.model import SolverConfig

    fps = []
    for path, dist, c, s in zip(paths, distributions, centre, spread):
        if dist == "lognormal":
            x = math.exp(c)
            fps.append(FitParameter(path, x, x / REACH, x * REACH))
        elif dist == "normal":
            half = REACH * max(float(s), 1e-12 * max(abs(c), 1.0))
            fps.append(FitParameter(path, float(c), float(c) - half, float(c) + half))
        else:
            raise ValueError(f"{path}: distribution {dist!r}: normal or lognormal")
    config = SolverConfig() if config is None else config
    residuals, everything = residual_function(list(experiments), fps, dataclasses.replace(config, adjoint="forward"))
    if len(everything) != len(fps):
        raise ValueError("a record to track has fitted parameters of its own: track shared parameters only")

    def evaluate(z):
        z = np.asarray(z, dtype=float)
        x = [math.exp(v) if d == "lognormal" else float(v) for v, d in zip(z, distributions)]
        u = jnp.asarray([fp.to_u(v) for fp, v in zip(fps, x)])
        r, ok, jac = residuals.with_jacobian(u)
        if not bool(ok):
            raise ValueError("the model could not follow the record (the solver failed)")
        # dz/du: of log x for a lognormal parameter, of x for a normal one
        dzdu = np.array([float(jax.grad(fp.to_x)(u[j])) / (x[j] if d == "lognormal" else 1.0)
                         for j, (fp, d) in enumerate(zip(fps, distributions))])
        return np.asarray(r, dtype=float), np.asarray(jac, dtype=float) / dzdu

    return evaluate
