"""``fcsjax montecarlo [TOLERANCES.toml] --n N --scenario NAME --out DIR``: the Monte Carlo of actuator
tolerances (:mod:`fcsjax.montecarlo`): draws, runs and resumable chunks, then ``DIR/summary.json``,
``DIR/samples.csv`` and the plots."""

from __future__ import annotations

import sys

from fcsjax.files.cache import cacheable_error_checks, enable_compilation_cache
from fcsjax.files.output import check_output_folder
from fcsjax.montecarlo import (DEFAULT_CHUNK, DEFAULT_TOLERANCES_TOML, SCENARIOS, MonteCarloError, load_tolerances,
                               run_montecarlo, write_results)


def add_parser(sub, common) -> None:
    """Register ``montecarlo`` on the ``fcsjax`` sub-command parser ``sub``."""
    p = sub.add_parser(
        "montecarlo", parents=[common], help="Monte Carlo of actuator tolerances: force-fight load statistics",
        description="Draw N parameter sets from a tolerance file (default: the built-in set), run a closed-loop "
                    "scenario on each (vmapped, sharded over the JAX devices, in chunks written as they finish so "
                    "that an interrupted run resumes) and write DIR/summary.json, DIR/samples.csv and plots.",
    )
    p.add_argument("tolerances", nargs="?", metavar="TOLERANCES.toml", help="tolerance file (default: built-in)")
    p.add_argument("--n", type=int, default=None, metavar="N", help="number of samples")
    p.add_argument("--scenario", default="step", choices=SCENARIOS, help="scenario per sample (default: step)")
    p.add_argument("--out", metavar="DIR", help="output folder (chunks in DIR/chunks; resumed if present)")
    p.add_argument("--chunk-size", type=int, default=None, metavar="K",
                   help=f"samples per chunk, a multiple of the device count (default {DEFAULT_CHUNK} per device)")
    p.add_argument("--no-gradients", action="store_true", help="skip the gradient sensitivities")
    p.add_argument("--restart", action="store_true", help="discard chunks of an earlier, different run in DIR")
    p.add_argument("--print-default", action="store_true", help="print the built-in tolerance file and exit")
    p.set_defaults(func=run)


def run(args) -> int:
    """``fcsjax montecarlo``: returns the exit status (errors raise ValueError / OSError / RuntimeError)."""
    if args.print_default:
        sys.stdout.write(DEFAULT_TOLERANCES_TOML)
        return 0
    if args.n is None or args.out is None:
        raise MonteCarloError("montecarlo: --n and --out are required")
    if args.n < 1:
        raise MonteCarloError(f"--n {args.n}: at least one sample")
    out = check_output_folder(args.out)
    spec = load_tolerances(args.tolerances)
    spec.scenario(args.scenario)
    enable_compilation_cache()
    import jax

    print(f"fcsjax: montecarlo: {spec.source}: {len(spec.variables)} variables, {args.n} samples "
          f"({spec.method}, seed {spec.seed}), scenario {args.scenario}, {len(jax.devices())} device(s)", flush=True)
    # The runtime checks traced as NaN-returning conds (a tripped one flags its sample as non-finite
    # instead of raising), so that the programs go to the compilation cache: a resumed or repeated run
    # of the same structure starts at once instead of compiling again.
    with cacheable_error_checks():
        res = run_montecarlo(spec, args.n, args.scenario, out, chunk_size=args.chunk_size,
                             gradients=not args.no_gradients, restart=args.restart)
    if jax.process_index() == 0:
        names = write_results(res, out)
    else:  # pragma: no cover
        names = []
    s = res["summary"]
    pk, rms = s["force_fight_peak_N"], s["force_fight_rms_N"]

    def kn(x):
        return "n/a" if x is None else f"{x / 1e3:.2f}"

    print(f"fcsjax: montecarlo: force fight peak p50 {kn(pk['p50'])} kN, p99 {kn(pk['p99'])} kN, max {kn(pk['max'])} "
          f"kN; RMS p50 {kn(rms['p50'])} kN; {s['failed']} of {s['n']} failed; {s['wall_s']:.1f} s")
    if s["sensitivity"]:
        top = ", ".join(f"{r['path']} {100 * r['share']:.0f} %" for r in s["sensitivity"][:3])
        print(f"fcsjax: montecarlo: drivers: {top}")
    print(f"fcsjax: wrote {out}/{', '.join(names)}")
    return 0
