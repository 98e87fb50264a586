"""The README's headline figures, re-measured: each shipped command run cold as a user runs it (a fresh
process, no persistent compilation cache), and the figures the README quotes computed from what it
wrote. Prints one markdown row per figure, for the dated table in docs/benchmarks.md.

    python benchmarks/headlines.py [--only fit,fleet,design,allocation] [--design-json PATH] [--json PATH]

- ``fit``: ``fcsjax fit identification/example/experiment.toml``: wall time, iterations, status, the
  largest error of an estimate against the truth, whether the global step ran.
- ``fleet``: ``fcsjax fit-fleet identification/example_fleet/fleet.toml``: wall time, every unit's
  status, and per parameter the rms error of the units' estimates against their true values, alone
  and shrunk to the fleet.
- ``design``: ``fcsjax design-test identification/example/design_space.toml`` (about 30 minutes on 2
  cores): the designed test's predicted standard errors over the baseline's; ``--design-json`` reads
  them from a design.json that command wrote instead of running it.
- ``allocation``: the README's ``fcsjax allocate`` line: the allocated cost against one common
  factor's, the predicted and verified percentile.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "identification" / "example"
FLEET = ROOT / "identification" / "example_fleet"
ALLOCATE = ["allocate", "--limit", "force_fight_peak_N p99 <= 15 kN", "--n", "500", "--verify", "1000",
            "--margin", "5"]
SECTIONS = ("fit", "fleet", "design", "allocation")


def run_cold(args: list[str], out: Path) -> float:
    """``fcsjax ARGS --out OUT`` in a fresh process without the persistent compilation cache; its wall
    time (s). Raises with the command's last lines where it fails."""
    env = dict(os.environ, FCSJAX_CACHE_DIR="")
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "fcsjax", *args, "--out", str(out)], cwd=ROOT, env=env,
                       capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise RuntimeError(f"fcsjax {' '.join(args)}: exit {p.returncode}: {p.stderr.strip()[-500:]}")
    return wall


def fit_section(tmp: Path) -> dict:
    from fcsjax.physics.params import get
    from fcsjax.scenario import load_scenario

    wall = run_cold(["fit", str(EXAMPLE / "experiment.toml")], tmp / "fit")
    doc = json.loads((tmp / "fit" / "fit.json").read_text())
    truth = load_scenario(EXAMPLE / "step_3000psi.toml").params
    err = max(abs(e["estimate"] / float(get(truth, p)) - 1) for p, e in doc["parameters"].items())
    return dict(fit_cold_s=wall, fit_iterations=doc["iterations"], fit_status=doc["status"],
                fit_worst_error=err, fit_global_step=doc["global_search"] is not None)


def fleet_section(tmp: Path) -> dict:
    wall = run_cold(["fit-fleet", str(FLEET / "fleet.toml")], tmp / "fleet")
    doc = json.loads((tmp / "fleet" / "fleet.json").read_text())
    truth = json.loads((FLEET / "truth.json").read_text())
    out = dict(fleet_cold_s=wall, fleet_used=doc["n_used"], fleet_units=doc["n_units"],
               fleet_statuses=sorted({u["status"] for u in doc["units"].values()}))
    for path in truth["population"]:
        short = path.rsplit(".", 1)[1]
        for key, name in (("estimate", "alone"), ("shrunk", "shrunk")):
            e = [u["parameters"][path][key] / truth["units"][s][path] - 1 for s, u in doc["units"].items()]
            out[f"fleet_rms_{name}_{short}"] = float(np.sqrt(np.mean(np.square(e))))
    return out


def design_section(tmp: Path, design_json: str | None) -> dict:
    out = {}
    if design_json is None:
        out["design_cold_s"] = run_cold(["design-test", str(EXAMPLE / "design_space.toml")], tmp / "design")
        design_json = tmp / "design" / "design.json"
    doc = json.loads(Path(design_json).read_text())
    for path, ratio in doc["std_error_ratio"].items():
        out[f"design_ratio_{path.rsplit('.', 1)[1]}"] = ratio
    return out


def allocation_section(tmp: Path) -> dict:
    wall = run_cold(ALLOCATE, tmp / "allocation")
    doc = json.loads((tmp / "allocation" / "allocation.json").read_text())
    return dict(allocation_cold_s=wall, allocation_cost=doc["cost_after"],
                allocation_cost_common_factor=doc["cost_common_factor"],
                allocation_predicted=doc["predicted"]["value"], allocation_verified=doc["verified"]["value"],
                allocation_evaluations=doc["optimiser"]["evaluations"])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default=",".join(SECTIONS), help=f"comma-separated sections of {', '.join(SECTIONS)}")
    ap.add_argument("--design-json", default=None, help="a design.json of the shipped space, instead of running it")
    ap.add_argument("--json", default=None, help="also write the figures to this JSON file")
    args = ap.parse_args(argv)
    only = [s.strip() for s in args.only.split(",") if s.strip()]
    unknown = [s for s in only if s not in SECTIONS]
    if unknown:
        ap.error(f"unknown section(s) {', '.join(unknown)}: choose from {', '.join(SECTIONS)}")
    figures = {"date": time.strftime("%Y-%m-%d"), "cores": os.cpu_count()}
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        for section in only:
            got = (design_section(tmp, args.design_json) if section == "design" else
                   globals()[f"{section}_section"](tmp))
            figures.update(got)
            for k, v in got.items():
                print(f"| {k} | {v:.4g} |" if isinstance(v, float) else f"| {k} | {v} |", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
