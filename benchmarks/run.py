"""Benchmarks of fcsjax against the tools a Python user would pick instead.

    python benchmarks/run.py --json PATH [--quick] [--closed-loop-only] [--fit-only] [--fit-valve-only]
                             [--montecarlo-only] [--design-only] [--allocation-only]

Main scenario, the closed loop (``closed_loop_*``): the paper's +15 deg step, 1.5 s simulated, both
position loops sampled at 1 kHz with the plant integrated between samples
(:func:`fcsjax.paper.step_case`, rtol = atol = 1e-5):
- ``closed_loop_sim_s`` (median of repeats, compiled), ``closed_loop_compile_s``, ``closed_loop_steps``;
- ``closed_loop_scipy_lsoda_s``, ``closed_loop_scipy_bdf_s``: scipy's solve_ivp driving the *same*
  sampled-data loop (:mod:`fcsjax.solve.reference`: the same jitted lanes, vector field and Jacobian, one
  solve_ivp per sample at the same tolerances); ``closed_loop_max_abs_diff_deg`` against them.

Identification (``fit_*``): the shipped example, identification/example/experiment.toml: three
parameters (bulk modulus, internal leak area, valve area gradient) fitted to three 1 s records of the
single-actuator rig sampled at 1 kHz (a step, two sine sweeps at 3000 and 2000 psi), 1 % noise:
- ``fit_s``: :func:`identification.fit.fit` (Levenberg-Marquardt) once its code is compiled;
  ``fit_compile_s``: compiling the residuals and their forward-mode Jacobian (a first run's extra
  cost, paid once per record structure and kept by the persistent cache of the command line);
  ``fit_iterations``, ``fit_max_rel_error`` (of the estimates against the true values);
- ``fit_residuals_s``: one evaluation of all residuals (the three forward solves, vmapped);
  ``fit_jacobian_s``: the residuals with their 3-column Jacobian (one jacfwd pass), and
  ``fit_jacobian_vs_residuals``, the price of the derivatives in forward solves.

Servovalve acceptance fit (``fit_valve_*``, :mod:`benchmarks.fit_valve`): ``fcsjax fit-valve``'s fit
of the four static curves, 200,000 synthetic points made by the model: ``fit_valve_s`` compiled,
``fit_valve_compile_s``, ``fit_valve_iterations``, ``fit_valve_max_rel_error``.

Monte Carlo (``mc_*``, :mod:`benchmarks.montecarlo`): 1000 samples of the 1.5 s closed-loop step
with the default tolerances, chunked and vmapped: ``mc1000_s``, ``mc_per_sample_s``, ``mc_single_s``,
``mc_batch_ratio``, ``mc_chunk_size``, ``mc_peak_memory_per_chunk_mb``. Run only with
``--montecarlo-only`` (a few minutes on 2 cores).

Test design (``design_*``, :mod:`benchmarks.design`): ``fcsjax design-test`` on the shipped
``identification/example/design_space.toml``: ``design_cold_s`` (compiles included), each parameter's
predicted standard error designed against the baseline (``design_se_ratio_*``), and the same for a
random binary sequence and a Schroeder multisine at the same current limit
(``design_se_ratio_prbs_*``, ``design_se_ratio_schroeder_*``). Run only with ``--design-only`` (half
an hour on 2 cores).

Tolerance allocation (``alloc_*``, ``cobyla_*``, :mod:`benchmarks.allocation`): ``fcsjax allocate``'s
search (common factor, then SLSQP with the smooth quantile's gradient through the solver) against
scipy's derivative-free COBYLA on the same reparameterised samples of the built-in tolerances (a
0.3 s step, 128 samples, p99 of the force-fight peak limited to 0.7x its value): wall time,
evaluations and the cost each reaches. Run only with ``--allocation-only`` (tens of minutes on 2 cores).

Open-loop plant (the built-in open-loop scenario), on this machine and in one run:
- ``compile_s``: first call of the built-in open-loop scenario (1.5 s simulated), compile included,
  less the warm call time;
- ``sim_s``: the same call once compiled (median of repeats);
- ``scipy_lsoda_s``, ``scipy_bdf_s``: scipy.integrate.solve_ivp on the *same* vector field (the jitted
  JAX field and its jitted Jacobian, on the same scaled state, same rtol/atol, integrated piecewise
  between the same input discontinuities), i.e. scipy given every advantage we have except the
  solver loop itself; ``max_abs_diff_mm``: the largest difference of the ram positions against them;
- ``kvaerno5_s``: diffrax's Kvaerno5 on the same problem (our default in the open loop is the ROS34PW2 Rosenbrock W-method);
- ``batch256_per_sample_s``: a vmapped batch of 256 parameter sets, per sample; ``single_s``: one call;
- ``grad_s``: jax.value_and_grad of a trajectory loss w.r.t. the whole parameter tree (the W-method's
  discrete adjoint, fcsjax.solve.adjoint); ``grad_recursive_s``: the same through diffrax's
  checkpointed loop; ``fwd_s``: the same loss, forward only (``--grad-only`` runs just these).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree
from scipy.integrate import solve_ivp

import fcsjax
from fcsjax.physics.params import as_arrays
from fcsjax.solve.simulate import equilibrium, scaled_field


def _timed(fn, repeats=5):
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        out.append(time.perf_counter() - t)
    return statistics.median(out)


def default_case():
    from fcsjax.scenario import default_scenario

    sc = default_scenario()
    return sc.system, as_arrays(sc.params), as_arrays(sc.inputs), jnp.asarray(sc.ts)


def scipy_run(system, params, inputs, ts, method, rtol, atol):
    """solve_ivp on the same scaled vector field, piecewise between the inputs' discontinuities."""
    scale = system.scales(params)
    y0, _ = equilibrium(system, params, inputs, ts[0])
    z0, unravel = ravel_pytree(jax.tree.map(jnp.divide, y0, scale))
    field = scaled_field(system)
    args = (params, inputs, scale)

    f = jax.jit(lambda t, v: ravel_pytree(field(t, unravel(v), args))[0])
    jac = jax.jit(jax.jacfwd(lambda v, t: ravel_pytree(field(t, unravel(v), args))[0]))
    f(0.0, z0).block_until_ready()
    jac(z0, 0.0).block_until_ready()

    def fun(t, v):
        return np.asarray(f(t, v))

    def jfun(t, v):
        return np.asarray(jac(v, t))

    ts_np = np.asarray(ts)
    jumps = np.unique(np.asarray(system.jump_times(inputs)))
    edges = [ts_np[0]] + [j for j in jumps if ts_np[0] < j < ts_np[-1]] + [ts_np[-1]]
    t_start = time.perf_counter()
    z, out, nfev = np.asarray(z0), [], 0
    for a, b in zip(edges[:-1], edges[1:]):
        last = b == edges[-1]
        sel = ts_np[(ts_np >= a) & ((ts_np <= b) if last else (ts_np < b))]
        t_eval = np.append(sel, b) if not last else sel
        sol = solve_ivp(fun, (a, b), z, method=method, t_eval=t_eval, rtol=rtol, atol=atol, jac=jfun)
        if not sol.success:
            raise RuntimeError(f"scipy {method} failed: {sol.message}")
        out.append(sol.y.T[: sel.size])
        nfev += sol.nfev
        z = sol.y[:, -1]
    wall = time.perf_counter() - t_start
    zs = np.concatenate(out)
    xp = np.stack([np.asarray(unravel(jnp.asarray(r)).actuators.x_p * scale.actuators.x_p) for r in zs])
    return wall, xp, nfev


