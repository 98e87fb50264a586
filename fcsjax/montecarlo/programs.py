"""The device programs of the Monte Carlo: a chunk of samples through the closed loop, vmapped over
the samples (and the frequencies of a sweep) and sharded over every JAX device, and the gradients of
the static force fight at the trim.

A chunk's parameter trees are stacked along a sample axis and put on the devices as global arrays
sharded along it (``NamedSharding(Mesh(jax.devices(), ("samples",)), PartitionSpec("samples"))``).
Each program is one SPMD program over that mesh: a ``jit`` of a ``shard_map`` of the ``vmap`` of the
loop, so that every device runs the loop on its own rows, all at once and with no collective between
them; its results are sharded the same way. Across processes (``jax.distributed``) the mesh spans
every process's devices and the results are gathered with ``multihost_utils.process_allgather``.

The CPU's host devices (``XLA_FLAGS=--xla_force_host_platform_device_count=N``) run their shares on
XLA's intra-op thread pool, one thread per device. jaxlib's batched SVD (the trim's least-squares
Newton step until 2026-12-21) split its batch over that same pool and waited for it: with no more
threads than devices every thread waited and the run hung (jax 0.10.2, 2 host devices on 2 cores, in
the first chunk or the second). The trim now solves its steps by LU (:mod:`fcsjax.solve.newton`), but
jaxlib's other batched LAPACK kernels (the solver's LU) may share the pattern, so :mod:`fcsjax` still
gives the pool more threads than devices when host devices are asked for (``NPROC``, read by XLA when
it starts; see ``fcsjax/__init__.py``).

A sample whose parameters break their physical bounds (:func:`fcsjax.physics.params.valid`) is run
with the nominal values instead (so it cannot stall the batch) and flagged.
"""

from __future__ import annotations

import numpy as np

from fcsjax.files.cache import compiler_options, kept_store, traced_folder, traced_program
from fcsjax.montecarlo.spec import T_STEP, MonteCarloError, Scenario, Spec
from fcsjax.physics import params as params_tree

# Samples per device and chunk (see "Memory per chunk" in docs/montecarlo.md): on 2 CPU cores 64 ran at 0.041 s per
# sample, 32 at 0.045 and 16 at 0.058 (python benchmarks/montecarlo.py --chunk-size K).
DEFAULT_CHUNK = 64

# The solver's tolerance for the Monte Carlo runs (rtol = atol, on the scaled state): 5e-5, five times
# the paper's 1e-5, for 1636 steps per 1.5 s step instead of 2185. With the ADC and DAC quantisation
# taken out (40-bit words), 4 drawn samples of the built-in set agree with rtol 1e-8 to 7.0e-8 in the
# force-fight peak, 2.9e-7 in its RMS, 5.3e-6 in the lug load peak, 7.3e-6 in the pressure extremes and
# 1.4e-5 in the surface error peak (tests/test_montecarlo.py::test_the_solver_tolerance_is_converged).
# 1e-4 (1553 steps) was enough before the lines' pressure waves (in the plant since 2026-12-15): with
# them its lug load peak is 2.0e-5 off. With the 16-bit quantisation in, one LSB read differently moves
# the peak by about 2e-3 at any tolerance.
TOLERANCE = 5e-5


def _jax():
    import jax

    jax.config.update("jax_enable_x64", True)
    return jax


def solver_config():
    """The :class:`fcsjax.SolverConfig` of the Monte Carlo runs (see :data:`TOLERANCE`)."""
    from fcsjax.solve.simulate import SolverConfig

    return SolverConfig(rtol=TOLERANCE, atol=TOLERANCE)


