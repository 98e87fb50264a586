"""The driver: integrates a system with a diffrax stiff solver; the one place that calls diffeqsolve.

``simulate(params, inputs, ts)`` starts from the powered equilibrium (or a given state), integrates
with adaptive steps on the O(1)-scaled state, steps onto every declared discontinuity of the inputs
and failures, and returns the states and named outputs at ``ts``. It is jit-compiled once per system,
solver configuration, input *structure* and number of output times: new parameter or input values
reuse the compiled code, and
it composes with vmap (batches of parameter sets) and grad (fitting).

A solver failure (step budget exhausted, step size collapsed, non-finite state) does not raise inside
a batch: ``Trajectory.ok`` is False for that sample and ``Trajectory.message`` says why, and the
outputs after the failure are not to be used (``check()`` raises a readable error for a single run).

:func:`solve_segment` integrates from a given state over one interval. The sampled-data closed loop
(:mod:`fcsjax.solve.closed_loop`) has its own stepping loop over the whole run, with the same solver, scaled
state, step bound and step-size controller, ending a step on every sample instant.
"""

from __future__ import annotations

import functools

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jax.flatten_util import ravel_pytree

from fcsjax.files.cache import jit
from fcsjax.physics.params import as_arrays
from fcsjax.physics.signals import max_step
from fcsjax.physics.system import ActiveActive
from fcsjax.solve import adjoint, newton
from fcsjax.solve.rosenbrock import Rodas3, Ros34pw2, Ros34pw2Sensitivity

ADJOINTS = ("checkpoint", "recursive", "forward")


