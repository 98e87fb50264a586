"""Why a fit's iterations ended (:class:`Stop`) and what the fit concludes (:func:`verdict`): the
noise test on the residuals and the fixed vocabulary of statuses."""

from __future__ import annotations

import dataclasses
import enum
import math

import numpy as np


class StopKind(enum.StrEnum):
    """Why an optimiser's iterations ended (:attr:`Stop.kind`): what the code branches on, never the
    message. A ``str`` enum: it compares equal to, and writes to JSON as, its value."""

    STATIONARY = "stationary"  # at a minimum to the solver's accuracy (or the gradient or the cost stopped moving)
    BUDGET = "budget"  # the iteration budget spent first
    INTERRUPTED = "interrupted"  # Ctrl-C, or the stop event set
    FAILED = "failed"  # the simulation failed at the point reached


STATIONARY, BUDGET, INTERRUPTED, FAILED = (StopKind.STATIONARY, StopKind.BUDGET, StopKind.INTERRUPTED,
                                           StopKind.FAILED)


@dataclasses.dataclass(frozen=True)
class Stop:
    """Why an optimiser's iterations ended: ``kind`` (a :class:`StopKind`) and ``message``, for people."""

    kind: StopKind
    message: str

    def __post_init__(self):
        try:
            object.__setattr__(self, "kind", StopKind(self.kind))
        except ValueError:
            raise ValueError(f"unknown stop kind {self.kind!r}") from None

    def said(self, more: str) -> Stop:
        """The same stop with ``more`` added to its message."""
        return Stop(self.kind, self.message + more)


class Status(enum.StrEnum):
    """The verdict of a fit (:attr:`FitResult.status`): a small fixed vocabulary, written to
    ``fit.json`` as its value."""

    CONVERGED = "converged"  # at a minimum, residuals consistent with the stated noise (chi-squared test)
    LOCAL_MINIMUM = "local_minimum_suspected"  # at a minimum the data do not support, no global step run
    MODEL_ERROR = "model_error_suspected"  # the same after the global step found no lower minimum
    BUDGET_EXHAUSTED = "budget_exhausted"
    INTERRUPTED = "interrupted"
    SIMULATION_FAILED = "simulation_failed"


CONVERGED, LOCAL_MINIMUM, MODEL_ERROR = Status.CONVERGED, Status.LOCAL_MINIMUM, Status.MODEL_ERROR
BUDGET_EXHAUSTED, INTERRUPTED_STATUS, SIMULATION_FAILED = (Status.BUDGET_EXHAUSTED, Status.INTERRUPTED,
                                                           Status.SIMULATION_FAILED)
STATUSES = tuple(Status)

CHI2_ALPHA = 1e-3
"""The residuals are consistent with the stated noise unless ``sum r^2`` exceeds the chi-squared
quantile ``1 - CHI2_ALPHA`` on ``n - p`` degrees of freedom: with 3000 residuals a residual variance
above 1.08 fails, with 9000 above 1.05 (the right model with the right noise fails one fit in a
thousand)."""


def noise_test(r, n_params: int) -> dict:
    """The chi-squared test of the normalised residuals ``r`` (``p`` parameters fitted) against the
    stated noise: statistic ``sum r^2`` on ``n - p`` degrees of freedom, its upper-tail p-value, the
    residual variance and the largest one the test accepts."""
    from scipy import stats

    r = np.asarray(r, dtype=float)
    dof = max(r.size - n_params, 1)
    stat = float(r @ r) if np.all(np.isfinite(r)) else math.inf
    p_value = float(stats.chi2.sf(stat, dof)) if math.isfinite(stat) else 0.0
    return dict(statistic=stat, dof=dof, p_value=p_value, residual_variance=stat / dof,
                variance_limit=float(stats.chi2.isf(CHI2_ALPHA, dof)) / dof,
                consistent=bool(p_value >= CHI2_ALPHA), alpha=CHI2_ALPHA)


def verdict(stop: Stop, test: dict, searched: dict | None) -> dict:
    """The fit's status (one of :data:`STATUSES`) from why its iterations ended, the noise test at its
    end (:func:`noise_test`) and its global step (None where none ran): ``status``, ``reason`` (the
    figures behind it) and ``next`` (what to try, empty when converged)."""
    s2, limit = test["residual_variance"], test["variance_limit"]
    figures = f"residual variance {s2:.3g} where the stated noise allows up to {limit:.3g} (chi-squared p = " \
              f"{test['p_value']:.2g} on {test['dof']} dof)"
    if stop.kind == INTERRUPTED:
        return dict(status=INTERRUPTED_STATUS, reason=stop.message, next="run it again to finish")
    if stop.kind == FAILED:
        return dict(status=SIMULATION_FAILED, reason=stop.message,
                    next="check the initial values, the bounds, the inputs and the window")
    if stop.kind == BUDGET:
        return dict(status=BUDGET_EXHAUSTED, reason=f"{stop.message} before a minimum, at {figures}",
                    next="raise [fit] max_iterations, or start nearer the minimum")
    scanned = "" if searched is None else (
        f"; the global step ({searched['evaluations']} scan points over the bounds, {searched['refinements']} "
        "descent(s) from them) found no lower minimum")
    if test["consistent"]:
        if searched and searched.get("improved"):
            scanned = (f"; the first minimum reached (cost {searched['first_cost']:.4g}) was a local one: the global "
                       f"step ({searched['evaluations']} scan points over the bounds, {searched['refinements']} "
                       "descent(s) from them) went on to this one")
        return dict(status=CONVERGED, reason=f"at a minimum with {figures}{scanned}", next="")
    if searched is None:
        return dict(status=LOCAL_MINIMUM, reason=f"at a minimum the data do not support: {figures}; it may be a "
                    "local minimum (no global step ran)",
                    next='let the global step run ([fit] global_search = "auto", the default with method "lm"), '
                         "try multiple shooting ([fit] shooting_segments = 4), or start nearer")
    return dict(status=MODEL_ERROR, reason=f"at the lowest minimum found, {figures}{scanned}: the model lacks "
                f"something the records hold, or the noise levels are understated (by {math.sqrt(s2):.2g}x if "
                "the model is right)",
                next="compare the noise levels with a quiet stretch of a record; read the residual plots and the "
                     "whiteness and consistency notes; fit what could differ (entrained air, an experiment's own "
                     "bulk modulus or offsets, friction)")
