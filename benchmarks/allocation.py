"""Benchmark of ``fcsjax allocate``: the gradient search against a derivative-free one on the same samples.

``allocation_section(n, duration, fraction)`` allocates the built-in tolerances (their step shortened
to ``duration``) for ``force_fight_peak_N p99 <= fraction x`` its value at the file's widths, twice on
the same ``n`` reparameterised samples:

- ``alloc_s``, ``alloc_evaluations``, ``alloc_cost``: :func:`fcsjax.montecarlo.allocation.allocate`
  (the common factor, then SLSQP with the smooth quantile's gradient through the solver), compiles
  included (``alloc_first_evaluation_s``: the first evaluation, which compiles both programs);
- ``cobyla_s``, ``cobyla_evaluations``, ``cobyla_cost``: what a user without the gradients would
  reach for, scipy's COBYLA on the same problem (log ratios, the same bounds, the same smooth
  quantile of the same samples, forward runs only), from the file's widths, at most
  ``cobyla_budget`` evaluations, its best point that meets the limit to 0.1 %;
- ``alloc_cost_common_factor``, the baseline, and ``alloc_cost_before``.

Run alone: ``python benchmarks/allocation.py [--n N] [--duration S] [--json PATH]``.
"""

from __future__ import annotations

import argparse
import json
import math
import time

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)


def allocation_section(n: int = 128, duration: float = 0.3, fraction: float = 0.7, cobyla_budget: int = 60) -> dict:
    from scipy import optimize

    from fcsjax.montecarlo import DEFAULT_TOLERANCES_TOML, allocation, loads
    from fcsjax.montecarlo.sampling import scores

    spec = loads(DEFAULT_TOLERANCES_TOML + f'\n[scenario.step]\nduration = "{duration} s"\n', "<built-in, short step>")
    figure = allocation.ClosedLoopFigure(spec, "step", "force_fight_peak_N")
    z = scores(spec, n)
    t0 = time.perf_counter()
    x = allocation.sample_values(spec, z, np.ones(len(spec.tolerances)))
    f, ok = figure.values(x)
    q0, _ = allocation.smooth_quantile(f[ok], 0.99)
    limit = allocation.parse_limit(f"force_fight_peak_N p99 <= {fraction * q0:.6g} N")
    times = []

    def progress(line):
        times.append(time.perf_counter())

    t1 = time.perf_counter()
    a = allocation.allocate(spec, limit, n=n, figure=figure, progress=progress)
    out = {"alloc_n": n, "alloc_duration_s": duration, "alloc_limit_N": limit.value, "alloc_before_p99_N": q0,
           "alloc_s": time.perf_counter() - t1, "alloc_first_evaluation_s": times[0] - t1 if times else None,
           "alloc_forward_s": t1 - t0, "alloc_evaluations": a.evaluations, "alloc_cost": a.after.cost,
           "alloc_cost_common_factor": a.common.cost, "alloc_cost_before": a.before.cost,
           "alloc_ratios": [float(r) for r in a.after.ratios]}

    free = np.array([t.allocate for t in spec.tolerances])
    lo, hi = np.log(a.bounds[free, 0]), np.log(a.bounds[free, 1])
    evaluated = []

    def ratios(u):
        r = np.ones(len(spec.tolerances))
        r[free] = np.exp(u)
        return r

    def quantile(u):
        xs = allocation.sample_values(spec, z, ratios(u))
        fs, oks = figure.values(xs)
        q = allocation.smooth_quantile(fs[oks], 0.99)[0]
        evaluated.append((allocation.costs(spec, ratios(u)).sum(), q))
        return q

    c0 = a.before.cost
    t2 = time.perf_counter()
    optimize.minimize(lambda u: allocation.costs(spec, ratios(u)).sum() / c0, np.zeros(free.sum()), method="COBYLA",
                      constraints=[dict(type="ineq", fun=lambda u: 1.0 - quantile(u) / limit.value)]
                      + [dict(type="ineq", fun=lambda u, i=i: u[i] - lo[i]) for i in range(free.sum())]
                      + [dict(type="ineq", fun=lambda u, i=i: hi[i] - u[i]) for i in range(free.sum())],
                      options=dict(maxiter=cobyla_budget, rhobeg=0.5, tol=1e-3))
    ok_costs = [c for c, q in evaluated if q <= limit.value * (1 + allocation.FEASIBLE)]
    out.update(cobyla_s=time.perf_counter() - t2, cobyla_evaluations=len(evaluated),
               cobyla_cost=min(ok_costs) if ok_costs else math.nan, cobyla_budget=cobyla_budget)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=128)
    ap.add_argument("--duration", type=float, default=0.3)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    res = allocation_section(args.n, args.duration)
    print(json.dumps(res, indent=2))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh, indent=2)


if __name__ == "__main__":
    main()
