"""Fit physical parameters to bench records through the differentiable model, with their uncertainty.

An :class:`Experiment` is one record: a system (the single-actuator :class:`fcsjax.Rig`, or the
active-active plant), its parameters apart from the fitted ones, the inputs that drove it (for a
measured record, :class:`fcsjax.physics.signals.Sampled` signals of the logged columns), the sample times, and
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
instead (``method="lbfgs"`` / ``"adam"``). On the shipped example (identification/example) both
reach the same minimum: LM in 6 iterations, L-BFGS in 19 (each with line-search evaluations); on a
shorter 5-300 Hz chirp record L-BFGS stops 15-30 % off where LM converges (a known failure, kept as
a strict xfail in tests/test_identification.py): LM is the default for that reason.
At the end the Gauss-Newton covariance is ``s^2 (J^T J)^-1`` with the residual variance ``s^2 = sum r^2 / (n - p)``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from fcsjax.physics.params import as_arrays, field_meta, get, replace
from fcsjax.solve.closed_loop import ClosedLoop
from fcsjax.solve.simulate import SolverConfig, Trajectory, simulate_arrays

# Why an optimiser's iterations ended (Stop.kind): what the code branches on, never the message.
STATIONARY = "stationary"  # at a minimum to the solver's accuracy (or the gradient or the cost stopped moving)
BUDGET = "budget"  # the iteration budget spent first
INTERRUPTED = "interrupted"  # Ctrl-C, or the stop event set
FAILED = "failed"  # the simulation failed at the point reached


@dataclasses.dataclass(frozen=True)
class Stop:
    """Why an optimiser's iterations ended: ``kind`` (:data:`STATIONARY`, :data:`BUDGET`,
    :data:`INTERRUPTED` or :data:`FAILED`) and ``message``, for people."""

    kind: str
    message: str

    def __post_init__(self):
        if self.kind not in (STATIONARY, BUDGET, INTERRUPTED, FAILED):
            raise ValueError(f"unknown stop kind {self.kind!r}")

    def said(self, more: str) -> Stop:
        """The same stop with ``more`` added to its message."""
        return Stop(self.kind, self.message + more)


# The verdict of a fit (FitResult.status): a small fixed vocabulary.
CONVERGED = "converged"  # at a minimum, residuals consistent with the stated noise (chi-squared test)
LOCAL_MINIMUM = "local_minimum_suspected"  # at a minimum the data do not support, no global step run
MODEL_ERROR = "model_error_suspected"  # the same after the global step found no lower minimum
BUDGET_EXHAUSTED = "budget_exhausted"
INTERRUPTED_STATUS = "interrupted"
SIMULATION_FAILED = "simulation_failed"
STATUSES = (CONVERGED, LOCAL_MINIMUM, MODEL_ERROR, BUDGET_EXHAUSTED, INTERRUPTED_STATUS, SIMULATION_FAILED)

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

    ``data`` and ``sigma`` map output names (see :mod:`fcsjax.files.records`) to the measured array (SI) and its
    noise standard deviation (SI). ``local`` are this experiment's own fitted parameters (a sensor
    offset, say), next to the shared ones of :func:`fit`; ``config`` its own solver settings (a
    closed-loop record beside open-loop ones, say), the fit's when None.
    """

    system: object = eqx.field(static=True)
    params: object
    inputs: object
    ts: jax.Array
    data: dict
    sigma: dict
    name: str = eqx.field(static=True, default="experiment")
    local: tuple = eqx.field(static=True, default=())
    config: object = eqx.field(static=True, default=None)  # its own SolverConfig (None: the fit's)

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


def _trajectory(system, params, inputs, ts, config: SolverConfig):
    """The system's outputs at ``ts``: an open-loop plant from its equilibrium at ``ts[0]``, the closed
    loop from its trim there, sampled at its own instants (``ts`` steps by its period). For the closed
    loop ``ok`` includes the trim's success."""
    if isinstance(system, ClosedLoop):
        tts, states, outputs, result, steps, trim_ok = system.run(params, inputs, ts.shape[0], config, None, ts[0])
        return Trajectory(ts=tts, states=states, outputs=outputs, result=diffrax.RESULTS.where(
            trim_ok, result, diffrax.RESULTS.nonlinear_divergence), num_steps=steps, equilibrium_ok=trim_ok)
    return simulate_arrays(system, params, inputs, ts, None, config)


