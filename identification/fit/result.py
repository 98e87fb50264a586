"""A fit's result and its statistics: :class:`FitResult`, the state a running fit keeps
(:class:`FitState`), the Gauss-Newton covariance, the diagnostics."""

from __future__ import annotations

import dataclasses
import time

import jax
import numpy as np

from fcsjax.physics.params import as_arrays, get
from fcsjax.solve.simulate import SolverConfig
from identification.fit.model import FitParameter, simulate_experiment, with_values
from identification.fit.verdicts import (
    CONVERGED,
    FAILED,
    INTERRUPTED,
    MODEL_ERROR,
    STATIONARY,
    Stop,
    noise_test,
    verdict,
)


@dataclasses.dataclass
class FitResult:
    names: list
    estimates: np.ndarray  # SI
    initial: np.ndarray
    std_errors: np.ndarray
    correlation: np.ndarray
    cost_initial: float
    cost_final: float
    iterations: int
    converged: bool
    wall_s: float
    history: list  # cost per iteration
    rms_residual: dict  # "experiment/channel" -> rms of (simulated - measured), SI
    residual_variance: float
    n_residuals: int
    stopped: str  # why the last iterations ended, for people (Stop.message); the code branches on status
    identifiability: list  # lines naming strongly correlated or poorly determined parameters, and model-error flags
    fitted_outputs: list = dataclasses.field(default_factory=list)  # per experiment {channel: simulated at the estimate, SI}
    initial_outputs: list = dataclasses.field(default_factory=list)  # per experiment {channel: simulated at the initial values}
    diagnostics: dict = dataclasses.field(default_factory=dict)  # consistency of the experiments, whiteness per channel
    coarse_iterations: int = 0  # leading entries of history at loosened solver tolerances (levenberg_marquardt)
    status: str = CONVERGED  # one of STATUSES (verdict)
    reason: str = ""  # the figures behind the status
    next: str = ""  # what to try where the status is not converged
    noise: dict = dataclasses.field(default_factory=dict)  # noise_test at the estimate
    global_search: dict | None = None  # what the global step did (None: it did not run)

    def parameters(self) -> dict:
        return {n: dict(estimate=float(x), std_error=float(s), initial=float(i))
                for n, x, s, i in zip(self.names, self.estimates, self.std_errors, self.initial)}


def identifiability_report(names, est, se, corr, threshold=0.95, rel=0.5) -> list[str]:
    lines = []
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            if abs(corr[i, j]) > threshold:
                lines.append(f"{names[i]} and {names[j]} are strongly correlated (r = {corr[i, j]:+.3f}): the data "
                             "determine a combination of them, not each")
    for n, x, s in zip(names, est, se):
        if not np.isfinite(s) or s > rel * abs(x):
            lines.append(f"{n} is poorly determined (standard error {s:.3g} against {x:.3g})")
    return lines


@dataclasses.dataclass
class FitState:
    """What a running fit has reached: the best point so far (``u``, with its residuals ``r``, success
    ``ok`` and Jacobian ``jac`` in u), the residuals at the initial values and the cost history. A
    caller that stops a fit from outside (``fcsjax fit`` on Ctrl-C) reports it with :func:`result_from_state`."""

    u: object = None
    r: object = None
    ok: object = None
    jac: object = None
    r_initial: object = None
    history: list = dataclasses.field(default_factory=list)
    t0: float = dataclasses.field(default_factory=time.perf_counter)
    coarse_iterations: int = 0  # leading entries of history at loosened tolerances (levenberg_marquardt)

    def reached(self, u, r, ok, jac) -> None:
        if self.r_initial is None:
            self.r_initial = np.asarray(r)
        self.u, self.r, self.ok, self.jac = u, np.asarray(r), ok, np.asarray(jac)



def diagnose(experiments, fit_params, values, config: SolverConfig) -> list[str]:
    """Simulate each experiment at ``values`` of ``fit_params`` (shared, then every experiment's own):
    one line per experiment whose simulation fails, naming it, where the solve stopped and why."""
    lines, k, n_shared = [], 0, len(fit_params) - sum(len(e.local) for e in experiments)
    shared, local = fit_params[:n_shared], fit_params[n_shared:]
    for e in experiments:
        own = local[k:k + len(e.local)]
        vals = list(values[:n_shared]) + list(values[n_shared + k:n_shared + k + len(e.local)])
        k += len(e.local)
        params = with_values(e.params, list(shared) + list(own), vals)
        tr = simulate_experiment(e, params, config if e.config is None else
                                 dataclasses.replace(e.config, adjoint=config.adjoint))
        finite = all(bool(np.all(np.isfinite(np.asarray(tr.outputs[c])))) for c in e.channels() if c in tr.outputs)
        if not (bool(np.all(np.asarray(tr.ok))) and finite):
            scales = getattr(e.system, "held", e.system).scales(as_arrays(params))
            lines.append(f"experiment {e.name!r}: {tr.describe_failure(scales)}")
    return lines