class SolverConfig(eqx.Module):
    """How a system is integrated (all static, changing one compiles anew, except
    ``tolerance_factor``, which may be an array)."""

    # "auto": the W-method ROS34PW2 for open-loop solves; in the sampled closed loop Rodas3, except
    # where forward-mode derivatives are taken (adjoint "forward", as the fits do). Measured
    # (docs/model.md, Numerics): Rodas3 takes 40 % fewer steps in the closed loop, whose every period
    # starts at a jump in the current; in the open loop the two run alike, and ROS34PW2 compiles faster
    # and its derivatives, forward or reverse, cost about half of Rodas3's, with no second derivatives
    # of the field to compile.
    solver: str = eqx.field(static=True, default="auto")
    rtol: float = eqx.field(static=True, default=1e-6)
    atol: float = eqx.field(static=True, default=1e-6)  # on the O(1)-scaled state
    max_steps: int = eqx.field(static=True, default=20_000)
    # The closed loop's bound on steps (rejected ones included) within one sample period: a load
    # step or a jump in the command costs tens of steps in its period, a quiet period one or two.
    max_steps_per_sample: int = eqx.field(static=True, default=256)
    dtmax: float | None = eqx.field(static=True, default=None)
    # "checkpoint": reverse mode (grad) from a checkpoint at every accepted step: the W-method's
    # discrete adjoint (fcsjax.solve.adjoint) where it applies, else diffrax's checkpointed loop;
    # "recursive": diffrax's checkpointed loop, a checkpoint at every step, whatever the solver;
    # "forward": forward mode (jvp, jacfwd), cheaper for a few parameters, and no reverse mode.
    adjoint: str = eqx.field(static=True, default="checkpoint")
    # True where the solve runs vmapped over many samples (the Monte Carlo's chunks): the Rosenbrock
    # solvers then factorise W by the sparse LU planned on its pattern (fcsjax.solve.sparselu), far
    # cheaper per sample in a batch and dearer alone. Results agree to rounding either way.
    batched: bool = eqx.field(static=True, default=False)
    # The W-method ROS34PW2 only: the most steps one Jacobian serves (fcsjax.solve.rosenbrock's
    # ``jacobian_reuse``); 1, the default, evaluates it at every step. Forward-mode derivatives stay
    # those of the W-method on the sensitivity equations; the discrete adjoint (reverse mode with
    # adjoint "checkpoint") refuses it, adjoint "recursive" differentiates the solve as it ran.
    jacobian_reuse: int = eqx.field(static=True, default=1)
    # Multiplies rtol and atol. A float is static as the rest; a jax array is an argument of the
    # compiled code, so that one program solves at several tolerances: the fit loosens its early
    # iterations with it (identification.fit.levenberg_marquardt) without compiling again.
    tolerance_factor: float = 1.0

    def __check_init__(self):
        if self.adjoint not in ADJOINTS:
            raise ValueError(f"unknown adjoint {self.adjoint!r} (choose from {', '.join(ADJOINTS)})")
        if not isinstance(self.jacobian_reuse, int) or self.jacobian_reuse < 1:
            raise ValueError(f"jacobian_reuse must be an integer >= 1, not {self.jacobian_reuse!r}")
        if self.jacobian_reuse > 1 and self.solver not in ("auto", "ros34pw2"):
            raise ValueError(f"jacobian_reuse={self.jacobian_reuse} needs the W-method solver 'ros34pw2', "
                             f"not {self.solver!r}")

    @property
    def method(self) -> str:
        """The open-loop solver's name, "auto" resolved: what a scenario's ``[solver] method`` names to get
        the same."""
        return "ros34pw2" if self.solver == "auto" else self.solver

    @property
    def closed_loop_method(self) -> str:
        """The sampled closed loop's solver's name, "auto" resolved."""
        if self.solver == "auto":
            return "ros34pw2" if self.adjoint == "forward" else "rodas3"
        return self.solver

    def make_solver(self, closed_loop: bool = False):
        """The solver of an open-loop solve, or with ``closed_loop`` of the sampled closed loop."""
        solvers = {"rodas3": Rodas3, "ros34pw2": Ros34pw2, "kvaerno5": diffrax.Kvaerno5, "kvaerno4": diffrax.Kvaerno4,
                   "kvaerno3": diffrax.Kvaerno3, "tsit5": diffrax.Tsit5, "dopri5": diffrax.Dopri5}
        name = self.closed_loop_method if closed_loop else self.method
        if name not in solvers:
            raise ValueError(f"unknown solver {self.solver!r} (choose from auto, {', '.join(solvers)})")
        if self.jacobian_reuse > 1 and name != "ros34pw2":
            raise ValueError(f"jacobian_reuse={self.jacobian_reuse} needs the W-method 'ros34pw2' (the sampled closed "
                             "loop's 'auto' solver is rodas3 unless adjoint='forward'): name solver='ros34pw2'")
        if name == "ros34pw2":
            return Ros34pw2(sparse=self.batched, jacobian_reuse=self.jacobian_reuse)
        if name == "rodas3":
            return Rodas3(sparse=self.batched)
        return solvers[name]()