def simulate_experiment(e: Experiment, params, config: SolverConfig):
    """Simulate ``e``'s system with ``params`` (jitted once per structure)."""
    return _simulate_jit(e.system, as_arrays(params), as_arrays(e.inputs), jnp.asarray(e.ts), config)


_simulate_jit = eqx.filter_jit(_trajectory)


class _Group(eqx.Module):
    """Experiments of one structure (system, input and parameter trees, record length, fitted channels,
    own parameters), stacked on a leading axis so that one vmapped simulation serves them all."""

    system: object = eqx.field(static=True)
    config: object = eqx.field(static=True)  # the members' own SolverConfig, or None
    channels: tuple = eqx.field(static=True)
    local: tuple = eqx.field(static=True)  # the members' own FitParameters (same paths and bounds)
    members: tuple = eqx.field(static=True)  # index of each member in the experiment list
    local_index: tuple = eqx.field(static=True)  # per member, the positions of its own parameters in u
    params: object
    inputs: object
    ts: jax.Array
    data: dict
    sigma: dict


def canonical(fp: FitParameter) -> FitParameter:
    """``fp`` with its initial value replaced by the middle of its bounds: what the compiled
    residuals depend on (the transform), so that other starting values reuse them."""
    mid = math.sqrt(fp.lower * fp.upper) if fp.log else 0.5 * (fp.lower + fp.upper)
    return FitParameter(fp.path, mid, fp.lower, fp.upper)


def _structure(e: Experiment):
    arrays = as_arrays((e.params, e.inputs))
    leaves, treedef = jax.tree.flatten(arrays)
    shapes = tuple(jnp.shape(x) for x in leaves) + (tuple(e.ts.shape),)
    shapes += tuple((c, tuple(jnp.shape(e.data[c]))) for c in e.channels())
    local = tuple((fp.paths, fp.lower, fp.upper) for fp in e.local)
    return (type(e.system), e.system, e.config, treedef, shapes, tuple(e.channels()), local)


def experiment_groups(experiments, n_shared: int) -> tuple:
    """Stack the experiments into :class:`_Group` s (in order of first appearance)."""
    keys, members, k = [], [], n_shared
    local_index = []
    for i, e in enumerate(experiments):
        local_index.append(tuple(range(k, k + len(e.local))))
        k += len(e.local)
        key = _structure(e)
        for j, other in enumerate(keys):
            if other == key:
                members[j].append(i)
                break
        else:
            keys.append(key)
            members.append([i])
    groups = []
    for idx in members:
        es = [experiments[i] for i in idx]

        def stack(get):
            return jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x, dtype=float) for x in xs]),
                                *[as_arrays(get(e)) for e in es])

        groups.append(_Group(
            system=es[0].system, config=es[0].config, channels=tuple(es[0].channels()), local=tuple(es[0].local), members=tuple(idx),
            local_index=tuple(local_index[i] for i in idx), params=stack(lambda e: e.params),
            inputs=stack(lambda e: e.inputs), ts=stack(lambda e: e.ts), data=stack(lambda e: e.data),
            sigma=stack(lambda e: {c: e.sigma[c] for c in e.channels()})))
    return tuple(groups)


def _group_residuals(u, g: _Group, shared: tuple, config: SolverConfig):
    """Residuals (members, channels x samples) and success (members,) of one group at ``u``."""
    x_shared = [fp.to_x(u[j]) for j, fp in enumerate(shared)]
    x_local = jnp.stack([jnp.stack([fp.to_x(u[j]) for fp, j in zip(g.local, idx)]) if idx else jnp.zeros((0,))
                         for idx in g.local_index])

    if g.config is not None:  # the experiments' own settings, differentiated and loosened as the fit's
        config = dataclasses.replace(g.config, adjoint=config.adjoint, tolerance_factor=config.tolerance_factor)

    def one(params, inputs, ts, data, sigma, xl):
        p = with_values(params, list(shared) + list(g.local), x_shared + [xl[k] for k in range(len(g.local))])
        tr = _trajectory(g.system, p, inputs, ts, config)
        r = jnp.concatenate([(tr.outputs[c] - data[c]) / sigma[c] for c in g.channels])
        return r, tr.ok

    return jax.vmap(one)(g.params, g.inputs, g.ts, g.data, g.sigma, x_local)


def _residuals_impl(u, groups: tuple, shared: tuple, config: SolverConfig, n_experiments: int):
    per = [None] * n_experiments
    ok = jnp.asarray(True)
    for g in groups:
        r, ok_g = _group_residuals(u, g, shared, config)
        ok = ok & jnp.all(ok_g)
        for k, i in enumerate(g.members):
            per[i] = r[k]
    return jnp.concatenate(per), ok