def finish(experiments, shared, everything, value_jac, best_u, history, stopped: Stop, t0, config=None, failed_u=None,
            state: FitState | None = None, searched: dict | None = None):
    """The :class:`FitResult` at ``best_u`` (its residuals and Jacobian from ``state`` where it holds
    that point), with a failed simulation's diagnosis added to ``stopped``'s message."""
    if stopped.kind == FAILED and config is not None:
        why = diagnose(experiments, everything, [float(fp.to_x(failed_u[j])) for j, fp in enumerate(everything)], config)
        stopped = stopped.said((": " + "; ".join(why)) if why else
                               " (every experiment solves alone: check the records' lengths)")
    if state is not None and state.u is not None and np.array_equal(np.asarray(state.u), np.asarray(best_u)):
        at_best = (state.r, state.ok, state.jac)
    elif stopped.kind == INTERRUPTED:
        raise KeyboardInterrupt  # stopped before the first evaluation: nothing to report
    else:
        at_best = value_jac(best_u)
    r_initial = None if state is None else state.r_initial
    with np.errstate(all="ignore"):  # a failed fit's infinite cost: its statistics are NaN, said once above
        return statistics(experiments, shared, everything, at_best, best_u, history, stopped, t0, r_initial,
                          searched=searched)


def result_from_state(experiments, shared, state: FitState,
                      stopped: Stop = Stop(INTERRUPTED, "interrupted (best parameters so far kept)")):
    """The :class:`FitResult` of a fit stopped from outside at ``state``'s best point (numpy only, no solve);
    None if the fit had not finished its first evaluation."""
    if state.u is None:
        return None
    experiments = list(experiments)
    everything = list(shared) + [fp for e in experiments for fp in e.local]
    with np.errstate(all="ignore"):
        res = statistics(experiments, shared, everything, (state.r, state.ok, state.jac), state.u,
                         list(state.history), stopped, state.t0, state.r_initial)
    return dataclasses.replace(res, coarse_iterations=state.coarse_iterations)


def _outputs_from_residuals(experiments, r) -> list:
    """Per experiment ``{channel: data + sigma r}``: the simulation the residuals ``r`` came from."""
    out, offset = [], 0
    for e in experiments:
        d = {}
        for c in e.channels():
            m = int(e.data[c].shape[0])
            d[c] = np.asarray(e.data[c], dtype=float) + float(e.sigma[c]) * np.asarray(r[offset:offset + m])
            offset += m
        out.append(d)
    return out


def statistics(experiments, shared, everything, at_best, best_u, history, stopped: Stop, t0, r_initial=None,
               searched: dict | None = None):
    """The :class:`FitResult` at ``best_u`` from its ``(r, ok, jac)``: estimates, the Gauss-Newton
    covariance, the residuals per channel, the diagnostics and the verdict (:func:`verdict`)."""
    r, ok, jac = (np.asarray(a) for a in at_best)
    x = np.asarray([float(fp.to_x(best_u[j])) for j, fp in enumerate(everything)])
    dxdu = np.asarray([float(jax.grad(fp.to_x)(best_u[j])) for j, fp in enumerate(everything)])
    jac_x = jac / dxdu  # residuals per SI unit of each parameter
    n, p = r.size, x.size
    s2 = float(r @ r) / max(n - p, 1)
    cov, se, corr = covariance(jac_x, x, s2)

    # rms of the physical misfit per experiment and channel
    rms, offset = {}, 0
    for e in experiments:
        for c in e.channels():
            m = int(e.data[c].shape[0])
            rms[f"{e.name}/{c}"] = float(np.sqrt(np.mean((r[offset:offset + m] * float(e.sigma[c])) ** 2)))
            offset += m
    names = [fp.name if j < len(shared) else f"{fp.name}@{_owner(experiments, j - len(shared))}"
             for j, fp in enumerate(everything)]
    test = noise_test(r, p)
    said = verdict(stopped, test, searched)
    diag = _diagnostics(experiments, shared, names, jac_x, r, x, s2, stopped.kind == STATIONARY, said["status"])
    return FitResult(
        names=names, estimates=x, initial=np.asarray([fp.initial for fp in everything]), std_errors=se,
        correlation=corr, cost_initial=history[0] if history else float("nan"), cost_final=0.5 * float(r @ r),
        iterations=len(history), converged=said["status"] == CONVERGED, wall_s=time.perf_counter() - t0,
        history=history, rms_residual=rms, residual_variance=s2, n_residuals=n, stopped=stopped.message,
        identifiability=identifiability_report(names, x, se, corr) + diag.pop("notes"),
        fitted_outputs=_outputs_from_residuals(experiments, r),
        initial_outputs=[] if r_initial is None else _outputs_from_residuals(experiments, r_initial),
        diagnostics=diag, status=said["status"], reason=said["reason"], next=said["next"], noise=test,
        global_search=searched,
    )