class Trajectory(eqx.Module):
    """Result of a simulation: states and outputs (SI) at ``ts``, and whether the solve succeeded."""

    ts: jax.Array
    states: object  # the system's state tree, leaves with a leading time axis
    outputs: dict  # name -> array over ts (SI; see fcsjax.files.records for names and units)
    result: diffrax.RESULTS
    num_steps: jax.Array
    equilibrium_ok: jax.Array

    @property
    def ok(self):
        return self.result == diffrax.RESULTS.successful

    @property
    def message(self) -> str:
        if bool(jnp.all(self.ok)):
            return "ok"
        if jnp.ndim(self.num_steps) == 0:
            return str(diffrax.RESULTS[self.result])
        n_bad = int(jnp.sum(~self.ok))
        return f"{n_bad} of {self.ok.size} solves failed"

    def failure_time(self) -> float:
        """The last time (s) at which every output is finite: where the solve stopped (single runs)."""
        ts = np.asarray(self.ts)
        bad = np.zeros(ts.shape, bool)
        for v in self.outputs.values():
            v = np.asarray(v)
            bad |= ~np.isfinite(v).reshape(v.shape[0], -1).all(axis=1)
        if not bad.any():
            return float(ts[-1])
        first = int(np.argmax(bad))
        return float(ts[max(first - 1, 0)])

    def describe_failure(self, scales=None) -> str:
        """One line: why and where the solve stopped, the states furthest from their reference scale
        there (``scales``: the system's :meth:`scales`), and what setting to change."""
        reason = " ".join(self.message.split())
        t = self.failure_time()
        if not bool(np.all(np.asarray(self.equilibrium_ok))):
            return (f"the initial equilibrium (trim) did not converge ({reason}): the parameters may have no "
                    "powered steady state (a supply below its return, say)")
        where = f"stopped at t = {t:.6g} s ({reason})"
        if scales is not None:
            i = int(np.searchsorted(np.asarray(self.ts), t))
            names, values = [], []
            for path, y, sc in zip(_paths(self.states), jax.tree.leaves(self.states), jax.tree.leaves(scales)):
                y, sc = np.asarray(y), np.asarray(sc)
                row = y[min(i, y.shape[0] - 1)].reshape(-1) / np.broadcast_to(sc, y.shape[1:]).reshape(-1)
                for j, r in enumerate(row):
                    names.append(path + (f"[{j}]" if row.size > 1 else ""))
                    values.append(abs(float(r)) if np.isfinite(r) else np.inf)
            order = np.argsort(values)[::-1][:3]
            where += "; states furthest from their scale there: " + ", ".join(
                f"{names[k]} {values[k]:.3g}x" for k in order)
        hint = ("raise [solver] max_steps (open loop) or max_steps_per_sample (closed loop), or loosen rtol"
                if "steps" in reason else "tighten rtol or check the parameters")
        return f"{where}; {hint}"

    def check(self) -> Trajectory:
        """Raise RuntimeError with the solver's reason if the solve failed (single runs only)."""
        if not bool(jnp.all(self.ok)):
            raise RuntimeError(f"the solver failed: {self.message} after {int(jnp.max(self.num_steps))} steps")
        return self


def _paths(tree) -> list[str]:
    """Dotted names of a state tree's leaves (``actuators.p_a``, ``surface.theta``)."""
    out = []
    for path, _ in jax.tree_util.tree_flatten_with_path(tree)[0]:
        out.append(".".join(str(getattr(k, "name", getattr(k, "key", k))) for k in path))
    return out


def scaled_field(system):
    """The vector field of ``system`` on the O(1)-scaled state, as diffrax calls it:
    ``f(t, z, (params, inputs, scale))`` with ``z = y / scale`` (``scale``: the system's reference values).

    ``f`` is a ``jit`` inlined into its caller: within one trace it is traced once, and every further call
    (each solver stage, the Jacobian's ``jacfwd``, a Newton iteration) reuses that jaxpr and JAX's cached
    transformations of it instead of running the model's Python again. Measured on the peer benchmark's
    rig forward run: tracing and lowering 12.9-13.8 s before, 5.6-7.9 s after (the field had been traced 44
    times). Being inlined, it leaves XLA no call to compile; the warm run was as fast (56-58 ms either
    way in quiet runs, 2026-12-21)."""

    @functools.partial(jax.jit, inline=True)
    def f(t, z, args):
        params, inputs, scale = args
        y = jax.tree.map(jnp.multiply, z, scale)
        return jax.tree.map(jnp.divide, system.rates(t, y, params, inputs), scale)

    return f


def prepared(system, params):
    """``system`` with what depends on ``params`` alone computed once (its ``prepare``, where it has one)."""
    prepare = getattr(system, "prepare", None)
    return system if prepare is None else prepare(params)


def equilibrium(system, params, inputs, t0=0.0, guess=None):
    """The steady state of ``system`` with its inputs frozen at ``t0``, by Newton on the scaled field.

    Returns ``(state, ok)``; where Newton does not converge (e.g. a depressurised actuator has no
    steady state) the initial guess is returned with ``ok`` False.
    """
    system = prepared(system, params)
    return _equilibrium(system, system.scales(params), params, inputs, t0, guess)