def scenario_inputs(sc: Scenario, nominal):
    """The :class:`fcsjax.closed_loop.ClosedLoopInputs` of a scenario (the sweep's batched over frequency)."""
    import equinox as eqx
    import jax.numpy as jnp

    from fcsjax.physics.signals import Sine, Step
    from fcsjax.solve.closed_loop import ClosedLoopInputs

    if sc.name == "step":
        hm = sc.load * float(nominal.surface.design_hinge_moment)
        return ClosedLoopInputs(theta_cmd=Step(T_STEP, sc.angle), hinge_moment=Step(T_STEP, hm))
    if sc.name == "sine":
        return ClosedLoopInputs(theta_cmd=Sine(amplitude=sc.amplitude, frequency=sc.frequencies[0]))
    jax = _jax()
    freqs = jnp.asarray(sc.frequencies, dtype=float)
    inputs = params_tree.as_arrays(ClosedLoopInputs(theta_cmd=Sine(amplitude=sc.amplitude, frequency=1.0)))
    inputs = jax.tree.map(lambda x: jnp.broadcast_to(x, freqs.shape), inputs)
    return eqx.tree_at(lambda i: i.theta_cmd.frequency, inputs, freqs)


def _amplitude(ts, y, f, duration):
    """Least-squares sine amplitude of ``y`` at ``f`` over the record's last whole periods (traceable)."""
    import jax.numpy as jnp

    period = 1.0 / f
    cycles = jnp.maximum(1.0, jnp.floor(0.4 * duration / period))
    start = jnp.maximum(duration - cycles * period, 0.25 * duration)
    w = (ts >= start - 1e-9).astype(float)
    x = jnp.stack([jnp.ones_like(ts), jnp.sin(2 * jnp.pi * f * ts), jnp.cos(2 * jnp.pi * f * ts)], axis=1) * w[:, None]
    beta = jnp.linalg.solve(x.T @ x, x.T @ (y * w))
    return jnp.hypot(beta[1], beta[2])


def metrics(out, result, trim_ok, steps):
    """The per-sample figures of one closed-loop run's outputs (traceable), and its flags."""
    import diffrax
    import jax.numpy as jnp

    ff = out["force_fight"]
    f1, f2 = out["force_1"], out["force_2"]
    err = jnp.rad2deg(out["theta_ref"] - out["theta_s"])
    pressures = jnp.stack([out[k] for k in ("p_a_1", "p_b_1", "p_a_2", "p_b_2")])
    m = dict(
        force_fight_peak_N=jnp.max(jnp.abs(ff)), force_fight_rms_N=jnp.sqrt(jnp.mean(ff**2)),
        force_fight_initial_N=ff[0], force_fight_final_N=ff[-1],
        lug_1_peak_N=jnp.max(jnp.abs(f1)), lug_2_peak_N=jnp.max(jnp.abs(f2)),
        lug_load_peak_N=jnp.maximum(jnp.max(jnp.abs(f1)), jnp.max(jnp.abs(f2))),
        surface_error_peak_deg=jnp.max(jnp.abs(err)), surface_error_final_deg=err[-1],
        pressure_max_Pa=jnp.max(pressures), pressure_min_Pa=jnp.min(pressures),
    )
    solver_ok = result == diffrax.RESULTS.successful
    return m, solver_ok, trim_ok, steps