_residuals = eqx.filter_jit(_residuals_impl)


@eqx.filter_jit
def _residuals_and_jacobian(u, groups: tuple, shared: tuple, config: SolverConfig, n_experiments: int):
    """``(r, ok, dr/du)``: one forward-mode pass (jacfwd, one tangent per parameter) gives all three."""

    def f(v):
        r, ok = _residuals_impl(v, groups, shared, config, n_experiments)
        return r, (r, ok)

    jac, (r, ok) = jax.jacfwd(f, has_aux=True)(u)
    return r, ok, jac


def _cost_function(groups, shared: tuple, config: SolverConfig, n_experiments: int) -> Callable:
    """``u -> 0.5 |r(u)|^2`` (inf where the simulation fails) whose derivative is ``J^T r`` with ``J``
    from forward mode (a custom JVP): optax's line searches take ``jax.value_and_grad`` of it, which
    then transposes only that product, never the stiff solve (reverse mode through the solver is dearer
    and not supported through the closed loop)."""

    @jax.custom_jvp
    def cost(u):
        r, ok = _residuals_impl(u, groups, shared, config, n_experiments)
        return jnp.where(ok, 0.5 * jnp.sum(r * r), jnp.inf)

    @cost.defjvp
    def cost_jvp(primals, tangents):
        (u,), (du,) = primals, tangents
        r, ok, jac = _residuals_and_jacobian(u, groups, shared, config, n_experiments)
        value = jnp.where(ok, 0.5 * jnp.sum(r * r), jnp.inf)
        return value, jnp.where(ok, jac.T @ r, jnp.nan) @ du

    return cost


def residual_function(experiments, shared, config: SolverConfig) -> Callable:
    """``u -> (r, ok)``: all normalised residuals, concatenated in the order of the experiments and,
    within one, of its channels, for unconstrained coordinates ``u`` (the shared parameters first,
    then each experiment's own in order). Also returns the list of all fitted parameters.

    Experiments of the same structure (system, input kinds, record length, channels) are simulated
    together by one vmapped solve, and the compiled code is cached on that structure: a second fit of
    records shaped like the first (other noise, other parameter values, other bounds of the same
    paths) does not compile again.
    """
    experiments = list(experiments)
    everything = list(shared) + [fp for e in experiments for fp in e.local]
    groups = experiment_groups([dataclasses.replace(e, local=tuple(canonical(fp) for fp in e.local), name="")
                      for e in experiments], len(shared))
    shared = tuple(canonical(fp) for fp in shared)

    def residuals(u):
        return _residuals(u, groups, shared, config, len(experiments))

    def residuals_and_jacobian(u, tolerance_factor=1.0):
        # The factor as an array: one compiled program for every tolerance the fit asks for.
        loosened = dataclasses.replace(config, tolerance_factor=jnp.asarray(tolerance_factor, dtype=float))
        return _residuals_and_jacobian(u, groups, shared, loosened, len(experiments))

    def loosened(u, tolerance_factor=1.0):
        """The residuals alone (no Jacobian) at tolerances loosened by ``tolerance_factor``."""
        loose = dataclasses.replace(config, tolerance_factor=jnp.asarray(tolerance_factor, dtype=float))
        return _residuals(u, groups, shared, loose, len(experiments))

    residuals.with_jacobian = residuals_and_jacobian
    residuals.loosened = loosened
    residuals.data = (groups, shared, len(experiments))  # for a caller that jits around them (optax path)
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


def _check_stop(stop) -> None:
    if stop is not None and stop.is_set():
        raise KeyboardInterrupt