def closed_loop_section(res, repeats):
    """The paper's +15 deg closed-loop step: fcsjax against scipy driving the same sampled loop."""
    from fcsjax.paper import job as paper
    from fcsjax.solve.reference import scipy_closed_loop

    params = fcsjax.Params()

    def run():
        return paper.step_case(params, 15.0)[0].outputs["theta_s"]

    t = time.perf_counter()
    theta = np.asarray(jax.block_until_ready(run()))
    first = time.perf_counter() - t
    res["closed_loop_sim_s"] = _timed(run, repeats)
    res["closed_loop_compile_s"] = first - res["closed_loop_sim_s"]
    tr, m = paper.step_case(params, 15.0)
    res["closed_loop_steps"] = int(tr.num_steps)
    res["closed_loop_samples"] = int(tr.ts.size)
    print(f"closed loop, fcsjax rodas3: {res['closed_loop_sim_s']:.3f} s for {paper.DURATION:g} s simulated "
          f"({res['closed_loop_samples']} samples, {res['closed_loop_steps']} steps); compile "
          f"{res['closed_loop_compile_s']:.1f} s")
    inputs = paper.step_inputs(params, 15.0, 0.0)
    cfg = paper.CONFIG
    _, _, _, compiled = scipy_closed_loop(params, inputs, 0.002, method="LSODA", rtol=cfg.rtol, atol=cfg.atol)
    diffs = []
    for method in ("LSODA", "BDF"):
        t = time.perf_counter()
        ts, th, nfev, _ = scipy_closed_loop(params, inputs, paper.DURATION, method=method, rtol=cfg.rtol,
                                            atol=cfg.atol, compiled=compiled)
        wall = time.perf_counter() - t
        key = f"closed_loop_scipy_{method.lower()}"
        res[f"{key}_s"], res[f"{key}_nfev"] = wall, nfev
        diffs.append(float(np.max(np.abs(np.rad2deg(th - theta)))))
        print(f"closed loop, scipy {method}: {wall:.2f} s ({nfev} f calls), max |theta diff| {diffs[-1]:.2e} deg")
    res["closed_loop_max_abs_diff_deg"] = max(diffs)
    res["ratio_closed_loop_vs_lsoda"] = res["closed_loop_sim_s"] / res["closed_loop_scipy_lsoda_s"]


