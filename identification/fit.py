"""Fit physical parameters to bench records through the differentiable model, with their uncertainty.

An :class:`Experiment` is one record: a system (the single-actuator :class:`fcsjax.Rig`, or the
active-active plant), its parameters apart from the fitted ones, the inputs that drove it (for a
measured record, :class:`fcsjax.signals.Sampled` signals of the logged columns), the sample times, and
the measured channels with the noise level of each (SI). Several experiments share the fitted
parameters of one :func:`fit`.

The residual of channel c at sample k is ``(simulated - measured) / sigma_c``: with the right noise
levels it is a unit normal, and the cost ``0.5 sum r^2`` is the negative log-likelihood. Each bounded
parameter is fitted in an unconstrained coordinate ``u`` (:class:`FitParameter`): ``x = lo (hi/lo)^s(u)``
with ``s`` the logistic function where the bounds are positive (log scale), ``lo + (hi - lo) s(u)``
otherwise. The Jacobian of the residuals is exact, by forward-mode differentiation through the stiff
solve (``jax.jacfwd``: one tangent per fitted parameter, cheaper than reverse mode for a handful of
them). The default optimiser is Levenberg-Marquardt on that Jacobian, the natural method for a
least-squares cost; optax's L-BFGS (backtracking line search) and Adam take the gradient ``J^T r``
instead (``method="lbfgs"`` / ``"adam"``; on the rig example below L-BFGS stalls in the bounded
coordinates where LM converges in a few iterations). At the end the Gauss-Newton covariance is
``s^2 (J^T J)^-1`` with the residual variance ``s^2 = sum r^2 / (n - p)``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from fcsjax.params import as_arrays, field_meta, get, replace
from fcsjax.simulate import SolverConfig, _simulate


@dataclasses.dataclass(frozen=True)
class FitParameter:
    """A fitted parameter: its dotted ``path`` in the parameter tree (SI values), start and bounds.

    ``path`` may name several tree paths at once (``("actuator_1.x", "actuator_2.x")``: one value for
    both actuators). ``lower < initial < upper`` strictly.
    """

    path: str | tuple
    initial: float
    lower: float
    upper: float

    def __post_init__(self):
        if not (math.isfinite(self.lower) and math.isfinite(self.upper) and self.lower < self.upper):
            raise ValueError(f"{self.name}: bounds must be finite with lower < upper, got [{self.lower}, {self.upper}]")
        if not self.lower < self.initial < self.upper:
            raise ValueError(f"{self.name}: initial value {self.initial:g} is not strictly inside "
                             f"[{self.lower:g}, {self.upper:g}]")

    @property
    def paths(self) -> tuple:
        return (self.path,) if isinstance(self.path, str) else tuple(self.path)

    @property
    def name(self) -> str:
        return self.paths[0] if len(self.paths) == 1 else " = ".join(self.paths)

    @property
    def log(self) -> bool:
        return self.lower > 0

    def to_x(self, u):
        s = jax.nn.sigmoid(u)
        if self.log:
            return jnp.exp(math.log(self.lower) + (math.log(self.upper) - math.log(self.lower)) * s)
        return self.lower + (self.upper - self.lower) * s

    def to_u(self, x: float) -> float:
        if self.log:
            s = (math.log(x) - math.log(self.lower)) / (math.log(self.upper) - math.log(self.lower))
        else:
            s = (x - self.lower) / (self.upper - self.lower)
        return math.log(s / (1.0 - s))


class Experiment(eqx.Module):
    """One record to fit: ``system`` driven by ``inputs`` from ``params``, measured ``data`` at ``ts``.

    ``data`` and ``sigma`` map output names (see :mod:`fcsjax.io`) to the measured array (SI) and its
    noise standard deviation (SI). ``local`` are this experiment's own fitted parameters (a sensor
    offset, say), next to the shared ones of :func:`fit`.
    """

    system: object = eqx.field(static=True)
    params: object
    inputs: object
    ts: jax.Array
    data: dict
    sigma: dict
    name: str = eqx.field(static=True, default="experiment")
    local: tuple = eqx.field(static=True, default=())

    def channels(self) -> list[str]:
        return sorted(self.data)


def with_values(params, fit_params, values):
    """``params`` with each FitParameter's paths set to its value."""
    for fp, v in zip(fit_params, values):
        for path in fp.paths:
            params = replace(params, path, v)
    return params