def fit(experiments, shared, *, method: str = "lm", max_iterations: int = 100, rtol: float = 1e-9,
        gtol: float = 1e-8, learning_rate: float = 0.05, patience: int = 5, config: SolverConfig = SolverConfig(),
        progress: Callable | None = None, stop=None, state: FitState | None = None,
        coarse_factor: float | None = None, global_search: str = "auto", global_points: int | None = None,
        log: Callable | None = None) -> FitResult:
    """Fit the ``shared`` :class:`FitParameter` list (and each experiment's ``local`` ones) to the records.

    Stops when the cost changes by less than ``rtol`` of itself for ``patience`` iterations, when the
    gradient's norm (in u) falls below ``gtol``, or after ``max_iterations``; Ctrl-C stops it too,
    keeping the best parameters found so far, and so does ``stop`` (a ``threading.Event``) once set,
    at the next evaluation. ``progress(iteration, cost)`` is called every iteration of the first
    descent; ``log(line)`` gets a line per stage of the global step; ``state`` (a :class:`FitState`) is
    kept up to date with the best point, for a caller in another thread.
    The fitted and initial simulations of the result are the residuals' own (``data + sigma r``): no
    further solve. Experiments with their own ``config`` are solved with it (forward adjoint).
    :func:`identification.shooting.fit_multiple_shooting` is the same fit by multiple shooting.
    Levenberg-Marquardt runs its first iterations at tolerances loosened by ``coarse_factor``
    (:data:`COARSE_FACTOR` by default, 1 for none; :func:`levenberg_marquardt`) and ends at the given
    ones; its result's ``coarse_iterations`` counts the loosened iterations.

    ``global_search`` (Levenberg-Marquardt only): ``"auto"`` runs the global step
    (:func:`global_step`) where the first descent ends at a minimum whose residuals the stated noise
    does not explain (:func:`noise_test`), ``"always"`` after every descent that ends at a minimum,
    ``"off"`` never. The result's ``status`` (:func:`verdict`) says whether the minimum is one the data
    support.
    """
    experiments = list(experiments)
    coarse_factor = COARSE_FACTOR if coarse_factor is None else float(coarse_factor)
    if not coarse_factor >= 1.0:
        raise ValueError(f"coarse_factor must be at least 1, got {coarse_factor}")
    if global_search not in GLOBAL_SEARCH:
        raise ValueError(f"global_search must be one of {', '.join(GLOBAL_SEARCH)}, got {global_search!r}")
    points = GLOBAL_POINTS if global_points is None else int(global_points)
    if points < 2:
        raise ValueError(f"global_points must be at least 2, got {global_points!r}")
    state = FitState() if state is None else state
    # Forward mode through the solver: jacfwd with one tangent per parameter.
    config = dataclasses.replace(config, adjoint="forward")
    for e in experiments:
        check_paths(e.params, list(shared) + list(e.local))
    residuals, everything = residual_function(experiments, shared, config)
    value_jac = residuals.with_jacobian
    u0 = jnp.asarray([fp.to_u(fp.initial) for fp in everything])

    if method == "lm":
        # A failure is at the point LM returns: the start, or where the given tolerances failed after
        # loosened ones had solved.
        u, history, stopped, t0 = levenberg_marquardt(value_jac, u0, max_iterations, rtol, gtol, progress, state=state,
                                                      stop=stop, coarse_factor=coarse_factor)
        u, stopped, searched = search_if_needed(residuals, u, stopped, everything, global_search, state=state,
                                                stop=stop, log=log, points=points, max_iterations=max_iterations,
                                                rtol=rtol, gtol=gtol, coarse_factor=coarse_factor)
        res = finish(experiments, shared, everything, value_jac, u, history, stopped, t0, config=config, failed_u=u,
                     state=state, searched=searched)
        return dataclasses.replace(res, coarse_iterations=state.coarse_iterations)
    if method == "lbfgs":
        # optax's default line search for L-BFGS: zoom, to the strong Wolfe conditions (a backtracking
        # search, Armijo only, let the curvature pairs go bad and the iterations stall off the minimum).
        opt = optax.lbfgs()
    elif method == "adam":
        opt = optax.adam(learning_rate)
    else:
        raise ValueError(f"unknown optimiser {method!r} (choose lm, lbfgs or adam)")

    groups, canon, n_exp = residuals.data

    # The records go in as arguments, not as constants of the jitted update: XLA would constant-fold
    # every operation on them at compile time. The cost and its gradient at u come from the residuals'
    # own compiled forward-mode pass (the one Levenberg-Marquardt uses); only L-BFGS's line search
    # evaluates the cost inside the update.
    @eqx.filter_jit
    def update(u, state, groups, value, g):
        if method == "lbfgs":
            cost = _cost_function(groups, canon, config, n_exp)
            updates, state = opt.update(g, state, u, value=value, grad=g, value_fn=cost)
        else:
            updates, state = opt.update(g, state, u)
        return optax.apply_updates(u, updates), state

    def step(u, opt_state):
        _check_stop(stop)
        r, ok, jac = _residuals_and_jacobian(u, groups, canon, config, n_exp)
        value = jnp.where(ok, 0.5 * jnp.sum(r * r), jnp.inf)
        g = jnp.where(ok, jac.T @ r, jnp.nan)
        u_next, opt_state = update(u, opt_state, groups, value, g)
        return u_next, opt_state, value, g, (r, ok, jac)

    t0 = time.perf_counter()
    # Strong types for the state's leaves: a weakly typed scalar of init's state (L-BFGS's line-search
    # info) comes back strongly typed from update, and the step would compile a second time.
    opt_state = jax.tree.map(lambda x: jnp.array(x, dtype=jnp.result_type(x)), opt.init(u0))
    u, best_u, best = u0, u0, math.inf
    history, stopped, quiet = state.history, Stop(BUDGET, f"{max_iterations} iterations"), 0
    try:
        for it in range(max_iterations):
            u_next, opt_state, value, g, at_u = step(u, opt_state)
            value = float(value)
            if state.r_initial is None or value < best:
                state.reached(u, *at_u)
            history.append(value)
            if progress is not None:
                progress(it, value)
            if value < best:
                quiet = quiet + 1 if best - value < rtol * abs(value) else 0
                best, best_u = value, u
            else:
                quiet += 1
            if not math.isfinite(value):
                stopped = Stop(FAILED, f"the simulation failed at the {'initial' if it == 0 else 'current'} parameters")
                break
            if float(jnp.linalg.norm(g)) < gtol:
                stopped = Stop(STATIONARY, "gradient below gtol")
                break
            if quiet >= patience:
                stopped = Stop(STATIONARY, f"cost changed less than rtol for {patience} iterations")
                break
            u = u_next
    except KeyboardInterrupt:
        stopped = Stop(INTERRUPTED, "interrupted (best parameters so far kept)")
    return finish(experiments, shared, everything, value_jac, best_u, history, stopped, t0, config=config, failed_u=u,
                   state=state)


