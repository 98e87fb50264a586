"""The fitted model: bounded parameters in their transformed coordinate (:class:`FitParameter`),
experiments (:class:`Experiment`), and the residuals with their exact Jacobian, experiments of one
structure batched into one program (:func:`residual_function`)."""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp

from fcsjax.files.cache import jit
from fcsjax.physics.params import as_arrays, field_meta, replace
from fcsjax.solve.closed_loop import ClosedLoop
from fcsjax.solve.simulate import SolverConfig, Trajectory, simulate_arrays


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


_simulate_jit = jit(_trajectory, xla_options=False)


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


_residuals = jit(_residuals_impl, xla_options=False)


@functools.partial(jit, xla_options=False)
def grouped_residuals_and_jacobian(u, groups: tuple, shared: tuple, config: SolverConfig, n_experiments: int):
    """``(r, ok, dr/du)``: one forward-mode pass (jacfwd, one tangent per parameter) gives all three."""

    def f(v):
        r, ok = _residuals_impl(v, groups, shared, config, n_experiments)
        return r, (r, ok)

    jac, (r, ok) = jax.jacfwd(f, has_aux=True)(u)
    return r, ok, jac


def cost_function(groups, shared: tuple, config: SolverConfig, n_experiments: int) -> Callable:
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
        r, ok, jac = grouped_residuals_and_jacobian(u, groups, shared, config, n_experiments)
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
        return grouped_residuals_and_jacobian(u, groups, shared, loosened, len(experiments))

    def loosened(u, tolerance_factor=1.0):
        """The residuals alone (no Jacobian) at tolerances loosened by ``tolerance_factor``."""
        loose = dataclasses.replace(config, tolerance_factor=jnp.asarray(tolerance_factor, dtype=float))
        return _residuals(u, groups, shared, loose, len(experiments))

    residuals.with_jacobian = residuals_and_jacobian
    residuals.loosened = loosened
    residuals.data = (groups, shared, len(experiments))  # for a caller that jits around them (optax path)
    return residuals, everything


def batched_residual_function(units, shared, config: SolverConfig) -> Callable:
    """For several fits of one structure (``units``: each a list of experiments, the same systems,
    input kinds, record lengths, channels and own parameters, fitted for the same ``shared``
    parameters and bounds): ``(U, factors) -> (R, ok, J)``, every unit's residuals, success and
    Jacobian at its row of ``U`` ``(B, p)`` with its solver tolerances loosened by its ``factors``
    ``(B,)``, one vmapped program. ValueError where two units' structures differ."""
    units = [list(es) for es in units]
    canon = tuple(canonical(fp) for fp in shared)
    built = [experiment_groups([dataclasses.replace(e, local=tuple(canonical(fp) for fp in e.local), name="")
                                for e in es], len(shared)) for es in units]
    first = jax.tree.structure(built[0])
    shapes = [jnp.shape(x) for x in jax.tree.leaves(built[0])]
    for k, g in enumerate(built[1:], start=1):
        if jax.tree.structure(g) != first or [jnp.shape(x) for x in jax.tree.leaves(g)] != shapes:
            raise ValueError(f"unit {k}'s records differ in structure from unit 0's: they cannot be fitted as one batch")
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *built)
    n_experiments = len(units[0])
    return lambda U, factors: _batched(U, factors, stacked, canon, config, n_experiments)


@eqx.filter_jit
def _batched(U, factors, stacked, shared, config, n_experiments):
    def one(u, factor, groups):
        loosened = dataclasses.replace(config, tolerance_factor=factor)
        return grouped_residuals_and_jacobian(u, groups, shared, loosened, n_experiments)

    return jax.vmap(one)(jnp.asarray(U, dtype=float), jnp.asarray(factors, dtype=float), stacked)
