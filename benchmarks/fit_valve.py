"""Benchmark of ``fcsjax fit-valve``: the four-curve fit on about 200,000 synthetic points.

``fit_valve_section()`` makes the four static curves from known parameters with the model itself
(50,000 points each, noise 0.5 % of each curve's range, 0.6 mA hysteresis between the sweeps; no real
data needed), runs the fit once to compile (``fit_valve_compile_s``: the first call less the second)
and times a second, compiled fit of the same curves (``fit_valve_s``). Run alone:
``python benchmarks/fit_valve.py``.
"""

from __future__ import annotations

import dataclasses
import json
import time

import jax

jax.config.update("jax_enable_x64", True)


def fit_valve_section(points_per_curve: int = 50_000) -> dict:
    from fcsjax.physics.params import Ehsv, Fluid
    from identification import valve as vf

    cond = vf.Conditions(supply=3000 * vf.PSI, rated_current=0.025, flow_gain_dp=1000 * vf.PSI, tare=0.6 * vf.LPM)
    kt = cond.rated_opening / cond.rated_current * 0.02 * 4000.0
    true = dataclasses.replace(Ehsv(), rated_current=0.025, torque_constant=kt, area_gradient=0.012, lap=3e-6,
                               radial_clearance=6e-6, pilot_leak_area=2e-9, null_bias=-1e-4)
    curves = vf.synthetic_curves(true, Fluid(), cond, n=points_per_curve, noise=0.005, hysteresis=0.6e-3, seed=0)
    t0 = time.perf_counter()
    vf.fit_valve(curves, cond)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = vf.fit_valve(curves, cond)
    warm = time.perf_counter() - t0
    err = {n: abs(float(x) / getattr(true, n) - 1.0) for n, x in zip(res.names, res.estimates) if hasattr(true, n)}
    return dict(fit_valve_s=warm, fit_valve_compile_s=max(first - warm, 0.0), fit_valve_n_points=int(sum(c.n for c in curves.values())),
                fit_valve_iterations=res.iterations, fit_valve_max_rel_error=max(err.values()),
                fit_valve_converged=bool(res.converged))


if __name__ == "__main__":
    print(json.dumps(fit_valve_section(), indent=2))