def _at(state: FitState, u, value_jac):
    """``(r, ok, jac)`` at ``u``: the state's own where it holds that point, else evaluated."""
    if state.u is not None and np.array_equal(np.asarray(state.u), np.asarray(u)):
        return state.r, state.ok, state.jac
    r, ok, jac = value_jac(u)
    return np.asarray(r), bool(ok), np.asarray(jac)


def search_if_needed(residuals, u, stopped: Stop, everything, global_search: str, **kw):
    """:func:`global_step` from a descent's end ``u`` where ``global_search`` asks for it: ``"always"``
    after a descent that reached a minimum, ``"auto"`` where that minimum's residuals also fail the
    noise test (:func:`noise_test`), ``"off"`` never. Returns ``(u, stopped, searched)``, ``searched``
    None where no global step ran."""
    if stopped.kind != STATIONARY or global_search == "off":
        return u, stopped, None
    at_u = _at(kw["state"], u, residuals.with_jacobian)
    if global_search == "auto" and noise_test(at_u[0], len(everything))["consistent"]:
        return u, stopped, None
    return global_step(residuals, u, at_u, everything, first=stopped, exhaustive=global_search == "always", **kw)


GLOBAL_SEARCH = ("auto", "always", "off")

GLOBAL_POINTS = 20
"""Scan points per fitted parameter in each round of the global step, evenly spread over its bounds in
the fit's transformed coordinate (log-even for positive bounds): over 0.3-5 GPa of bulk modulus a
ratio of 1.15 between neighbours."""

GLOBAL_ROUNDS = 3  # rounds of the global step at most (each after a lower minimum was found)
GLOBAL_REFINE = 3  # refinements per round at most (from the lowest of the lines' other minima)
GLOBAL_BETTER = 0.5
"""A minimum is lower only by more than this much cost: half the change that one standard error of a
parameter makes, below which two minima fit the records equally well."""


def _scan_line(points: int) -> np.ndarray:
    """The transformed coordinates of ``points`` places evenly spread over a parameter's bounds: the
    midpoints of ``points`` equal parts of the logistic's range."""
    s = (np.arange(points) + 0.5) / points
    return np.log(s / (1.0 - s))


def scan_points(u, points: int) -> np.ndarray:
    """Rows of ``u`` with one coordinate at a time moved to each of :func:`_scan_line`'s ``points``
    places, parameter by parameter."""
    u = np.asarray(u, dtype=float)
    line = _scan_line(points)
    rows = np.repeat(u[None, :], u.size * points, axis=0)
    for j in range(u.size):
        rows[j * points:(j + 1) * points, j] = line
    return rows