def _chunk_local(loop, batch, nominal, inputs, n, config, kind, duration):
    """A chunk: the loop vmapped over the rows of ``batch`` (a parameter tree), with W factorised by the
    sparse LU (``SolverConfig.batched``)."""
    import dataclasses

    import jax
    import jax.numpy as jnp

    config = dataclasses.replace(config, batched=True)

    ts = jnp.arange(n) * loop.period

    def one(p):
        good = params_tree.valid(p)
        # An out-of-bounds sample runs the nominal values (it must not stall the batch) and is flagged.
        p = jax.tree.map(lambda a, b: jnp.where(good, a, b), p, nominal)

        def run(inp):
            _, _, out, result, steps, trim_ok = loop.run(p, inp, n, config)
            return out, result, trim_ok, steps

        if kind == "sweep":
            outs, result, trim_ok, steps = jax.vmap(run)(inputs)
            amp = jax.vmap(lambda y, f: _amplitude(ts, y, f, duration))(outs["force_fight"],
                                                                       inputs.theta_cmd.frequency)
            ms, solver_ok, trim_ok, steps = jax.vmap(metrics)(outs, result, trim_ok, steps)
            m = {k: (jnp.max(x) if k.endswith(("peak_N", "rms_N", "peak_deg", "max_Pa")) else
                     jnp.min(x) if k == "pressure_min_Pa" else x[0]) for k, x in ms.items()}
            flags = dict(valid=good, trim_ok=jnp.all(trim_ok), solver_ok=jnp.all(solver_ok),
                         num_steps=jnp.sum(steps))
            return m, flags, dict(amplitude=amp)
        out, result, trim_ok, steps = run(inputs)
        m, solver_ok, trim_ok, steps = metrics(out, result, trim_ok, steps)
        extra = dict(force_1=out["force_1"], force_2=out["force_2"])
        if kind == "sine":
            extra["amplitude"] = _amplitude(ts, out["force_fight"], inputs.theta_cmd.frequency, duration)[None]
        return m, dict(valid=good, trim_ok=trim_ok, solver_ok=solver_ok, num_steps=steps), extra

    return jax.vmap(one)(batch)


def _grad_local(loop, batch, nominal, inputs, t0):
    """The static force fight at the trim and its gradient w.r.t. every parameter.
    An out-of-bounds sample is differentiated at the nominal values instead (as the chunk runs it) and
    flagged: a singular trim there would stop the whole batch's linear solves."""
    import jax
    import jax.numpy as jnp

    from fcsjax.solve.closed_loop import held_inputs

    def static_ff(p):
        y, lane, ok = loop.trim(p, inputs, t0)
        out = loop.held.outputs(t0, y, p, held_inputs(inputs, lane.current))
        return out["force_fight"], ok

    def one(p):
        good = params_tree.valid(p)
        p = jax.tree.map(lambda a, b: jnp.where(good, a, b), p, nominal)
        (ff, ok), g = jax.value_and_grad(static_ff, has_aux=True)(p)
        return ff, ok & good, g

    return jax.vmap(one)(batch)


def figure_value(m: dict, figure: tuple[str, bool]):
    """The figure ``(metric, absolute)`` of one sample's metrics (traceable)."""
    import jax.numpy as jnp

    name, absolute = figure
    return jnp.abs(m[name]) if absolute else m[name]


def _jacobian_local(loop, x, nominal, inputs, n, config, targets, figure):
    """A figure of the closed-loop run and its gradient with respect to the sampled
    variables (rows of ``x``; variable ``j`` sets the paths ``targets[j]``), by forward mode (``jacfwd``
    through the stepping loop), vmapped, with W factorised by the sparse LU. A sample
    out of its bounds runs the nominal values and is flagged."""
    import dataclasses

    import jax
    import jax.numpy as jnp

    config = dataclasses.replace(config, batched=True)

    def set_values(xi):
        p = nominal
        for j, paths in enumerate(targets):
            for t in paths:
                p = params_tree.replace(p, t, xi[j])
        return p

    def value(xi):
        p = set_values(xi)
        good = params_tree.valid(p)
        p = jax.tree.map(lambda a, b: jnp.where(good, a, b), p, nominal)
        _, _, out, result, steps, trim_ok = loop.run(p, inputs, n, config)
        m, solver_ok, trim_ok, steps = metrics(out, result, trim_ok, steps)
        f = figure_value(m, figure)
        return f, (f, good & solver_ok & trim_ok)

    def one(xi):
        g, (f, ok) = jax.jacfwd(value, has_aux=True)(xi)
        return f, g, ok & jnp.all(jnp.isfinite(g)) & jnp.isfinite(f)

    return jax.vmap(one)(x)


_PROGRAMS: dict = {}