def _diagnostics(experiments, shared, names, jac_x, r, x, s2, converged, status=CONVERGED) -> dict:
    """:mod:`identification.diagnostics` of a fit: the experiments' consistency, each channel's
    whiteness, and the notes (lines) naming what they flag."""
    from identification import diagnostics

    rows, local_columns, offset, col = [], [], 0, len(shared)
    white, notes = {}, []
    for e in experiments:
        start = offset
        dt = float(np.median(np.diff(np.asarray(e.ts)))) if e.ts.shape[0] > 1 else 1.0
        for c in e.channels():
            m = int(e.data[c].shape[0])
            w = diagnostics.whiteness(r[offset:offset + m], dt)
            white[f"{e.name}/{c}"] = w
            if not w["white"]:
                notes.append(f"the residual of {e.name}/{c} is not white (Ljung-Box p = {w['p_value']:.2g} over "
                             f"{w['lags']} lags, lag-1 autocorrelation {w['lag1_autocorrelation']:+.2f}, spectrum "
                             f"peak at {w['spectrum_peak_Hz']:.3g} Hz): the model does not follow the record there")
            offset += m
        rows.append(slice(start, offset))
        local_columns.append(list(range(col, col + len(e.local))))
        col += len(e.local)
    if not (np.all(np.isfinite(jac_x)) and np.all(np.isfinite(r)) and s2 > 0):
        cons = dict(applicable=False, why="the fit has no finite Jacobian")
    else:
        cons = diagnostics.consistency(jac_x, r, x, s2, rows, local_columns, len(shared), names,
                                       [e.name for e in experiments], converged)
    if cons.get("applicable") and not cons["consistent"]:
        w = cons["worst"]
        own = cons["experiments"][w["experiment"]][w["parameter"]]
        joint = cons["joint"][w["parameter"]]
        notes.append(f"the experiments disagree (chi-squared {cons['statistic']:.4g} on {cons['dof']} dof, p = "
                     f"{cons['p_value']:.2g}): {w['experiment']} alone puts {w['parameter']} at {own['estimate']:.6g} "
                     f"+- {own['std_error']:.3g}, the joint fit at {joint['estimate']:.6g} +- {joint['std_error']:.3g} "
                     f"({w['z']:+.1f} standard errors); " + (
                         "the model lacks something that differs between the records (entrained air, temperature, "
                         "a sensor), so a shared estimate is an average of unlike values" if status == MODEL_ERROR else
                         "the joint fit may sit in a local minimum (see its status), or the model lacks something "
                         "that differs between the records (entrained air, temperature, a sensor)"))
    return dict(consistency=cons, whiteness=white, notes=notes)


def covariance(jac_x, x, s2, max_condition=1e12):
    """Gauss-Newton covariance ``s2 (J^T J)^-1``, computed on parameters scaled by their values; where
    ``J^T J`` is singular or nearly so (a parameter the data do not see), infinite standard errors."""
    p = x.size
    scale = np.where(x != 0, np.abs(x), 1.0)
    info = (jac_x * scale).T @ (jac_x * scale)
    w, v = np.linalg.eigh(info)
    if not np.all(np.isfinite(w)) or w[0] <= w[-1] / max_condition:
        se = np.full(p, np.inf)
        weak = np.abs(v[:, 0]) > 0.1  # the parameters in the unseen direction
        se[~weak] = np.sqrt(s2 / np.clip(np.diag(info)[~weak], 1e-300, None)) * scale[~weak]  # conditional
        return np.full((p, p), np.nan), se, np.full((p, p), np.nan)
    cov_scaled = s2 * (v / w) @ v.T
    cov = cov_scaled * np.outer(scale, scale)
    se = np.sqrt(np.diag(cov))
    return cov, se, cov / np.outer(se, se)


def _owner(experiments, k):
    for e in experiments:
        if k < len(e.local):
            return e.name
        k -= len(e.local)
    raise IndexError(k)


def true_value(params, fp: FitParameter) -> float:
    """The value of ``fp`` in a parameter tree (its first path)."""
    return float(get(params, fp.paths[0]))
