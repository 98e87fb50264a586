"""``fcsjax design-test SPACE.toml --out DIR [--verify N]``: the bench test that pins the fitted
parameters down (:mod:`identification.design`).

Reads the design-space file (all errors before any compile), designs the input (a multisine, a step
sequence or their sum) that maximises the chosen criterion of the fit's Fisher information within
the current, stroke and pressure limits, evaluates it and the file's own (baseline) test through the
solver as ``fcsjax fit`` would see their records, and writes ``DIR/design.json``,
``DIR/scenario.toml`` (the designed test, for ``fcsjax simulate`` and the bench) and the figures,
all together. ``--verify N`` then fits N noisy records of each test and reports the scatter of the
estimates beside the prediction.

Ctrl-C (or SIGTERM) stops it with status 130, compile included: before the small-signal search has
ended nothing is written; after it, the best design so far (``DIR/design.json`` with status
``interrupted`` and the stage it came from, and ``DIR/scenario.toml``, neither checked against the
limits through the solver); during ``--verify``, the finished design with status
``verification_interrupted``.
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
        "design-test", parents=[common], help="design the bench test that identifies the parameters best",
        description="Design a bench test (a multisine, a step sequence or both) for the single-actuator rig that "
                    "maximises a criterion (D, A, E or MV) of the fit's Fisher information at the nominal parameters, "
                    "within the current, stroke and chamber-pressure limits of the design-space file; compare it "
                    "with the file's own test and write DIR/design.json, DIR/scenario.toml and "
                    "DIR/{input,record,information}.png.",
        epilog=CACHE_EPILOG,
    )
    p.add_argument("space", metavar="SPACE.toml", help="design-space file")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created; files in it replaced)")
    p.add_argument("--verify", type=int, default=0, metavar="N",
                   help="also fit N noisy records of each test and report the estimates' scatter (default 0: none)")
    p.set_defaults(func=run)


def run(args) -> int:
    from identification import design

    out = check_output_folder(args.out)
    if args.verify < 0 or args.verify == 1:
        raise design.DesignError(f"--verify {args.verify}: give 0 (no verification) or at least 2 records")
    space = design.load_space(args.space)  # every input error before any compile
    family = []
    if space.frequencies.size:
        family.append(f"{len(space.frequencies)} tones {space.frequencies[0]:g}-{space.frequencies[-1]:g} Hz")
    if space.step_times.size:
        family.append(f"{len(space.step_times)} levels from {space.step_times[0]:g} s")
    print(f"{PROG}: design-test: {space.source}: {space.criterion}-optimal test for {', '.join(space.paths)}; "
          f"{' and '.join(family)}, current within {space.limits.current * 1e3:g} mA", flush=True)
    enable_compilation_cache()

    def say(msg):
        print(f"{PROG}: design-test: {msg}", flush=True)

    stop, state, done = threading.Event(), design.DesignState(), {}

    def job():
        try:
            done["design"] = design.design_test(space, progress=say, stop=stop, state=state)
        except design.DesignStopped:
            raise KeyboardInterrupt from None
        ver = design.verify(done["design"], args.verify, progress=say, stop=stop) if args.verify else None
        if stop.is_set():
            raise KeyboardInterrupt
        return done["design"], ver

    with cacheable_error_checks():
        try:
            res, ver = in_worker(job, stop)
        except KeyboardInterrupt:
            return _interrupted(out, space, state, done.get("design"))
    for j, p in enumerate(space.paths):
        d, b = res.designed.relative_std_errors[j], res.baseline.relative_std_errors[j]
        say(f"{p}: predicted std error {100 * d:.3g} % designed, {100 * b:.3g} % baseline ({d / b:.2f}x)")
    for k, v in res.designed.limits.items():
        say(f"limit {k}: {v['value']:.6g} {v['unit']} against {v['limit']:.6g} {v['unit']} (margin {v['margin']:.4g})")
    if ver is not None:
        for name, rep in (("designed", res.designed), ("baseline", res.baseline)):
            for j, p in enumerate(space.paths):
                s, se = ver.scatter[name][j], rep.std_errors[j]
                say(f"verified, {name}: {p}: scatter {s:.4g} over {ver.seeds} records against predicted {se:.4g} "
                    f"({s / se:.2f}x); {ver.converged[name]}/{ver.seeds} fits converged")
    names = design.write_design_outputs(out, res, ver)
    say(f"{res.wall_s:.1f} s")
    print(f"{PROG}: wrote {out}/{', '.join(names)}")
    return 0


def _interrupted(out, space, state, res) -> int:
    """Ctrl-C: the best design so far written (where the first stage has ended), exit 130 without
    waiting for a solve in flight."""
    from identification import design

    if res is not None:
        print(f"{PROG}: design-test: interrupted during the verification: writing the design", file=sys.stderr,
              flush=True)
        names = design.write_design_outputs(out, res, None, verification_interrupted=True)
    elif state.best is not None:
        stage, value = state.best[0], state.best[5]
        print(f"{PROG}: design-test: interrupted: writing the best design so far, from the {stage} (criterion "
              f"{value:.6g}; not checked against the limits through the solver)", file=sys.stderr, flush=True)
        names = design.write_interrupted_outputs(out, space, state)
    else:
        names = []
        print(f"{PROG}: design-test: interrupted before the small-signal search ended; nothing written",
              file=sys.stderr)
    if names:
        print(f"{PROG}: design-test: wrote {out}/{', '.join(names)}", file=sys.stderr)
    print(f"{PROG}: interrupted", file=sys.stderr)
    return exit_now(130) if in_worker.abandoned else 130