def line_minima(costs, u, points: int) -> list:
    """The scan points (indices into :func:`scan_points`' rows) that are local minima of their
    parameter's line, other than the one of the basin ``u`` is in (the line's minimum nearest ``u``'s
    own coordinate), lowest cost first. A valley of the cost that runs askew to the lines (the bulk
    modulus's with the valve's area gradient) leaves its line minimum well above the minimum ``u``
    stands at: what counts is a separate dip along the line, which a descent from it then follows."""
    u = np.asarray(u, dtype=float)
    line = _scan_line(points)
    found = []
    for j in range(u.size):
        c = np.asarray(costs[j * points:(j + 1) * points])
        padded = np.concatenate([[np.inf], c, [np.inf]])
        dips = [i for i in range(points) if np.isfinite(c[i]) and c[i] <= padded[i] and c[i] <= padded[i + 2]]
        if not dips:
            continue
        own = min(dips, key=lambda i: abs(line[i] - u[j]))
        found += [j * points + i for i in dips if i != own]
    return sorted(found, key=lambda k: costs[k])


def global_step(residuals, u, at_u, everything, *, state: FitState, stop, log, points: int, max_iterations: int,
                rtol: float, gtol: float, coarse_factor: float, first: Stop, exhaustive: bool = False):
    """From the minimum ``u`` (its ``(r, ok, jac)`` in ``at_u``) of a descent that stopped with
    ``first``: scan each fitted parameter across its bounds with the others held (:func:`scan_points`,
    residuals only, at the loosened tolerances of the descent's first iterations), descend again by
    Levenberg-Marquardt from the lowest of the lines' other minima (:func:`line_minima`, up to
    :data:`GLOBAL_REFINE` of them), and go on from the first minimum lower by more than
    :data:`GLOBAL_BETTER`; at most :data:`GLOBAL_ROUNDS` rounds, ending at a round that finds no lower
    minimum, or (unless ``exhaustive``) at a lower minimum whose residuals pass the noise test
    (:func:`noise_test`). A descent that spends its ``max_iterations`` at a lower cost than the
    minimum's ends the step there, its stop the budget's (the fit's status then says so).

    Returns ``(u, stop, searched)``: the lowest minimum, why its descent ended, and a summary
    (``evaluations``, ``refinements``, ``rounds``, ``improved``, ``first_cost``, ``minima``: each
    refinement's start, end and cost in SI). ``state`` moves to each lower minimum (with the lower
    descent's costs added to its history), so that Ctrl-C keeps the best point. Why lines, one
    parameter at a time: the records' multimodality is along the wave speed's (the lines' quarter-wave
    modes move through the band with the bulk modulus), and a line costs ``points`` forward runs per
    parameter where a grid over all of them would cost ``points ** p``."""
    value_jac = residuals.with_jacobian
    r, _, _ = at_u
    value = 0.5 * float(np.asarray(r) @ np.asarray(r))

    def x_of(v):
        return [float(fp.to_x(v[j])) for j, fp in enumerate(everything)]

    searched = dict(points_per_parameter=points, evaluations=0, refinements=0, rounds=0, improved=False,
                    first_cost=value, minima=[])
    say = log if log is not None else (lambda line: None)
    stopped = first
    try:
        for _ in range(GLOBAL_ROUNDS):
            searched["rounds"] += 1
            rows = scan_points(u, points)
            costs = np.full(rows.shape[0], math.inf)
            say(f"global step: scanning {rows.shape[0]} points ({points} per parameter across its bounds) about "
                f"the minimum at cost {value:.4g}")
            for k, row in enumerate(rows):
                _check_stop(stop)
                rk, ok = residuals.loosened(jnp.asarray(row), coarse_factor)
                rk = np.asarray(rk)
                if bool(ok) and np.all(np.isfinite(rk)):
                    costs[k] = 0.5 * float(rk @ rk)
                searched["evaluations"] += 1
            starts = line_minima(costs, u, points)
            lower = None
            for k in starts[:GLOBAL_REFINE]:
                j = k // points
                inner = FitState()
                v, hist, why, _ = levenberg_marquardt(value_jac, jnp.asarray(rows[k]), max_iterations, rtol, gtol, None,
                                                      state=inner, stop=stop, coarse_factor=coarse_factor)
                searched["refinements"] += 1
                cost = 0.5 * float(inner.r @ inner.r) if inner.u is not None and inner.ok else math.inf
                searched["minima"].append(dict(start=x_of(rows[k]), estimate=x_of(v), cost=cost,
                                               iterations=len(hist), stopped=why.message))
                say(f"global step: from {everything[j].name} = {float(everything[j].to_x(rows[k][j])):.4g} (scan cost "
                    f"{costs[k]:.4g}): a minimum at cost {cost:.4g} after {len(hist)} iterations")
                if why.kind == INTERRUPTED:
                    raise KeyboardInterrupt
                if why.kind in (STATIONARY, BUDGET) and cost < value - GLOBAL_BETTER:
                    lower = (v, why, inner, hist, cost)
                    break
            if lower is None:
                break
            u, stopped, inner, hist, value = lower
            state.reached(inner.u, inner.r, inner.ok, inner.jac)
            state.history.extend(hist)
            searched["improved"] = True
            if stopped.kind == BUDGET:
                break  # lower, but not yet a minimum: the status says the budget ran out
            if not exhaustive and noise_test(inner.r, len(everything))["consistent"]:
                break  # a minimum the data support: no further round needed
    except KeyboardInterrupt:
        stopped = Stop(INTERRUPTED, "interrupted in the global step (the lowest minimum so far kept)")
        u = state.u if state.u is not None else u
    searched["final_cost"] = value
    return u, stopped, searched