def fit_section(res, repeats):
    from pathlib import Path

    from fcsjax.physics.params import get
    from fcsjax.scenario import load_scenario
    from identification.experiment import load_experiments
    from identification.fit import fit, residual_function

    example = Path(__file__).resolve().parent.parent / "identification" / "example"
    setup = load_experiments(example / "experiment.toml")
    truth = load_scenario(example / "step_3000psi.toml").params
    config = fcsjax.SolverConfig(adjoint="forward")
    residuals, everything = residual_function(setup.experiments, setup.shared, config)
    u0 = jnp.asarray([fp.to_u(fp.initial) for fp in everything])
    t = time.perf_counter()
    jax.block_until_ready(residuals.with_jacobian(u0))
    first = time.perf_counter() - t
    jax.block_until_ready(residuals(u0))
    res["fit_residuals_s"] = _timed(lambda: residuals(u0)[0], repeats)
    res["fit_jacobian_s"] = _timed(lambda: residuals.with_jacobian(u0)[2], repeats)
    res["fit_jacobian_vs_residuals"] = res["fit_jacobian_s"] / res["fit_residuals_s"]
    res["fit_compile_s"] = first - res["fit_jacobian_s"]
    r = fit(setup.experiments, setup.shared, method=setup.options.method, max_iterations=setup.options.max_iterations,
            rtol=setup.options.rtol)
    res["fit_s"] = r.wall_s
    res["fit_iterations"] = r.iterations
    res["fit_converged"] = bool(r.converged)
    errors = [abs(x / float(get(truth, fp.paths[0])) - 1) for x, fp in zip(r.estimates, setup.shared)]
    res["fit_max_rel_error"] = max(errors)
    n = sum(int(e.data[c].shape[0]) for e in setup.experiments for c in e.channels())
    print(f"fit of the example ({len(setup.experiments)} records, {n} residuals, {len(everything)} parameters): "
          f"{r.wall_s:.1f} s compiled, {r.iterations} iterations, max error {res['fit_max_rel_error']:.2%}; "
          f"compile {res['fit_compile_s']:.1f} s; residuals {res['fit_residuals_s']:.2f} s, with Jacobian "
          f"{res['fit_jacobian_s']:.2f} s (x{res['fit_jacobian_vs_residuals']:.2f})")


def fit_valve_section_into(res):
    from fit_valve import fit_valve_section  # benchmarks/fit_valve.py, beside this script

    res.update(fit_valve_section())
    print(f"fit-valve, {res['fit_valve_n_points']} points: {res['fit_valve_s']:.2f} s compiled, "
          f"{res['fit_valve_iterations']} iterations, max error {res['fit_valve_max_rel_error']:.2%}; "
          f"compile {res['fit_valve_compile_s']:.1f} s")


