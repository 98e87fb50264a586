"""The paper's acceptance figures with the bench physics, and which bench block moves which figure.

    python benchmarks/bench_physics.py [--quick] [--json PATH]

Runs :func:`fcsjax.paper.job.compute` (what ``fcsjax paper`` computes) on the paper's model, on the
bench model (``fcsjax paper --physics bench``: :func:`fcsjax.paper.job.bench_model`) and on the paper's
model with each bench block alone, and prints every acceptance figure of each against the paper's
published value and its tolerance, marking those outside it. ``--quick`` as ``fcsjax paper --quick``.
"""

from __future__ import annotations

import argparse
import json
import time


def variants():
    """(name, params, loop) of each model compared: the paper's, each bench block alone, all of them."""
    from fcsjax.paper import job
    from fcsjax.physics.params import Params, replace
    from fcsjax.physics.system import ActiveActive
    from fcsjax.solve.closed_loop import ClosedLoop, HeldPlant

    def loop(**options):
        return ClosedLoop(held=HeldPlant(ActiveActive(**options)))

    laminar = Params()
    for k in (1, 2):
        laminar = replace(laminar, f"actuator_{k}.cylinder.laminar_leak", 1.0)
    yield "paper", Params(), ClosedLoop()
    yield "accumulator", Params(), loop(accumulator=True)
    yield "blended line friction", Params(), loop(line_friction="blended")
    yield "local line modulus", Params(), loop(line_modulus="local")
    yield "cavity volumes", Params(), loop(line_cavity="volume")
    yield "laminar piston leak", laminar, ClosedLoop()
    yield ("bench (all)",) + job.bench_model(Params())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="as fcsjax paper --quick")
    ap.add_argument("--json", metavar="PATH", help="write every variant's checks here")
    args = ap.parse_args()

    from fcsjax.paper import job

    table = {}
    for name, params, loop in variants():
        t0 = time.perf_counter()
        res = job.compute(params, quick=args.quick, progress=lambda m: None, loop=loop)
        table[name] = {c["figure"]: c for c in res["checks"]}
        outside = [f for f, c in table[name].items() if not c["ok"]]
        print(f"{name}: {len(table[name]) - len(outside)} of {len(table[name])} within tolerance "
              f"({time.perf_counter() - t0:.0f} s){': outside ' + ', '.join(outside) if outside else ''}", flush=True)
    names = list(table)
    print("\nfigure | paper's value | tolerance | " + " | ".join(names))
    for fig, ref in table["paper"].items():
        cells = [f"{table[n][fig]['model']:.4g}{'' if table[n][fig]['ok'] else ' (outside)'}" for n in names]
        if len({c for c in cells}) > 1 or any("outside" in c for c in cells):
            print(f"{fig} | {ref['paper']:.4g} | {ref['tolerance']:g} {ref['unit']} | " + " | ".join(cells))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(table, f, indent=1, default=float)


if __name__ == "__main__":
    main()