COST_ATOL = 1e-3
"""An improvement of the cost below this is no progress: the cost is half the sum of squared
normalised residuals, and moving a parameter by one standard error changes it by 0.5."""


MAX_U_STEP = 1.0  # largest Levenberg-Marquardt step in a transformed parameter (u = logit of its place in its bounds)


COARSE_FACTOR = 10.0
"""How much the solver's tolerances are loosened for the fit's first iterations: 10x (rtol 1e-5 for the
default 1e-6) halves an evaluation of the example fit (5.05 s against 2.44 s) with its Jacobian's columns
within 1 % and its Gauss-Newton step within 1 % of the fine ones; at 100x the bulk modulus's column was
53 % off (docs/benchmarks.md, the fit's loosened first iterations)."""

COARSE_ABOVE = 4.0
"""The loosened tolerances serve while the cost is above this many times the noise floor (half the
number of residuals, the cost of a right model with right noise levels)."""


def levenberg_marquardt(value_jac, u0, max_iterations, rtol, gtol, progress, *, state: FitState | None = None,
                        stop=None, coarse_factor: float = 1.0):
    """Levenberg-Marquardt on the exact Jacobian (Marquardt's diagonal scaling; the damping halves on
    success and grows 4x on failure). Each trial point is evaluated with its Jacobian, which an
    accepted step then reuses (one compiled function instead of two). It stops when an accepted step
    improves the cost by less than ``max(rtol * cost, COST_ATOL)``, or when a step fails where the
    undamped Gauss-Newton step's model decrease is less than that. Returns ``(u, history, stopped, t0)``;
    ``state`` (a :class:`FitState`) follows the accepted points, ``stop`` (an Event) ends it as Ctrl-C does.

    With ``coarse_factor`` above 1, ``value_jac(u, factor)`` takes the solver's tolerance factor, and the
    first iterations run at tolerances loosened by ``coarse_factor``, while the cost is above
    :data:`COARSE_ABOVE` times the noise floor: far from the minimum the step does not need the last
    digits of the simulation. The fit goes on at the given tolerances when the cost falls below that,
    or when the loosened fit would stop (converged, or no step lowering its cost), or when a loosened
    simulation fails; it stops only there. The first point evaluated at the given tolerances after the
    switch is compared with the last loosened cost; where it is not lower, the current point is
    evaluated again at the given tolerances before the damping grows. ``state.coarse_iterations``
    counts the loosened iterations at the start of the history."""
    t0 = time.perf_counter()
    u, history, lam = u0, [] if state is None else state.history, 1e-3
    stopped = Stop(BUDGET, f"{max_iterations} iterations")
    factor = float(coarse_factor)
    coarse_iterations = 0

    def evaluate(v):
        _check_stop(stop)
        r, ok, jac = value_jac(v) if coarse_factor == 1.0 else value_jac(v, factor)
        r, jac = np.asarray(r), np.asarray(jac)
        ok = bool(ok) and bool(np.all(np.isfinite(r)))
        return r, jac, 0.5 * float(r @ r) if ok else math.inf

    def reached(u, r, ok, jac):
        if state is not None:
            state.reached(u, r, ok, jac)
            state.coarse_iterations = coarse_iterations

    def at_given_tolerances(u):
        """On at the given tolerances from ``u``: its residuals, Jacobian and cost evaluated there."""
        nonlocal factor
        factor = 1.0
        r, jac, value = evaluate(u)
        reached(u, r, math.isfinite(value), jac)
        return r, jac, value

    try:
        r, jac, value = evaluate(u)
        if not math.isfinite(value) and factor != 1.0:  # a loosened simulation that fails: the given tolerances
            factor = 1.0
            r, jac, value = evaluate(u)
        stale = False  # the current point's value is the loosened one, the trials' the given tolerances'
        reached(u, r, math.isfinite(value), jac)
        it = 0
        while it < max_iterations:
            history.append(value)
            if factor != 1.0:
                coarse_iterations += 1
                if state is not None:
                    state.coarse_iterations = coarse_iterations
            if progress is not None:
                progress(it, value)
            it += 1
            if not math.isfinite(value):
                stopped = Stop(FAILED, "the simulation failed at the initial parameters" if it == 1 else
                               "the simulation failed at the given tolerances where the loosened one solved")
                break
            if factor != 1.0 and value < COARSE_ABOVE * 0.5 * r.size:
                factor, stale = 1.0, True
            g = jac.T @ r
            if np.linalg.norm(g) < gtol and factor == 1.0 and not stale:
                stopped = Stop(STATIONARY, "gradient below gtol")
                break
            h = jac.T @ jac
            d = np.diag(h).copy()
            d[d <= 0] = 1.0
            at_minimum = refresh = False
            for _ in range(12):
                step = -np.linalg.solve(h + lam * np.diag(d), g)
                # At most MAX_U_STEP in any transformed parameter per step: a longer one can carry a
                # parameter into the flat end of its bounds' sigmoid, where its Jacobian column
                # vanishes and no later step brings it back (a 0.08 s rig record's internal leak area
                # ran to its lower bound at cost 466, where the minimum is at 243).
                step *= min(1.0, MAX_U_STEP / max(float(np.max(np.abs(step))), 1e-300))
                trial = u + jnp.asarray(step)
                r_t, jac_t, c = evaluate(trial)
                if c < value:
                    lam = max(lam / 2.0, 1e-9)
                    break
                if stale or (factor != 1.0 and not math.isfinite(c)):
                    # Compared with a loosened cost, or a loosened simulation failed: the current point
                    # at the given tolerances, then the step again (the damping unchanged).
                    refresh = True
                    break
                # A failed step where even the undamped Gauss-Newton step's model decrease is below what
                # counts as progress (the test on an accepted step's improvement, below): no damping
                # can help, so stop here. Without this, at a minimum to the solver's accuracy every
                # trial was evaluated until the damping had grown 4^12 times (the example fit once
                # spent 12 evaluations there). (The damped step's own model decrease is no measure: a
                # heavily damped step is short anywhere, and stopping on it ended a fit far from its
                # minimum.)
                full = -np.linalg.lstsq(h, g, rcond=None)[0]
                if -float(g @ full + 0.5 * full @ h @ full) < max(rtol * value, COST_ATOL):
                    at_minimum = True
                    break
                lam *= 4.0
            else:
                if factor == 1.0:
                    stopped = Stop(STATIONARY, "no step lowers the cost (at a minimum to the solver's accuracy)")
                    break
                refresh = True  # the loosened fit is stuck: on at the given tolerances
            if at_minimum and factor != 1.0:
                at_minimum, refresh = False, True
            if at_minimum:
                stopped = Stop(STATIONARY, "no step lowers the cost, nor could one by the model (at a minimum to "
                                           "the solver's accuracy)")
                break
            if refresh:
                stale = False
                r, jac, value = at_given_tolerances(u)
                continue
            improvement = value - c
            u, r, jac, value = trial, r_t, jac_t, c
            stale = False
            reached(u, r, True, jac)
            if improvement < max(rtol * value, COST_ATOL):
                if factor != 1.0:  # converged at the loosened tolerances: on at the given ones
                    r, jac, value = at_given_tolerances(u)
                    continue
                history.append(value)
                stopped = Stop(STATIONARY, "cost changed less than rtol")
                break
    except KeyboardInterrupt:
        stopped = Stop(INTERRUPTED, "interrupted (best parameters so far kept)")
    return u, history, stopped, t0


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
