"""``fcsjax simulate [SCENARIO.toml] --csv OUT.csv [--plot OUT.png]``: run a scenario
(:mod:`fcsjax.scenario`; without a file the built-in open-loop one), write its outputs in the bench
schema (:mod:`fcsjax.files.records`) and print a short summary. Both files appear together, after the
simulation succeeded, or neither does. Ctrl-C (or SIGTERM), compile included, ends it with status 130
and nothing written (the simulation runs in a worker thread, :func:`fcsjax.cli.common.in_worker`)."""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path

import numpy as np

from fcsjax.cli.common import PROG, SimulationError, exit_now, in_worker
from fcsjax.files import records
from fcsjax.files.cache import cacheable_error_checks, enable_compilation_cache
from fcsjax.files.output import check_output_file
from fcsjax.scenario import LOOPS, RIG_TREES, default_scenario, load_scenario

CACHE_EPILOG = "Compiled code is cached in $FCSJAX_CACHE_DIR (default ~/.cache/fcsjax/jax; empty: off)."


def add_parser(sub, common) -> None:
    p = sub.add_parser(
        "simulate", parents=[common], help="simulate a scenario and write its outputs",
        description="Simulate a scenario (TOML; without one, the built-in open-loop scenario) and write the "
                    "outputs as a bench-schema CSV and optionally a PNG overview.",
        epilog=CACHE_EPILOG,
    )
    p.add_argument("scenario", nargs="?", metavar="SCENARIO.toml", help="scenario file (default: built-in)")
    p.add_argument("--csv", required=True, metavar="OUT.csv", help="write the outputs here")
    p.add_argument("--plot", metavar="OUT.png", help="also write an overview plot (PNG) here")
    p.set_defaults(func=run)


def _simulated(sc):
    import jax

    tr = sc.simulate()
    jax.block_until_ready(tr.outputs)
    return tr


def _fmt_time(t: float) -> str:
    return f"{t * 1e3:g} ms" if t < 1.0 else f"{t:g} s"


def run(args) -> int:
    outs = [p for p in (args.csv, args.plot) if p is not None]
    for p in outs:
        check_output_file(p)
    if args.csv is not None and args.plot is not None and Path(args.csv).resolve() == Path(args.plot).resolve():
        raise OSError(f"--csv and --plot name the same file {args.csv}")
    sc = load_scenario(args.scenario) if args.scenario is not None else default_scenario()


    enable_compilation_cache()
    print(f"{PROG}: simulating {sc.source} ({sc.rig}, {_fmt_time(sc.duration)}; a first run compiles)", flush=True)
    t0 = time.perf_counter()
    with cacheable_error_checks():
        try:  # in a worker thread, so that Ctrl-C is seen while XLA compiles or solves
            tr = in_worker(lambda: _simulated(sc), threading.Event())
        except KeyboardInterrupt:
            print(f"{PROG}: simulate: interrupted; nothing written", file=sys.stderr)
            print(f"{PROG}: interrupted", file=sys.stderr)
            return exit_now(130) if in_worker.abandoned else 130
    wall = time.perf_counter() - t0

    steps = int(np.max(np.asarray(tr.num_steps)))
    if not bool(np.all(np.asarray(tr.ok))):
        msg = " ".join(tr.message.split())
        raise SimulationError(f"the solver failed after {steps} steps: {msg} "
                              "(the scenario's [solver] table sets max_steps, rtol, atol, dtmax)")
    ts = np.asarray(tr.ts)
    outputs = {k: np.asarray(v) for k, v in tr.outputs.items()}
    for name, v in outputs.items():
        bad = ~np.isfinite(v)
        if bad.any():
            raise SimulationError(f"the simulation produced a non-finite {name} at t = {ts[np.argmax(bad)]:g} s")
    written = sc.noise.apply(outputs)  # the sensors' view; the summary below is of the motion itself

    dt = float(ts[1] - ts[0]) if ts.size > 1 else 0.0
    start = "closed-loop trim" if sc.rig in LOOPS else "initial equilibrium"
    eq = "converged" if bool(np.asarray(tr.equilibrium_ok)) else "NOT converged (started from the initial guess)"
    print(f"{PROG}: {sc.source}: {sc.rig}, {_fmt_time(sc.duration)}, {ts.size} samples every {_fmt_time(dt)}")
    print(f"{PROG}: {steps} solver steps in {wall:.2f} s wall time (with any compiling); {start} {eq}")
    if sc.rig not in RIG_TREES:
        name, what = "force_fight", "force fight"
    else:
        name, what = "force_1", "lug force"
    k = int(np.argmax(np.abs(outputs[name])))
    print(f"{PROG}: peak {what} {abs(outputs[name][k]):.1f} N at t = {ts[k]:g} s")

    if sc.noise.channels:
        print(f"{PROG}: measurement noise (seed {sc.noise.seed}) on {', '.join(sorted(sc.noise.channels))}")
    title = sc.description or sc.source
    records.write_outputs(ts, written, csv=args.csv, png=args.plot, title=f"{sc.rig}: {title}")
    print(f"{PROG}: wrote {', '.join(outs)}")
    return 0
