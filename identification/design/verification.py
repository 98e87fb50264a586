"""Verification: fits of noisy records of each test, their estimates' scatter against the prediction."""

from __future__ import annotations

import dataclasses
import time

import jax.numpy as jnp
import numpy as np

from identification.design.run import DesignResult
from identification.design.solver import solver_config
from identification.fit import Experiment, FitParameter

# --------------------------------------------------------------------------------------------------
# Verification: fits of noisy records
# --------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Verification:
    """The scatter of the estimates over ``seeds`` noisy records of each test, each fitted as
    ``fcsjax fit`` fits (:func:`identification.fit.fit`, Levenberg-Marquardt from ``start_factor``
    times the nominal values)."""

    seeds: int
    start_factor: float
    estimates: dict  # "designed" / "baseline" -> (seeds, p) array, SI
    converged: dict  # -> number of converged fits
    scatter: dict  # -> (p,) sample standard deviation, SI
    wall_s: float


def verify(res: DesignResult, seeds: int = 16, start_factor: float = 1.1, seed: int = 1000, progress=None,
           stop=None) -> Verification:
    """Fit ``seeds`` noisy records of the designed and of the baseline test (noise drawn with the
    sensors' sigmas, seeds ``seed``, ``seed + 1``, ...) and measure the scatter of the estimates."""
    from identification.fit import fit

    sp = res.space
    t0 = time.perf_counter()
    fps = [FitParameter(p, start_factor * v, v / 10.0, v * 10.0) for p, v in zip(sp.paths, sp.nominal)]
    estimates, converged, scatter = {}, {}, {}
    for name, rep in (("designed", res.designed), ("baseline", res.baseline)):
        rows, ok = [], 0
        for k in range(seeds):
            if stop is not None and stop.is_set():
                raise KeyboardInterrupt
            rng = np.random.default_rng(seed + k)
            data = {c: rep.outputs[c] + res.sigma[c] * rng.standard_normal(rep.outputs[c].shape) for c in sp.channels}
            e = Experiment(sp.scenario.system, sp.params(), rep.inputs, jnp.asarray(sp.scenario.ts), data,
                           {c: res.sigma[c] for c in sp.channels}, name=f"{name}_{k}")
            f = fit([e], fps, max_iterations=30, config=solver_config(sp), stop=stop)
            rows.append(np.asarray(f.estimates))
            ok += bool(f.converged)
            if progress is not None:
                progress(f"verification: {name} record {k + 1}/{seeds}: "
                         + ", ".join(f"{x / v - 1:+.3%}" for x, v in zip(f.estimates, sp.nominal))
                         + ("" if f.converged else f" (NOT converged: {f.stopped})"))
        estimates[name] = np.stack(rows)
        converged[name] = ok
        scatter[name] = np.std(estimates[name], axis=0, ddof=1)
    return Verification(seeds=seeds, start_factor=start_factor, estimates=estimates, converged=converged,
                        scatter=scatter, wall_s=time.perf_counter() - t0)


def verification_json(res: DesignResult, v: Verification) -> dict:
    """The ``verified`` entry of ``design.json``: per test and parameter the scatter of the estimates,
    the predicted standard error and their ratio."""
    sp = res.space
    out = {"seeds": v.seeds, "start_factor": v.start_factor, "wall_s": v.wall_s}
    for name, rep in (("designed", res.designed), ("baseline", res.baseline)):
        out[name] = {"converged": v.converged[name], "parameters": {
            p: {"scatter": float(s), "predicted_std_error": float(se), "ratio": float(s / se), "unit": u,
                "mean_error": float(np.mean(v.estimates[name][:, j]) - sp.nominal[j])}
            for j, (p, u, s, se) in enumerate(zip(sp.paths, sp.units, v.scatter[name], rep.std_errors))}}
    return out