def program(name: str, loop, n=None, config=None, kind=None, duration=None, targets=None, figure=None):
    """The jitted SPMD program ``name`` ("chunk", "gradients" or "jacobian"), kept per key: called on
    arrays sharded along the samples (:func:`_shard`), it runs every device's rows at once, and its
    results are sharded the same way."""
    jax = _jax()
    key = (name, loop, n, config, kind, duration, targets, figure)
    if key not in _PROGRAMS:
        if name == "chunk":
            def local(batch, nominal, inputs):
                return _chunk_local(loop, batch, nominal, inputs, n, config, kind, duration)
        elif name == "jacobian":
            def local(x, nominal, inputs):
                return _jacobian_local(loop, x, nominal, inputs, n, config, targets, figure)
        else:
            def local(batch, nominal, inputs, t0):
                return _grad_local(loop, batch, nominal, inputs, t0)
        # fcsjax's XLA options for the chunk (the closed loop: compiled in about half the time, running
        # as fast; fcsjax.files.cache); the derivative programs keep XLA's defaults (unmeasured).
        options = compiler_options() if name == "chunk" else {}
        run = _per_device(local)
        _PROGRAMS[key] = _kept(key, run, jax.jit(run, compiler_options=options), options)
    return _PROGRAMS[key]


def _kept(key, fun, jitted, options):
    """``jitted``, its traced program kept on disk inside a command (fcsjax.files.cache.traced_program,
    named by ``key``, which determines ``fun``): a second run of the same structure neither traces nor
    compiles it."""
    kept = kept_store()

    def call(*args):
        if traced_folder() is not None:
            out = traced_program(fun, args, {}, options, kept, identity=("fcsjax.montecarlo.programs.program", key))
            if out is not None:
                return out
        return jitted(*args)

    return call


def _per_device(local):
    """``local`` (its first argument's rows the samples, the others the same for all) as one SPMD
    program in which every device runs it on its own rows (``shard_map``), the results sharded the same
    way. A ``jit`` of the vmapped loop, partitioned by XLA instead, all-reduces the batched loop's
    condition (whether any row still runs) across the devices at every iteration, which holds them in
    step: on 2 host devices the Monte Carlo's 1000 samples then took 0.70-0.74 of one device's time (0.59-0.68 so)."""
    jax = _jax()
    from jax.sharding import PartitionSpec

    def specs(*args):
        return (PartitionSpec("samples"),) + (PartitionSpec(),) * (len(args) - 1)

    def run(*args):
        return jax.shard_map(local, mesh=_sharding().mesh, in_specs=specs(*args), out_specs=PartitionSpec("samples"),
                             check_vma=False)(*args)

    return run


def check_host_threads() -> None:
    """Refuse, with the remedy, to run several CPU host devices on a thread pool that would hang (see
    the module's docstring): XLA's pool has ``NPROC`` threads, else one per core, and needs more than
    there are host devices."""
    import os

    n = sum(d.platform == "cpu" for d in _jax().local_devices())
    if n < 2:
        return
    try:
        threads = int(os.environ.get("NPROC", ""))
    except ValueError:
        threads = os.cpu_count() or 1
    if threads <= n:
        raise MonteCarloError(f"{n} CPU host devices need more than {n} threads in XLA's pool, which has {threads}: "
                              f"set NPROC={n + 1} in the environment, or import fcsjax before "
                              "JAX (it sets NPROC), or run one host device")


def batch_params(spec: Spec, values: np.ndarray):
    """The parameter tree with a leading sample axis: the nominal values, each variable's column at its paths."""
    jax = _jax()
    m = values.shape[0]
    batch = jax.tree.map(lambda x: np.full(m, float(x)), spec.nominal)
    for j, v in enumerate(spec.variables):
        for t in v.targets:
            batch = params_tree.replace(batch, t, np.asarray(values[:, j], dtype=float))
    return batch


def devices() -> list:
    return list(_jax().devices())


def _sharding():
    jax = _jax()
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    mesh = Mesh(np.array(jax.devices()), ("samples",))
    return NamedSharding(mesh, PartitionSpec("samples"))