def _equilibrium(system, scale, params, inputs, t0, guess):
    """:func:`equilibrium` of a prepared ``system`` whose scales for ``params`` are ``scale``."""
    y_guess = system.guess(t0, params, inputs) if guess is None else guess
    z_guess = jax.tree.map(jnp.divide, y_guess, scale)
    field = scaled_field(system)
    z0, unravel = ravel_pytree(z_guess)
    args = (params, inputs, scale)
    # Least-squares Newton steps: a free load (no spring) leaves one direction neutral, and a plain
    # Newton step would stall on the singular Jacobian there.
    z, ok = newton.root(lambda v: ravel_pytree(field(t0, unravel(v), args))[0], z0, rtol=1e-10, atol=1e-10,
                        max_steps=60)
    z = unravel(jnp.where(ok, z, z0))
    return jax.tree.map(jnp.multiply, z, scale), ok


def step_controller(config: SolverConfig, inputs, norm=None) -> diffrax.PIDController:
    """The adaptive step-size controller of every solve: ``config``'s tolerances, PI gains 0.3 / 0.3,
    and a largest step of what the ``inputs`` need to be resolved (:func:`fcsjax.physics.signals.max_step`),
    so that the solver cannot step over an input the state has not yet responded to. ``norm``: of the
    scaled error, diffrax's RMS norm by default."""
    dtmax = max_step(inputs)
    if config.dtmax is not None:
        dtmax = jnp.minimum(dtmax, config.dtmax)
    k = config.tolerance_factor
    extra = {} if norm is None else {"norm": norm}
    return diffrax.PIDController(rtol=config.rtol * k, atol=config.atol * k, pcoeff=0.3, icoeff=0.3, dtmax=dtmax,
                                 **extra)


def solve_segment(system, params, inputs, y0, t0, t1, saveat, config: SolverConfig = SolverConfig(), dt0=None):
    """Integrate ``system`` from state ``y0`` (SI) at ``t0`` to ``t1``; returns the diffrax Solution
    with states in SI. The building block both of :func:`simulate` and of a sampled-data loop."""
    system = prepared(system, params)
    return _solve_segment(system, system.scales(params), params, inputs, y0, t0, t1, saveat, config, dt0)


def _solve_segment(system, scale, params, inputs, y0, t0, t1, saveat, config, dt0):
    """:func:`solve_segment` of a prepared ``system`` whose scales for ``params`` are ``scale``."""
    # The solver works on one flat, O(1)-scaled vector: every step-size, interpolation and save
    # operation is then one array op instead of one per state leaf.
    z0, unravel = ravel_pytree(jax.tree.map(jnp.divide, y0, scale))
    field = scaled_field(system)

    def flat_field(t, z, args):
        return ravel_pytree(field(t, unravel(z), args))[0]

    jumps = jnp.sort(system.jump_times(inputs))
    controller = step_controller(config, inputs)
    if jumps.shape[0]:
        controller = diffrax.ClipStepSizeController(controller, jump_ts=jumps)
    solver = config.make_solver()
    args = (params, inputs, scale)
    dt0 = dt0 if dt0 is not None else 1e-5
    term = diffrax.ODETerm(flat_field)
    if config.adjoint == "forward":
        how = diffrax.ForwardMode()
    elif config.adjoint == "checkpoint" and adjoint.applies(solver, saveat):
        # Reverse mode by the W-method's discrete adjoint (fcsjax.solve.adjoint): the same solve. Its
        # custom vjp differentiates the term's leaves, so the field's closed-over values (the prepared
        # system's arrays, computed from the parameters) become leaves.
        how = adjoint.DiscreteAdjoint()
        term = diffrax.ODETerm(eqx.filter_closure_convert(flat_field, t0, z0, args))
    else:
        # A checkpoint at every step: the backward pass then never recomputes a step. (With fewer,
        # diffrax's recursive recomputation gave a reverse-mode gradient wrong by up to 2x after a
        # current step on this plant, while forward mode and full checkpointing agree with finite
        # differences: tests/test_transforms.py.) The price is memory: one saved loop state per step.
        how = diffrax.RecursiveCheckpointAdjoint(checkpoints=config.max_steps)
    sol = diffrax.diffeqsolve(term, solver, t0, t1, dt0=dt0, y0=z0, args=args, saveat=saveat,
                              stepsize_controller=controller, max_steps=config.max_steps, throw=False, adjoint=how)
    ys = None
    if sol.ys is not None:
        ys = jax.tree.map(jnp.multiply, jax.vmap(unravel)(sol.ys), scale)
    return eqx.tree_at(lambda s: s.ys, sol, ys, is_leaf=lambda x: x is None)


