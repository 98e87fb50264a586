"""``fcsjax track TRACK.toml --out DIR``: one unit's in-service records tracked against its prior
(:mod:`identification.track`).

Reads the track file, its prior and every record (all errors before any compile), estimates each
tracked parameter after each record (an iterated extended Kalman filter on the parameters, each
record's likelihood from the model's residuals and exact sensitivities), prints a line per record and
per alarm, and writes ``DIR/track.json`` and ``DIR/track.png`` together. Ctrl-C (or SIGTERM) stops it
with status 130 and writes nothing.
"""

from __future__ import annotations

import sys
import threading

from fcsjax.cli.common import PROG, exit_now, in_worker
from fcsjax.cli.simulate import CACHE_EPILOG
from fcsjax.files.cache import cacheable_error_checks, enable_compilation_cache
from fcsjax.files.output import check_output_folder


def add_parser(sub, common) -> None:
    p = sub.add_parser(
        "track", parents=[common], help="track a unit's parameters along its in-service records",
        description="Estimate the tracked parameters of one unit after each of its in-service records (closed-loop "
                    "bench-schema CSVs in flight order) from a prior (a fleet's fleet.json or a unit's fit.json), "
                    "raise an alarm where one leaves its prior's band or passes a stated limit, and write "
                    "DIR/track.json and DIR/track.png.",
        epilog=CACHE_EPILOG,
    )
    p.add_argument("track", metavar="TRACK.toml", help="track file")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created; files in it replaced)")
    p.set_defaults(func=run)


def run(args) -> int:
    from identification import track as tracking

    out = check_output_folder(args.out)
    t = tracking.load_track(args.track)  # every input error before any compile
    names = ", ".join(f"{p.path} ({p.drift.kind})" for p in t.parameters)
    print(f"{PROG}: track: {t.source}: {len(t.records)} records, tracking {names}; prior {t.prior or 'its own'}; "
          f"false alarms {t.false_alarm:g} per record and parameter", flush=True)
    enable_compilation_cache()

    def progress(k, row):
        parts = []
        for j, p in enumerate(t.parameters):
            x, se = tracking.si_estimate(p, row["mean"][j], row["std_errors"][j])
            unit = "" if p.unit == "1" else f" {p.unit}"
            part = f"{p.path.rsplit('.', 1)[-1]} {x:.4g} +- {se:.2g}{unit}"
            if j in row["trends"]:
                r, r_se = row["trends"][j]
                part += (f" (trend {100 * r:+.2g} +- {100 * r_se:.2g} % a flight" if p.distribution == "lognormal"
                         else f" (trend {r:+.3g} +- {r_se:.2g}{unit} a flight")
                at = row["crossings"].get(j)
                part += f", its limit expected at flight {at:.0f})" if at is not None else ")"
            parts.append(part)
        print(f"{PROG}: track: flight {row['flight']:g}: {'; '.join(parts)}; innovation {row['nis']:.0f} on "
              f"{row['dof']} residuals", flush=True)
        if not row["converged"]:
            print(f"{PROG}: track: flight {row['flight']:g}: the update stopped on its budget of {row['iterations']} "
                  "Gauss-Newton iterations, not at the record's maximum", flush=True)
        for a in row["alarms"]:
            print(f"{PROG}: track: ALARM flight {a['flight']:g}: {a['parameter']} {a['kind'].replace('_', ' ')}: "
                  f"{a['value']:.4g}, statistic {a['statistic']:.2f} > {a['threshold']:.2f}", flush=True)

    stop = threading.Event()
    with cacheable_error_checks():
        try:
            res = in_worker(lambda: tracking.run_track(t, progress=progress, stop=stop), stop)
        except KeyboardInterrupt:
            print(f"{PROG}: track: interrupted; nothing written", file=sys.stderr)
            print(f"{PROG}: interrupted", file=sys.stderr)
            return exit_now(130) if in_worker.abandoned else 130
    names = tracking.write_track_outputs(out, res)
    n = len(t.records)
    print(f"{PROG}: track: {len(res.alarms)} alarm(s) over {n} records (a unit that has not drifted raises at "
          f"least one false alarm of a test on a parameter with probability at most {1 - (1 - t.false_alarm) ** n:.2g}); "
          f"{res.wall_s:.1f} s")
    print(f"{PROG}: wrote {out}/{', '.join(names)}")
    return 0
