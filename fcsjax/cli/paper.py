"""``fcsjax paper --out DIR [--quick] [--parameters P.toml]``: the paper's Section 4 reproduced
(:mod:`fcsjax.paper`): steps, margins, frequency responses, the EHSV, the force fight and a failure
case, written as ``DIR/metrics.json``, ``DIR/report.md`` and the figures."""

from __future__ import annotations

import sys
import threading
import time

from fcsjax.cli.common import PROG, exit_now, in_worker
from fcsjax.files.cache import cacheable_error_checks, enable_compilation_cache
from fcsjax.files.output import check_output_folder
from fcsjax.files.parameters import load


def add_parser(sub, common) -> None:
    p = sub.add_parser(
        "paper", parents=[common], help="reproduce the paper's Section 4 (steps, margins, frequency responses)",
        description="Run the closed-loop analyses of the paper on the default parameters (or a parameter file) "
                    "and write DIR/metrics.json, DIR/report.md and the figures.",
    )
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created; files in it replaced)")
    p.add_argument("--quick", action="store_true", help="fewer frequencies and shorter sine records")
    p.add_argument("--parameters", metavar="P.toml", help="parameter file (default: the built-in defaults)")
    p.add_argument("--physics", choices=("paper", "bench"), default="paper",
                   help="the paper's model (default), or the bench model: accumulator supplies, lines across flow "
                        "regimes at their own modulus, collapsing port cavities, laminar piston leaks")
    p.set_defaults(func=run)


def run(args) -> int:
    from fcsjax.paper import job

    out = check_output_folder(args.out)
    params = load(args.parameters) if args.parameters else None

    enable_compilation_cache()
    t0 = time.perf_counter()
    # In a worker thread, so that Ctrl-C (or SIGTERM) is seen at once even inside a compile; the outputs
    # are written together at the end, so an interrupted run leaves none.
    with cacheable_error_checks():
        try:
            results = in_worker(lambda: job.run(out, params=params, quick=args.quick, physics=args.physics,
                                                progress=lambda m: print(f"{PROG}: {m}", flush=True)),
                                threading.Event())
        except KeyboardInterrupt:
            print(f"{PROG}: paper: interrupted; nothing written", file=sys.stderr)
            print(f"{PROG}: interrupted", file=sys.stderr)
            return exit_now(130) if in_worker.abandoned else 130
    m = results["metrics"]
    model = " (the bench model)" if args.physics == "bench" else ""
    print(f"{PROG}: {m['acceptance_passed']} of {m['acceptance_total']} paper figures within tolerance{model}; "
          f"GM {m['gain_margin_db']:.2f} dB, PM {m['phase_margin_deg']:.1f} deg, bandwidth {m['bandwidth_hz']:.2f} Hz")
    for r in results["checks"]:
        if not r["ok"]:
            print(f"{PROG}:   outside: {r['figure']} model {r['model']:.4g} paper {r['paper']:.4g} "
                  f"(tolerance {r['tolerance']:g} {r['unit']})")
    print(f"{PROG}: wrote {out}/metrics.json, report.md and figures in {time.perf_counter() - t0:.0f} s")
    return 0