@jit
def simulate_arrays(system, params, inputs, ts, y0, config):
    """:func:`simulate` compiled, for callers that already hold arrays (``params`` and ``inputs`` as
    :func:`fcsjax.physics.params.as_arrays` makes them, ``ts`` an array; ``y0`` None for the equilibrium):
    one compile per structure, reused across values and under ``vmap`` and ``jacfwd``."""
    # The parameters' own computations (the lines' coefficients, the scales) once for the three uses:
    # each copy is more program to trace, differentiate and compile.
    plant = prepared(system, params)
    scale = plant.scales(params)
    if y0 is None:
        y0, eq_ok = _equilibrium(plant, scale, params, inputs, ts[0], None)
    else:
        eq_ok = jnp.asarray(True)
    sol = _solve_segment(plant, scale, params, inputs, y0, ts[0], ts[-1], diffrax.SaveAt(ts=ts), config, None)
    outputs = jax.vmap(lambda t, y: plant.outputs(t, y, params, inputs))(ts, sol.ys)
    return Trajectory(ts=ts, states=sol.ys, outputs=outputs, result=sol.result,
                      num_steps=sol.stats["num_steps"], equilibrium_ok=eq_ok)


def simulate(params, inputs, ts, *, system=None, y0=None, config: SolverConfig = SolverConfig()) -> Trajectory:
    """Simulate ``system`` (default the active-active surface) driven by ``inputs`` and save at ``ts`` (s).

    ``params`` and ``inputs`` are pytrees of values (floats or arrays); they are passed to the compiled
    function as data, so new values never recompile. Start from the equilibrium at ``ts[0]`` unless
    ``y0`` (a state tree, SI) is given.
    """
    system = ActiveActive() if system is None else system
    return simulate_arrays(system, as_arrays(params), as_arrays(inputs), jnp.asarray(ts, dtype=float), y0, config)


