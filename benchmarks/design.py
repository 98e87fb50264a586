"""Benchmark of ``fcsjax design-test``: the shipped example's design, against the inputs an
identification engineer would pick without it.

``design_section(verify=0, warm=False)`` designs the test of ``identification/example/design_space.toml``
once, ``design_cold_s`` (compiles included: the baseline's Jacobian, the small-signal bases, the
refinement's nested forward pass, the designed record's Jacobian); with ``warm`` a second time in the
same process, ``design_s`` (the solver's programs are reused, the design's own jitted closures over
the space compile again). It reports each parameter's predicted standard error for the designed and
the baseline test and their ratio (``design_se_ratio_*``), and the same ratio for two classical
inputs at the same current limit, evaluated alike: a random binary sequence switching every 10 ms
between plus and minus the limit (``design_se_ratio_prbs_*``, seed 0) and a Schroeder-phased
multisine over the design's band, as many tones as its candidates, scaled to the limit
(``design_se_ratio_schroeder_*``), with ``*_limits_kept`` saying whether each kept the stroke and
pressure limits. With ``verify`` > 0 it also fits that many noisy records of each test and reports
the scatter of the estimates against the prediction (``design_verify_*``). Run alone:
``python benchmarks/design.py [--verify N] [--warm] [--json PATH]``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

SPACE = Path(__file__).resolve().parents[1] / "identification" / "example" / "design_space.toml"


def classical_inputs(space) -> dict:
    """The inputs an engineer would pick without a design, at the space's current limit."""
    import jax.numpy as jnp

    from fcsjax.physics.signals import Multisine, Sequence

    current, start, end = space.limits.current, space.start, float(space.scenario.ts[-1])
    times = start + 0.01 * np.arange(int(round((end - start) / 0.01)))  # the last level held to the end
    prbs = Sequence(times, current * np.random.default_rng(0).choice([-1.0, 1.0], times.size))
    band = space.frequencies if space.frequencies.size else np.array([1.0, 0.4 / float(space.scenario.ts[1])])
    unit = Multisine(amplitude=1.0, f0=float(band[0]), f1=float(band[-1]), components=max(int(band.size), 2),
                     start=start)
    grid = jnp.arange(start, end, float(space.scenario.ts[1] - space.scenario.ts[0]) / 16)
    peak = float(jnp.max(jnp.abs(jax.vmap(unit)(grid))))
    schroeder = Multisine(amplitude=current / peak, f0=unit.f0, f1=unit.f1, components=unit.components, start=start)
    return {"prbs": prbs, "schroeder": schroeder}


def _ratios(out: dict, prefix: str, space, rep, baseline) -> None:
    for j, p in enumerate(space.paths):
        out[f"{prefix}_{p.rsplit('.', 1)[-1]}"] = float(rep.std_errors[j] / baseline.std_errors[j])


def design_section(verify: int = 0, space_path: Path = SPACE, warm: bool = False, progress=None) -> dict:
    from identification import design

    say = progress or (lambda msg: None)
    space = design.load_space(space_path)
    t0 = time.perf_counter()
    res = design.design_test(space)
    out = {"design_cold_s": time.perf_counter() - t0}
    say(f"designed in {out['design_cold_s']:.1f} s: ratios "
        + ", ".join(f"{d / b:.3f}" for d, b in zip(res.designed.std_errors, res.baseline.std_errors)))
    if warm:
        t0 = time.perf_counter()
        res = design.design_test(space)
        out["design_s"] = time.perf_counter() - t0
    out.update({"design_tones": int(res.frequencies.size), "design_levels": int(res.levels.size),
                "design_input_type": space.input_type, "design_criterion": space.criterion,
                "design_relative_to": space.relative_to})
    for j, p in enumerate(space.paths):
        name = p.rsplit(".", 1)[-1]
        out[f"design_se_designed_{name}"] = float(res.designed.relative_std_errors[j])
        out[f"design_se_baseline_{name}"] = float(res.baseline.relative_std_errors[j])
    _ratios(out, "design_se_ratio", space, res.designed, res.baseline)
    out["design_limits_kept"] = all(v["margin"] >= 0 for v in res.designed.limits.values())
    for name, signal in classical_inputs(space).items():
        try:
            rep = design.evaluate(space, space.inputs(signal), res.sigma)
        except RuntimeError as e:  # the solver failed on that record: say so, keep the rest
            out[f"design_{name}_failed"] = str(e)
            say(f"{name}: {e}")
            continue
        _ratios(out, f"design_se_ratio_{name}", space, rep, res.baseline)
        out[f"design_{name}_limits_kept"] = all(v["margin"] >= 0 for v in rep.limits.values())
        say(f"{name}: ratios " + ", ".join(f"{d / b:.3f}" for d, b in zip(rep.std_errors, res.baseline.std_errors)))
    if verify:
        t0 = time.perf_counter()
        v = design.verify(res, verify, progress=print)
        out["design_verify_s"] = time.perf_counter() - t0
        out["design_verify_seeds"] = verify
        for name, rep in (("designed", res.designed), ("baseline", res.baseline)):
            out[f"design_verify_{name}_converged"] = v.converged[name]
            for j, p in enumerate(space.paths):
                short = p.rsplit(".", 1)[-1]
                ratio = float(v.scatter[name][j] / rep.std_errors[j])
                out[f"design_verify_{name}_scatter_over_predicted_{short}"] = ratio
                out[f"design_verify_{name}_scatter_rel_{short}"] = float(v.scatter[name][j] / space.nominal[j])
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--verify", type=int, default=0, help="also fit N noisy records of each test")
    ap.add_argument("--json", help="write the figures to this JSON file")
    ap.add_argument("--space", default=str(SPACE), help="design-space file (default: the shipped example)")
    ap.add_argument("--warm", action="store_true", help="design a second time in the same process (design_s)")
    args = ap.parse_args()
    res = design_section(args.verify, Path(args.space), args.warm, progress=lambda msg: print(msg, flush=True))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2) + "\n")
    print(json.dumps(res, indent=1))