def check_paths(params, fit_params) -> None:
    """Raise ValueError naming a fitted path that the parameter tree does not have."""
    for fp in fit_params:
        for path in fp.paths:
            field_meta(params, path)  # ParameterError (a ValueError) names the path and the options


def simulate_experiment(e: Experiment, params, config: SolverConfig):
    return _simulate(e.system, as_arrays(params), as_arrays(e.inputs), e.ts, None, config)


def residual_function(experiments, shared, config: SolverConfig) -> Callable:
    """``u -> (r, ok)``: all normalised residuals, concatenated, for unconstrained coordinates ``u``
    (the shared parameters first, then each experiment's own in order)."""
    layout, k = [], len(shared)
    for e in experiments:
        layout.append(list(range(len(shared))) + list(range(k, k + len(e.local))))
        k += len(e.local)
    everything = list(shared) + [fp for e in experiments for fp in e.local]

    def residuals(u):
        x = [fp.to_x(u[j]) for j, fp in enumerate(everything)]
        rs, ok = [], jnp.asarray(True)
        for e, idx in zip(experiments, layout):
            fps = [everything[j] for j in idx]
            tr = simulate_experiment(e, with_values(e.params, fps, [x[j] for j in idx]), config)
            ok = ok & tr.ok
            for c in e.channels():
                rs.append((tr.outputs[c] - e.data[c]) / e.sigma[c])
        return jnp.concatenate(rs), ok

    return residuals, everything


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
    stopped: str  # why the iterations ended
    identifiability: list  # lines naming strongly correlated or poorly determined parameters

    def parameters(self) -> dict:
        return {n: dict(estimate=float(x), std_error=float(s), initial=float(i))
                for n, x, s, i in zip(self.names, self.estimates, self.std_errors, self.initial)}


def _identifiability(names, est, se, corr, threshold=0.95, rel=0.5) -> list[str]:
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


def fit(experiments, shared, *, method: str = "lm", max_iterations: int = 100, rtol: float = 1e-9,
        gtol: float = 1e-8, learning_rate: float = 0.05, patience: int = 5, config: SolverConfig = SolverConfig(),
        progress: Callable | None = None) -> FitResult:
    """Fit the ``shared`` :class:`FitParameter` list (and each experiment's ``local`` ones) to the records.

    Stops when the cost changes by less than ``rtol`` of itself for ``patience`` iterations, when the
    gradient's norm (in u) falls below ``gtol``, or after ``max_iterations``; Ctrl-C stops it too,
    keeping the best parameters found so far. ``progress(iteration, cost)`` is called every iteration.
    """
    experiments = list(experiments)
    # Forward mode through the solver: jacfwd with one tangent per parameter.
    config = SolverConfig(solver=config.solver, rtol=config.rtol, atol=config.atol, max_steps=config.max_steps,
                          dtmax=config.dtmax, adjoint="forward")
    for e in experiments:
        check_paths(e.params, list(shared) + list(e.local))
    residuals, everything = residual_function(experiments, shared, config)
    u0 = jnp.asarray([fp.to_u(fp.initial) for fp in everything])

    def cost(u):
        r, ok = residuals(u)
        return jnp.where(ok, 0.5 * jnp.sum(r * r), jnp.inf)

    @jax.jit
    def value_jac(u):
        r, ok = residuals(u)
        jac = jax.jacfwd(lambda v: residuals(v)[0])(u)
        return r, ok, jac

    if method == "lm":
        return _finish(experiments, shared, everything, value_jac, *_levenberg_marquardt(
            value_jac, jax.jit(cost), u0, max_iterations, rtol, gtol, progress))
    if method == "lbfgs":
        opt = optax.lbfgs(linesearch=optax.scale_by_backtracking_linesearch(max_backtracking_steps=20))
    elif method == "adam":
        opt = optax.adam(learning_rate)
    else:
        raise ValueError(f"unknown optimiser {method!r} (choose lm, lbfgs or adam)")

    @jax.jit
    def step(u, state):
        r, ok, jac = value_jac(u)
        value = jnp.where(ok, 0.5 * jnp.sum(r * r), jnp.inf)
        g = jac.T @ r
        if method == "lbfgs":
            updates, state = opt.update(g, state, u, value=value, grad=g, value_fn=cost)
        else:
            updates, state = opt.update(g, state, u)
        return optax.apply_updates(u, updates), state, value, g

    t0 = time.perf_counter()
    state = opt.init(u0)
    u, best_u, best = u0, u0, math.inf
    history, stopped, quiet = [], f"{max_iterations} iterations", 0
    try:
        for it in range(max_iterations):
            u_next, state, value, g = step(u, state)
            value = float(value)
            history.append(value)
            if progress is not None:
                progress(it, value)
            if value < best:
                quiet = quiet + 1 if best - value < rtol * abs(value) else 0
                best, best_u = value, u
            else:
                quiet += 1
            if not math.isfinite(value):
                stopped = "the simulation failed at the current parameters"
                break
            if float(jnp.linalg.norm(g)) < gtol:
                stopped = "gradient below gtol"
                break
            if quiet >= patience:
                stopped = f"cost changed less than rtol for {patience} iterations"
                break
            u = u_next
    except KeyboardInterrupt:
        stopped = "interrupted (best parameters so far kept)"
    return _finish(experiments, shared, everything, value_jac, best_u, history, stopped, t0)