def grad_section(res, repeats, system, params, inputs, ts, config, target):
    """value_and_grad of a trajectory loss over the whole parameter tree: by the W-method's discrete
    adjoint (the default, ``grad_s``) and by JAX's reverse mode through diffrax's checkpointed loop
    (``adjoint="recursive"``, ``grad_recursive_s``), against the loss's forward run (``fwd_s``), the
    three timed in turn, ``repeats`` rounds, medians; first calls (trace and compile) with ``_first_s``."""
    from fcsjax.solve.simulate import simulate_arrays

    def loss_with(cfg):
        def loss(p):
            out = simulate_arrays(system, p, inputs, ts, None, cfg).outputs["xp_1"]
            return jnp.mean(((out - target) / 1e-3) ** 2)

        return loss

    programs = {"fwd": jax.jit(loss_with(config)),
                "grad": jax.jit(jax.value_and_grad(loss_with(config))),
                "grad_recursive": jax.jit(jax.value_and_grad(loss_with(dataclasses.replace(config, adjoint="recursive"))))}
    for key, fn in programs.items():
        t = time.perf_counter()
        jax.block_until_ready(fn(params))
        res[f"{key}_first_s"] = time.perf_counter() - t
    # Interleaved, one call of each in turn, so that a slow spell of the machine falls on all three.
    times = {key: [] for key in programs}
    for _ in range(repeats):
        for key, fn in programs.items():
            times[key].append(_timed(lambda: fn(params), 1))
    for key, ts_ in times.items():
        res[f"{key}_s"] = statistics.median(ts_)
    g, g_rec = programs["grad"](params)[1], programs["grad_recursive"](params)[1]
    res["grad_finite"] = bool(all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(g)))
    res["grad_vs_recursive_max_rel"] = max(
        float(jnp.max(jnp.abs(a - b)) / jnp.maximum(jnp.max(jnp.abs(b)), 1e-300))
        for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(g_rec)) if bool(jnp.any(b != 0)))
    res["ratio_grad_vs_fwd"] = res["grad_s"] / res["fwd_s"]
    res["ratio_grad_recursive_vs_fwd"] = res["grad_recursive_s"] / res["fwd_s"]
    print(f"loss forward {res['fwd_s']:.3f} s; value_and_grad {res['grad_s']:.3f} s "
          f"({res['ratio_grad_vs_fwd']:.2f} forward runs; first call {res['grad_first_s']:.1f} s), through "
          f"diffrax's loop {res['grad_recursive_s']:.3f} s ({res['ratio_grad_recursive_vs_fwd']:.2f}; first call "
          f"{res['grad_recursive_first_s']:.1f} s); gradients agree to {res['grad_vs_recursive_max_rel']:.1e}, "
          f"finite {res['grad_finite']}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", help="write the figures to this JSON file")
    ap.add_argument("--quick", action="store_true", help="fewer repeats, a batch of 32 instead of 256")
    ap.add_argument("--closed-loop-only", action="store_true", help="only the closed-loop (main) scenario")
    ap.add_argument("--fit-only", action="store_true", help="only the identification example")
    ap.add_argument("--fit-valve-only", action="store_true", help="only the servovalve acceptance fit")
    ap.add_argument("--montecarlo-only", action="store_true", help="only the Monte Carlo of tolerances")
    ap.add_argument("--design-only", action="store_true", help="only fcsjax design-test on the shipped example")
    ap.add_argument("--allocation-only", action="store_true", help="only fcsjax allocate against COBYLA")
    ap.add_argument("--grad-only", action="store_true",
                    help="only value_and_grad over the parameter tree, the discrete adjoint against diffrax's loop")
    args = ap.parse_args(argv)
    repeats = 2 if args.quick else 5
    nbatch = 32 if args.quick else 256

    res = {"machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
           "cpu_count": os.cpu_count(), "jax_devices": jax.local_device_count(), "jax": jax.__version__}
    if args.fit_only:
        fit_section(res, repeats)
        _finish(res, args)
        return
    if args.fit_valve_only:
        fit_valve_section_into(res)
        _finish(res, args)
        return
    if args.design_only:
        from design import design_section  # benchmarks/design.py

        res.update(design_section())
        _finish(res, args)
        return
    if args.allocation_only:
        from allocation import allocation_section  # benchmarks/allocation.py

        res.update(allocation_section())
        _finish(res, args)
        return
    if args.montecarlo_only:
        from montecarlo import montecarlo_section  # benchmarks/montecarlo.py

        res.update(montecarlo_section())
        _finish(res, args)
        return
    if args.grad_only:
        system, params, inputs, ts = default_case()
        config = fcsjax.SolverConfig()
        target = fcsjax.simulate(params, inputs, ts, system=system, config=config).outputs["xp_1"] * 1.01
        grad_section(res, repeats, system, params, inputs, ts, config, target)
        _finish(res, args)
        return
    closed_loop_section(res, repeats)
    if args.closed_loop_only:
        _finish(res, args)
        return

    system, params, inputs, ts = default_case()
    config = fcsjax.SolverConfig()

    def run():
        return fcsjax.simulate(params, inputs, ts, system=system, config=config).outputs

    t = time.perf_counter()
    jax.block_until_ready(run())
    first = time.perf_counter() - t
    res["sim_s"] = _timed(run, repeats)
    res["compile_s"] = first - res["sim_s"]
    traj = fcsjax.simulate(params, inputs, ts, system=system, config=config)
    res["sim_steps"] = int(traj.num_steps)
    xp = np.stack([np.asarray(traj.outputs["xp_1"]), np.asarray(traj.outputs["xp_2"])], axis=1)
    print(f"fcsjax {config.method}: {res['sim_s']:.3f} s for {float(ts[-1] - ts[0]):.2f} s simulated, "
          f"{res['sim_steps']} steps; compile {res['compile_s']:.1f} s")

    # diffrax's own stiff solver on the same problem, for comparison with our Rosenbrock solver.
    kv = fcsjax.SolverConfig(solver="kvaerno5", rtol=config.rtol, atol=config.atol)

    def run_kv():
        return fcsjax.simulate(params, inputs, ts, system=system, config=kv).outputs

    jax.block_until_ready(run_kv())
    res["kvaerno5_s"] = _timed(run_kv, max(1, repeats // 2))
    tr_kv = fcsjax.simulate(params, inputs, ts, system=system, config=kv)
    res["kvaerno5_steps"] = int(tr_kv.num_steps)
    res["kvaerno5_max_abs_diff_mm"] = float(np.max(np.abs(np.asarray(tr_kv.outputs["xp_1"]) - xp[:, 0]))) * 1e3
    print(f"diffrax Kvaerno5: {res['kvaerno5_s']:.3f} s, {res['kvaerno5_steps']} steps, "
          f"max |xp diff| {res['kvaerno5_max_abs_diff_mm']:.2e} mm")

    for method, key in (("LSODA", "scipy_lsoda_s"), ("BDF", "scipy_bdf_s")):
        wall, xp_ref, nfev = scipy_run(system, params, inputs, ts, method, config.rtol, config.atol)
        res[key] = wall
        res[f"{key[:-2]}_nfev"] = nfev
        diff = float(np.max(np.abs(xp - xp_ref))) * 1e3
        res[f"max_abs_diff_mm_{method.lower()}"] = diff
        print(f"scipy {method}: {wall:.3f} s ({nfev} f calls), max |xp diff| {diff:.2e} mm")
    res["max_abs_diff_mm"] = max(res["max_abs_diff_mm_lsoda"], res["max_abs_diff_mm_bdf"])

    # Batch of parameter sets: bulk modulus +-20 %, null bias +-0.1 mA, independently per actuator.
    rng = np.random.default_rng(0)

    def sample(k):
        p = params
        for a in ("actuator_1", "actuator_2"):
            p = fcsjax.physics.params.replace(p, f"{a}.fluid.bulk_modulus",
                                      jnp.asarray(1.4e9 * (1 + 0.2 * rng.uniform(-1, 1))))
            p = fcsjax.physics.params.replace(p, f"{a}.ehsv.null_bias", jnp.asarray(1e-4 * rng.uniform(-1, 1)))
        return p

    batch = jax.tree.map(lambda *x: jnp.stack(x), *[sample(k) for k in range(nbatch)])
    one = jax.tree.map(lambda x: x[0], batch)
    from fcsjax.solve.simulate import simulate_arrays

    config_b = dataclasses.replace(config, batched=True)  # W by the sparse LU: cheaper per sample under vmap
    batched = jax.jit(jax.vmap(lambda p: simulate_arrays(system, p, inputs, ts, None, config_b).outputs["xp_1"]))
    jax.block_until_ready(batched(batch))
    single = jax.jit(lambda p: simulate_arrays(system, p, inputs, ts, None, config).outputs["xp_1"])
    jax.block_until_ready(single(one))
    res["single_s"] = _timed(lambda: single(one), repeats)
    tb = _timed(lambda: batched(batch), max(1, repeats // 2))
    res["batch_size"] = nbatch
    res["batch256_per_sample_s"] = tb / nbatch
    print(f"batch of {nbatch}: {tb:.2f} s, {res['batch256_per_sample_s'] * 1e3:.2f} ms per sample; "
          f"single {res['single_s'] * 1e3:.1f} ms (ratio {res['batch256_per_sample_s'] / res['single_s']:.3f})")

    grad_section(res, repeats, system, params, inputs, ts, config, jnp.asarray(xp[:, 0]) * 1.01)

    fit_section(res, repeats)
    fit_valve_section_into(res)

    res["ratio_sim_vs_lsoda"] = res["sim_s"] / res["scipy_lsoda_s"]
    res["ratio_batch_vs_single"] = res["batch256_per_sample_s"] / res["single_s"]
    _finish(res, args)


def _finish(res, args):
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh, indent=2)
    print(json.dumps({k: (round(v, 5) if isinstance(v, float) else v) for k, v in res.items()}, indent=1))


if __name__ == "__main__":
    main()
