"""Benchmark of ``fcsjax design-test``: the shipped example's design, cold and warm.

``design_section(verify=0)`` designs the test of ``identification/example/design_space.toml`` twice in
one process: ``design_cold_s`` (compiles included: the baseline's Jacobian, the small-signal basis,
the refinement's nested forward pass, the designed record's Jacobian) and ``design_s`` (a second
design in the same process: the solver's programs are reused, but the small-signal basis, its search
and the refinement are jitted closures over the space and compile again), and reports each
parameter's predicted standard error for the designed and the
baseline test and their ratio (``design_se_ratio_*``). With ``verify`` > 0 it also fits that many
noisy records of each test and reports the scatter of the estimates against the prediction
(``design_verify_*``). Run alone: ``python benchmarks/design.py [--verify N] [--json PATH]``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

SPACE = Path(__file__).resolve().parents[1] / "identification" / "example" / "design_space.toml"


def design_section(verify: int = 0, space_path: Path = SPACE) -> dict:
    from identification import design

    space = design.load_space(space_path)
    t0 = time.perf_counter()
    design.design_test(space)
    cold = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = design.design_test(space)
    warm = time.perf_counter() - t0
    out = {"design_cold_s": cold, "design_s": warm, "design_tones": int(res.frequencies.size),
           "design_criterion": space.criterion, "design_relative_to": space.relative_to}
    for j, p in enumerate(space.paths):
        name = p.rsplit(".", 1)[-1]
        out[f"design_se_designed_{name}"] = float(res.designed.relative_std_errors[j])
        out[f"design_se_baseline_{name}"] = float(res.baseline.relative_std_errors[j])
        out[f"design_se_ratio_{name}"] = float(res.designed.std_errors[j] / res.baseline.std_errors[j])
    out["design_limits_kept"] = all(v["margin"] >= 0 for v in res.designed.limits.values())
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
    args = ap.parse_args()
    res = design_section(args.verify, Path(args.space))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2) + "\n")
    print(json.dumps(res, indent=1))