def _levenberg_marquardt(value_jac, cost, u0, max_iterations, rtol, gtol, progress):
    """Levenberg-Marquardt on the exact Jacobian (Marquardt's diagonal scaling; the damping halves on
    success and grows 4x on failure). Returns ``(u, history, stopped, t0)``."""
    t0 = time.perf_counter()
    u, history, lam, stopped = u0, [], 1e-3, f"{max_iterations} iterations"
    try:
        r, ok, jac = value_jac(u)
        value = float(0.5 * jnp.sum(r * r)) if bool(ok) else math.inf
        for it in range(max_iterations):
            history.append(value)
            if progress is not None:
                progress(it, value)
            if not math.isfinite(value):
                stopped = "the simulation failed at the initial parameters"
                break
            jn, rn = np.asarray(jac), np.asarray(r)
            g = jn.T @ rn
            if np.linalg.norm(g) < gtol:
                stopped = "gradient below gtol"
                break
            h = jn.T @ jn
            d = np.diag(h).copy()
            d[d <= 0] = 1.0
            for _ in range(12):
                step = -np.linalg.solve(h + lam * np.diag(d), g)
                trial = u + jnp.asarray(step)
                c = float(cost(trial))
                if c < value:
                    lam = max(lam / 2.0, 1e-9)
                    break
                lam *= 4.0
            else:
                stopped = "no step lowers the cost (at a minimum to the solver's accuracy)"
                break
            improvement = value - c
            u = trial
            r, ok, jac = value_jac(u)
            value = float(0.5 * jnp.sum(r * r))
            if improvement < rtol * value:
                history.append(value)
                stopped = "cost changed less than rtol"
                break
    except KeyboardInterrupt:
        stopped = "interrupted (best parameters so far kept)"
    return u, history, stopped, t0


def _finish(experiments, shared, everything, value_jac, best_u, history, stopped, t0):
    r, ok, jac = (np.asarray(a) for a in value_jac(best_u))
    x = np.asarray([float(fp.to_x(best_u[j])) for j, fp in enumerate(everything)])
    dxdu = np.asarray([float(jax.grad(fp.to_x)(best_u[j])) for j, fp in enumerate(everything)])
    jac_x = jac / dxdu  # residuals per SI unit of each parameter
    n, p = r.size, x.size
    s2 = float(r @ r) / max(n - p, 1)
    cov, se, corr = _covariance(jac_x, x, s2)

    # rms of the physical misfit per experiment and channel
    rms, offset = {}, 0
    for e in experiments:
        for c in e.channels():
            m = int(e.data[c].shape[0])
            rms[f"{e.name}/{c}"] = float(np.sqrt(np.mean((r[offset:offset + m] * float(e.sigma[c])) ** 2)))
            offset += m
    names = [fp.name if j < len(shared) else f"{fp.name}@{_owner(experiments, j - len(shared))}"
             for j, fp in enumerate(everything)]
    converged = stopped.startswith(("gradient", "cost changed", "no step"))
    return FitResult(
        names=names, estimates=x, initial=np.asarray([fp.initial for fp in everything]), std_errors=se,
        correlation=corr, cost_initial=history[0] if history else float("nan"), cost_final=0.5 * float(r @ r),
        iterations=len(history), converged=converged, wall_s=time.perf_counter() - t0, history=history,
        rms_residual=rms, residual_variance=s2, n_residuals=n, stopped=stopped,
        identifiability=_identifiability(names, x, se, corr),
    )


def _covariance(jac_x, x, s2, max_condition=1e12):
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
