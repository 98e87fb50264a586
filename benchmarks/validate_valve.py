"""Validate ``fcsjax fit-valve`` on real bench measurements of one servovalve.

    python benchmarks/validate_valve.py /path/to/servovalve-static --out DIR

The folder holds the four static curves (``flow_gain.csv``, ``pressure_gain.csv``,
``internal_leakage.csv``, ``flow_vs_pressure_drop.csv``) and a README with the test conditions, used
here as the README states them: supply 2980 psi, return about 0, rated current 25 mA, flow-gain test at
1000 psi valve pressure drop, bench tare 0.64 L/min on the leakage curve. The data are read from the
folder (never copied); the fit runs through the command line itself and the figures, parameters and
residuals of ``DIR/valve_fit.json`` are printed.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

FILES = dict(flow_gain="flow_gain.csv", pressure_gain="pressure_gain.csv", leakage="internal_leakage.csv",
             flow_vs_dp="flow_vs_pressure_drop.csv")
CONDITIONS = ["--supply-psi", "2980", "--flow-gain-dp-psi", "1000", "--rated-current-ma", "25",
              "--tare-leakage-lpm", "0.64"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", help="folder of the four static-test CSVs (servovalve-static)")
    ap.add_argument("--out", required=True, help="output folder of the fit")
    args = ap.parse_args(argv)
    folder = Path(args.folder)
    argv = ["fit-valve"]
    for opt, name in FILES.items():
        argv += [f"--{opt.replace('_', '-')}", str(folder / name)]
    argv += CONDITIONS + ["--out", args.out]

    from fcsjax.cli import main as cli_main

    t0 = time.perf_counter()
    rc = cli_main(argv)
    wall = time.perf_counter() - t0
    if rc != 0:
        return rc
    r = json.loads((Path(args.out) / "valve_fit.json").read_text())
    print(f"\nvalidation on {folder} ({r['n_points']} points, {wall:.1f} s wall including compiling; "
          f"fit {r['wall_s']:.1f} s)")
    se = r["figure_std_errors"]
    for k, unit in (("flow_gain_lpm_per_ma", "L/min/mA"), ("rated_flow_lpm", "L/min"), ("null_leakage_lpm", "L/min"),
                    ("pressure_gain_bar_per_ma", "bar/mA")):
        if r[k] is None:  # a figure its curves do not determine
            print(f"  {k:26s} not determined: {r.get('not_determined', {}).get(k, '')}")
            continue
        print(f"  {k:26s} {r[k]:10.4g} +- {se[k] if se[k] is not None else float('nan'):.2g} {unit}")
    ma = lambda v: "not determined" if v is None else f"{v:.4g} mA"  # noqa: E731
    print(f"  null current {ma(r['null_current_ma'])} (data: {ma(r['null_current_measured_ma'])}); "
          f"polarity {r['polarity']}")
    for k, h in r["hysteresis"].items():
        print(f"  hysteresis {k}: measured {h['measured_ma']:.3g} mA, fitted {h['fitted_ma']:.3g} mA")
    for n, p in r["parameters"].items():
        print(f"  {n:28s} {p['estimate']:.5g} +- {p['std_error']:.2g} {p['unit']}")
    for n, p in r["fixed_parameters"].items():
        print(f"  fixed {n:22s} {p['value']:.5g} {p['unit']}")
    for k, v in r["rms"].items():
        print(f"  rms {k:24s} {v:.4g} {r['rms_units'][k]}")
    for line in r["identifiability"]:
        print(f"  identifiability: {line}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
