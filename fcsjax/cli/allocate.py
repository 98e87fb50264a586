"""``fcsjax allocate [TOLERANCES.toml] --limit "FIGURE pP <= VALUE" --out DIR``: the tolerance widths
that cost least while a percentile of a Monte Carlo figure stays within a limit
(:mod:`fcsjax.montecarlo.allocation`).

Reads the tolerance file (default: the built-in set) and the limit, all errors before any compile;
finds the common-factor baseline and the allocation on ``--n`` reparameterised samples, then verifies
the allocated file (and the common factor) by a fresh Monte Carlo with ``--verify`` samples of another
seed, and writes ``DIR/allocation.json``, ``DIR/allocated.toml`` and ``DIR/allocation.png`` together.
Ctrl-C stops it with status 130 and writes nothing.
"""

from __future__ import annotations

import sys
import threading

from fcsjax.cli.common import PROG, exit_now, in_worker
from fcsjax.cli.simulate import CACHE_EPILOG
from fcsjax.files.cache import cacheable_error_checks, enable_compilation_cache
from fcsjax.files.output import check_output_folder


def add_parser(sub, common) -> None:
    """Register ``allocate`` on the ``fcsjax`` sub-command parser ``sub``."""
    p = sub.add_parser(
        "allocate", parents=[common], help="allocate tolerance widths at least cost within a Monte Carlo limit",
        description="Find the widths of the tolerances (default: the built-in set) that minimise their total cost "
                    "(cost_fixed + cost x file width / width, per tolerance) while a percentile of a closed-loop "
                    "Monte Carlo figure meets LIMIT, by gradients of a smooth quantile through the solver on "
                    "reparameterised samples; verify by a fresh Monte Carlo; write DIR/allocation.json, "
                    "DIR/allocated.toml (for fcsjax montecarlo) and DIR/allocation.png.",
        epilog=CACHE_EPILOG,
    )
    p.add_argument("tolerances", nargs="?", metavar="TOLERANCES.toml", help="tolerance file (default: built-in)")
    p.add_argument("--limit", required=True, metavar="LIMIT",
                   help="'FIGURE pP <= VALUE' (or >=), e.g. 'force_fight_peak_N p99 <= 15 kN'")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created; files in it replaced)")
    p.add_argument("--n", type=int, default=1000, metavar="N", help="samples of the allocation (default 1000)")
    p.add_argument("--scenario", default="step", choices=("step", "sine"), help="scenario per sample (default: step)")
    p.add_argument("--verify", type=int, default=None, metavar="N",
                   help="samples of the fresh-seed verification (default: as --n; 0: none)")
    p.add_argument("--verify-seed", type=int, default=None, metavar="S",
                   help="seed of the verification (default: the file's seed + 1)")
    p.add_argument("--margin", type=float, default=0.0, metavar="PERCENT",
                   help="allocate to PERCENT inside the limit, room for the sampling error of N samples (default 0)")
    p.add_argument("--max-evaluations", type=int, default=40, metavar="K",
                   help="Monte Carlo evaluations the search may take after the common factor (default 40)")
    p.add_argument("--chunk-size", type=int, default=None, metavar="K", help="samples per chunk (as montecarlo)")
    p.set_defaults(func=run)


def run(args) -> int:
    from fcsjax.montecarlo import allocation, load_tolerances

    out = check_output_folder(args.out)
    limit = allocation.parse_limit(args.limit)
    if args.n < 10:
        raise allocation.AllocationError(f"--n {args.n}: at least 10 samples")
    n_verify = args.n if args.verify is None else args.verify
    if n_verify < 0 or 0 < n_verify < 10:
        raise allocation.AllocationError(f"--verify {n_verify}: give 0 (no verification) or at least 10 samples")
    from fcsjax.cli.montecarlo import check_chunk_size, check_sample_count

    check_sample_count(args.n)
    check_sample_count(n_verify, what="--verify")
    check_chunk_size(args.chunk_size)
    if not 0.0 <= args.margin < 50.0:
        raise allocation.AllocationError(f"--margin {args.margin:g}: a percentage in [0, 50)")
    target = allocation.with_margin(limit, args.margin / 100.0)
    if args.max_evaluations < 1:
        raise allocation.AllocationError(f"--max-evaluations {args.max_evaluations}: at least 1")
    spec = load_tolerances(args.tolerances)  # every input error before any compile
    spec.scenario(args.scenario)
    if not any(t.allocate for t in spec.tolerances):
        raise allocation.AllocationError(f"{spec.source}: every tolerance has allocate = false: nothing to allocate")
    seed = spec.seed + 1 if args.verify_seed is None else args.verify_seed
    if seed < 0 or seed == spec.seed:
        raise allocation.AllocationError(f"--verify-seed {seed}: a non-negative seed other than the file's "
                                         f"({spec.seed})")
    free = [t.path for t in spec.tolerances if t.allocate]
    print(f"{PROG}: allocate: {spec.source}: {len(free)} of {len(spec.tolerances)} tolerances allocated for "
          f"{limit.text}" + (f" ({args.margin:g} % margin: to {target.target:.6g} {target.unit})" if args.margin else "")
          + f"; {args.n} samples, scenario {args.scenario}", flush=True)
    enable_compilation_cache()
    stop = threading.Event()

    def job():
        a = allocation.allocate(spec, target, n=args.n, scenario=args.scenario, max_evaluations=args.max_evaluations,
                                chunk_size=args.chunk_size)
        ver = common = None
        if n_verify:
            ver = allocation.verify(spec, a.after.ratios, target, args.scenario, n_verify, seed,
                                    chunk_size=args.chunk_size)
            common = allocation.verify(spec, a.common.ratios, target, args.scenario, n_verify, seed,
                                       chunk_size=args.chunk_size)
        return a, ver, common

    with cacheable_error_checks():
        try:
            a, ver, common = in_worker(job, stop)
        except KeyboardInterrupt:
            print(f"{PROG}: allocate: interrupted; nothing written", file=sys.stderr)
            print(f"{PROG}: interrupted", file=sys.stderr)
            return exit_now(130) if in_worker.abandoned else 130

    def say(msg):
        print(f"{PROG}: allocate: {msg}", flush=True)

    fmt = allocation.format_value
    for i, t in enumerate(spec.tolerances):
        r = a.after.ratios[i]
        say(f"{t.path}: {t.key} {t.width:g} -> {t.width * r:.4g} {t.unit_written} ({r:.3g}x"
            f"{', held' if not t.allocate else ''})")
    say(f"cost {a.before.cost:.4g} -> {a.after.cost:.4g}; one common factor {a.common_factor:.4g} would cost "
        f"{a.common.cost:.4g}")
    say(f"{limit.figure} p{limit.percentile:g}: {fmt(a.before.quantile, limit.unit)} at the file's widths, predicted "
        f"{fmt(a.after.quantile, limit.unit)} allocated ({a.evaluations} Monte Carlo evaluations)")
    for name, v in (("allocated", ver), ("common factor", common)):
        if v is not None:
            lo, hi = v["ci95"]
            say(f"verified, {name} (seed {v['seed']}, {v['n']} samples): {fmt(v['value'], limit.unit)}, 95 % interval "
                f"{fmt(lo, limit.unit)} - {fmt(hi, limit.unit)}; {'meets' if v['meets'] else 'does not meet'} "
                f"{limit.text}")
    names = allocation.write_allocation(out, a, ver, common)
    say(f"{a.wall_s:.1f} s")
    print(f"{PROG}: wrote {out}/{', '.join(names)}")
    return 0
