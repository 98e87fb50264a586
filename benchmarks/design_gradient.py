"""Benchmark of the test design refinement's gradient: reverse mode through the record-and-sensitivities
solve (what ``fcsjax design-test`` uses, ``identification.design.solver.refinement_gradient``) against
forward mode over the forward-mode Jacobian through the plain solve (what it used until 2026-12-25;
right since the nested forward mode's fix of the same day), on the shipped example's space.

    python benchmarks/design_gradient.py [--duration 0.3] [--tones 2] [--levels 4] [--runs 3] [--json PATH]

The space (identification/example/design_space.toml) with its record cut to ``--duration`` seconds,
``--tones`` tones kept and ``--levels`` levels; the design variables (log amplitudes, phases, levels)
fixed. Per method: the first call's wall time (trace and compile included; run with
``FCSJAX_CACHE_DIR=`` or a fresh process for a cold figure: this script does not enable JAX's
persistent cache) and the best of ``--runs`` further calls, the objective and the gradient; and how
far the two gradients are apart (largest difference over the largest component).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

SPACE = Path(__file__).resolve().parents[1] / "identification" / "example" / "design_space.toml"


def _space(duration: float, tones: int, levels: int, folder: Path):
    from identification import design

    text = SPACE.read_text()
    for old, new in (('duration = "1 s"', f'duration = "{duration} s"'),
                     ('duration = "0.8 s"', f'duration = "{0.8 * duration:.6g} s"'),
                     ("steps = 18", f"steps = {levels}"), ("refine_tones = 8", f"refine_tones = {tones}")):
        assert text.count(old) == 1, old
        text = text.replace(old, new)
    path = folder / "design_space.toml"
    path.write_text(text)
    return design.load_space(path)


def nested_forward_gradient(problem, x):
    """The refinement's objective and gradient as the design computed them until 2026-12-25: ``J`` by
    ``jax.jacfwd`` through :func:`fcsjax.solve.simulate.simulate_arrays`, its criterion's gradient by
    ``jax.jacfwd`` again (one tangent per design variable)."""
    import dataclasses

    import jax
    import jax.numpy as jnp

    from fcsjax.solve.simulate import simulate_arrays
    from identification.design.criteria import criterion
    from identification.design.solver import relative_params
    from identification.design.space import PENALTY
    from identification.design.waves import limit_excess

    config = dataclasses.replace(problem.config, adjoint="forward")

    def record(rel, pr, x):
        params = relative_params(pr.paths, pr.params, pr.nominal, rel)
        tr = simulate_arrays(pr.system, params, pr.inputs_of(x), pr.ts, None, config)
        fitted = jnp.stack([tr.outputs[c] for c in pr.channels], axis=1) / pr.sigma
        lim = (jnp.stack([tr.outputs[c] for c in pr.lim_names], axis=1) if pr.lim_names
               else jnp.zeros((pr.ts.shape[0], 0)))
        return fitted, (lim, tr.ok)

    def objective(x, pr):
        jac, (lim, ok) = jax.jacfwd(record, has_aux=True)(jnp.ones(len(pr.paths)), pr, x)
        jac = jac.reshape(-1, jac.shape[-1]) * pr.weights
        value = criterion(jac.T @ jac, pr.criterion, smooth=True)
        obj = jnp.where(ok, value - PENALTY * limit_excess(lim, pr.lim_names, pr.limits), -jnp.inf)
        return obj, (obj, value)

    return _nested(objective)(x, problem)


def _nested(objective):
    import equinox as eqx
    import jax

    key = "nested"
    if key not in _PROGRAMS:
        _PROGRAMS[key] = eqx.filter_jit(jax.jacfwd(objective, has_aux=True))
    return _PROGRAMS[key]


_PROGRAMS: dict = {}


def _timed(fn, runs):
    import jax

    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    best = np.inf
    for _ in range(runs):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return out, first, best


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=0.3)
    ap.add_argument("--tones", type=int, default=2)
    ap.add_argument("--levels", type=int, default=4)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)

    import fcsjax  # noqa: F401, I001  (before JAX: its thread pool, as a user's script has it)
    import jax.numpy as jnp

    from identification.design.run import noise_sigmas
    from identification.design.solver import noise_free_record, refinement_gradient, refinement_problem

    with tempfile.TemporaryDirectory() as tmp:
        space = _space(args.duration, args.tones, args.levels, Path(tmp))
    sigma = noise_sigmas(space, noise_free_record(space, space.scenario.inputs))
    freqs = np.asarray(space.frequencies)[np.linspace(1, len(space.frequencies) - 2, args.tones).astype(int)]
    problem = refinement_problem(space, sigma, freqs)
    rng = np.random.default_rng(0)
    x = jnp.asarray(np.concatenate([np.log(rng.uniform(0.2, 0.4, args.tones)), rng.uniform(0, 2 * np.pi, args.tones),
                                    rng.uniform(-0.3, 0.3, len(space.step_times))]))
    out = {"duration_s": args.duration, "tones": args.tones, "levels": len(space.step_times), "variables": int(x.size)}
    (g_rev, (obj_rev, _)), first, best = _timed(lambda: refinement_gradient(problem, x), args.runs)
    out["reverse"] = {"first_call_s": round(first, 2), "call_s": round(best, 3), "objective": float(obj_rev)}
    print(f"reverse mode through the sensitivities: first call {first:.1f} s, then {best:.2f} s", flush=True)
    (g_fwd, (obj_fwd, _)), first, best = _timed(lambda: nested_forward_gradient(problem, x), args.runs)
    out["nested_forward"] = {"first_call_s": round(first, 2), "call_s": round(best, 3), "objective": float(obj_fwd)}
    print(f"forward over forward mode: first call {first:.1f} s, then {best:.2f} s", flush=True)
    g_rev, g_fwd = np.asarray(g_rev), np.asarray(g_fwd)
    out["gradient_difference"] = float(np.max(np.abs(g_rev - g_fwd)) / np.max(np.abs(g_fwd)))
    out["objective_difference"] = abs(float(obj_rev) - float(obj_fwd)) / abs(float(obj_fwd))
    print(f"{x.size} variables; gradients apart by {out['gradient_difference']:.2e} of the largest component, "
          f"objectives by {out['objective_difference']:.2e}")
    print(json.dumps(out, indent=1))
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