@jit
def simulate_sensitivities(system, make_params, theta, inputs, ts, config):
    """The trajectory of ``system`` at ``make_params(theta)`` and the sensitivities of its outputs to
    ``theta`` (a vector of p), computed as one solve of the state and its p forward sensitivities
    (:class:`fcsjax.solve.rosenbrock.Ros34pw2Sensitivity`), from the equilibrium at ``ts[0]``.

    Returns ``(trajectory, sensitivities)``: a :class:`Trajectory` and a dict name -> (N, p) array,
    d output / d theta. The values are those of ``jax.jacfwd`` through :func:`simulate_arrays` with
    the W-method (the same steps, the same W-method on the sensitivity equations) to rounding; what
    differs is that the sensitivities are a primal result, so that reverse mode differentiates them
    by the discrete adjoint: a function of them (a Fisher information's criterion) gets its gradient
    with respect to the inputs' and the parameters' arrays at a cost that does not grow with their
    number. ``make_params`` (a function, static: module-level for the traced program to be kept)
    builds the parameter tree from ``theta``; ``config``'s solver must be the W-method (``auto`` or
    ``ros34pw2``), without ``jacobian_reuse`` or ``batched``; ``config.adjoint`` "forward" gives
    forward mode through the solve instead of reverse."""
    if config.method != "ros34pw2" or config.jacobian_reuse != 1 or config.batched:
        raise ValueError("simulate_sensitivities needs the W-method (solver 'auto' or 'ros34pw2') without "
                         "jacobian_reuse or batched")
    theta = jnp.asarray(theta, dtype=float)
    p = theta.shape[0]
    static = {}

    def prepare(theta):
        # Everything the field reads, and the initial scaled state, as functions of theta.
        params = make_params(theta)
        plant = prepared(system, params)
        scale = plant.scales(params)
        y0, eq_ok = _equilibrium(plant, scale, params, inputs, ts[0], None)
        z0, unravel = ravel_pytree(jax.tree.map(jnp.divide, y0, scale))
        dyn, static["tree"] = eqx.partition((plant, params, inputs, scale), eqx.is_inexact_array)
        static["unravel"] = unravel
        return (dyn, z0), eq_ok

    (dyn, z0), linear, eq_ok = jax.linearize(prepare, theta, has_aux=True)
    ddyn, dz0 = jax.vmap(linear)(jnp.eye(p, dtype=theta.dtype))
    unravel, n = static["unravel"], z0.size

    def field(t, z, dyn):
        plant, params, inputs, scale = eqx.combine(dyn, static["tree"])
        y = jax.tree.map(jnp.multiply, unravel(z), scale)
        return ravel_pytree(jax.tree.map(jnp.divide, plant.rates(t, y, params, inputs), scale))[0]

    def stacked(t, w, a):
        dyn, ddyn = a
        fz, tangent = jax.linearize(lambda z, d: field(t, z, d), w[:n], dyn)
        return jnp.concatenate([fz, jax.vmap(tangent)(w[n:].reshape(p, n), ddyn).reshape(-1)])

    w0 = jnp.concatenate([z0, dz0.reshape(-1)])
    args = (dyn, ddyn)
    plant, _, inputs_, _ = eqx.combine(dyn, static["tree"])
    jumps = jnp.sort(plant.jump_times(inputs_))
    # The error norm of the state's block alone: the plain solve's steps (the sensitivities' error is
    # not controlled, as in forward mode through the solve).
    controller = step_controller(config, inputs_, norm=lambda err: optx.rms_norm(err[:n]))
    if jumps.shape[0]:
        controller = diffrax.ClipStepSizeController(controller, jump_ts=jumps)
    saveat = diffrax.SaveAt(ts=ts)
    how = diffrax.ForwardMode() if config.adjoint == "forward" else adjoint.DiscreteAdjoint()
    term = diffrax.ODETerm(eqx.filter_closure_convert(stacked, ts[0], w0, args))
    sol = diffrax.diffeqsolve(term, Ros34pw2Sensitivity(blocks=1 + p), ts[0], ts[-1], dt0=1e-5, y0=w0, args=args,
                              saveat=saveat, stepsize_controller=controller, max_steps=config.max_steps, throw=False,
                              adjoint=how)

    def outputs(t, w):
        def out(z, d):
            plant, params, inputs, scale = eqx.combine(d, static["tree"])
            return plant.outputs(t, jax.tree.map(jnp.multiply, unravel(z), scale), params, inputs)

        o, tangent = jax.linearize(out, w[:n], dyn)
        return o, jax.vmap(tangent)(w[n:].reshape(p, n), ddyn)

    outs, douts = jax.vmap(outputs)(ts, sol.ys)
    _, _, _, scale = eqx.combine(dyn, static["tree"])
    states = jax.tree.map(jnp.multiply, jax.vmap(unravel)(sol.ys[:, :n]), scale)
    trajectory = Trajectory(ts=ts, states=states, outputs=outs, result=sol.result, num_steps=sol.stats["num_steps"],
                            equilibrium_ok=eq_ok)
    return trajectory, {k: jnp.swapaxes(v, 1, 2) if v.ndim == 3 else v for k, v in douts.items()}