def _shard(values: np.ndarray):
    """``values`` (rows = samples) as a global array whose rows are spread over every device."""
    jax = _jax()
    sharding = _sharding()
    return jax.make_array_from_callback(values.shape, sharding, lambda idx: values[idx])


def _gather(x) -> np.ndarray:
    if getattr(x, "is_fully_addressable", True):
        return np.asarray(x)
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(x, tiled=True))


def default_chunk_size(scenario: Scenario, n_devices: int | None = None) -> int:
    """:data:`DEFAULT_CHUNK` samples per device (per frequency of a sweep: fewer samples, at least one)."""
    nd = len(devices()) if n_devices is None else n_devices
    per = max(1, DEFAULT_CHUNK // max(1, len(scenario.frequencies) if scenario.name == "sweep" else 1))
    return per * nd


def figure_jacobian(spec: Spec, scenario: Scenario, values: np.ndarray, figure: tuple[str, bool]) -> dict:
    """A figure (``(metric, absolute)``, e.g. ``("force_fight_peak_N", False)``) of the scenario run on
    each row of ``values`` (a multiple of the device count; the step or sine scenario) and its gradient
    with respect to the spec's variables: ``{"figure": (m,), "gradient": (m, k), "ok": (m,)}``."""
    from fcsjax.solve.closed_loop import ClosedLoop, samples

    if scenario.name == "sweep":
        raise ValueError("figure gradients are for the step and sine scenarios (not the sweep)")
    loop = ClosedLoop()
    nominal = params_tree.as_arrays(spec.nominal)
    inputs = params_tree.as_arrays(scenario_inputs(scenario, spec.nominal))
    n = samples(loop, scenario.duration)
    targets = tuple(v.targets for v in spec.variables)
    check_host_threads()
    jac = program("jacobian", loop, n, solver_config(), scenario.name, scenario.duration, targets, figure)
    x = _shard(np.asarray(values, dtype=float))
    f, g, ok = jac(x, nominal, inputs)
    return {"figure": _gather(f), "gradient": _gather(g), "ok": _gather(ok)}


def simulate_chunk(spec: Spec, scenario: Scenario, values: np.ndarray, *, gradients: bool = True) -> dict:
    """Run the rows of ``values`` (one chunk, a multiple of the device count) through the scenario;
    returns numpy per-sample metrics, flags, extras (histories, amplitudes) and gradients."""
    import jax.numpy as jnp

    from fcsjax.solve.closed_loop import ClosedLoop, ClosedLoopInputs, samples
    jax = _jax()
    loop = ClosedLoop()
    nominal = params_tree.as_arrays(spec.nominal)
    inputs = params_tree.as_arrays(scenario_inputs(scenario, spec.nominal))
    n = samples(loop, scenario.duration)
    batch = jax.tree.map(_shard, batch_params(spec, np.asarray(values, dtype=float)))
    check_host_threads()
    chunk = program("chunk", loop, n, solver_config(), scenario.name, scenario.duration)
    m, flags, extra = chunk(batch, nominal, inputs)
    res = {"metrics": {k: _gather(v) for k, v in m.items()}, "flags": {k: _gather(v) for k, v in flags.items()},
           "extra": {k: _gather(v) for k, v in extra.items()}}
    if gradients:
        # The static force fight at the trim of a zero command, where every scenario starts (the trim
        # at a scenario's final command is not used: from its zero-angle guess the trim's Newton does
        # not converge at a 15 deg command).
        ff, ok, g = program("gradients", loop)(batch, nominal, params_tree.as_arrays(ClosedLoopInputs()),
                                               jnp.asarray(0.0, dtype=float))
        g = jax.tree.map(_gather, g)
        grad = np.stack([sum(np.asarray(params_tree.get(g, t)) for t in v.targets) for v in spec.variables], axis=1)
        res["gradient"] = dict(static_force_fight_N=_gather(ff), ok=_gather(ok), grad=grad)
    return res
