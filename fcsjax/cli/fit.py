"""``fcsjax fit EXPERIMENT.toml --out DIR``: fit parameters to bench records.

Reads an experiment file (:mod:`identification.experiment`: bench-record CSVs, the fitted parameters
with their bounds, the noise levels), fits the parameters through the simulator
(:func:`identification.fit.fit`, printing the cost of every iteration) and writes ``DIR/fit.json``,
``DIR/fitted_parameters.toml`` and the plots (:mod:`identification.report`), all moved in together.

Ctrl-C stops it at once: the fit runs in a worker thread, so that the key is seen even while XLA
compiles or solves; the best parameters reached so far are written (``fit.json`` says
``interrupted``) and the command exits with status 130. A worker still inside a solve is abandoned
(the process ends without waiting for it).
"""

from __future__ import annotations

import math
import sys
import threading

import numpy as np

from fcsjax.cli.common import PROG, SimulationError, exit_now, in_worker
from fcsjax.cli.simulate import CACHE_EPILOG
from fcsjax.files.cache import cacheable_error_checks, enable_compilation_cache
from fcsjax.files.output import check_output_folder


def add_parser(sub, common) -> None:
    p = sub.add_parser(
        "fit", parents=[common], help="fit parameters to bench records (an experiment file)",
        description="Fit model parameters to bench-record CSVs as an experiment file describes them "
                    "(identification.experiment), and write DIR/fit.json, DIR/fitted_parameters.toml and plots.",
        epilog=CACHE_EPILOG,
    )
    p.add_argument("experiments", metavar="EXPERIMENT.toml", help="experiment file")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created; files in it replaced)")
    p.set_defaults(func=run)


def run(args) -> int:
    from identification.experiment import load_experiments

    out = check_output_folder(args.out)
    setup = load_experiments(args.experiments)  # every input error before any compile
    names, unit_list = setup.names(), setup.units()
    n_data = sum(int(e.data[c].shape[0]) for e in setup.experiments for c in e.channels())
    print(f"{PROG}: fit: {setup.source}: {setup.rig}, {len(setup.experiments)} experiment(s), {n_data} samples, "
          f"{len(names)} parameter(s) by {setup.options.method}", flush=True)

    from identification.fit import INTERRUPTED_STATUS, SIMULATION_FAILED, FitState
    from identification.report import write_fit_outputs

    enable_compilation_cache()
    first = []

    def log(line):
        print(f"{PROG}: fit: {line}", flush=True)

    def progress(it, cost):
        first.append(cost)
        width, n = 20, setup.options.max_iterations
        done = min(width, round(width * (it + 1) / n))
        drop = f", {cost / first[0]:.2e} of the initial" if it and math.isfinite(first[0]) and first[0] > 0 else ""
        coarse = " (solver tolerances loosened)" if it < state.coarse_iterations else ""
        print(f"{PROG}: fit: iteration {it} cost {cost:.3e} [{'#' * done}{'.' * (width - done)}] "
              f"{it + 1}/{n}{drop}{coarse}", flush=True)

    with cacheable_error_checks():
        state, stop = FitState(), threading.Event()
        try:
            res = in_worker(lambda: setup.fit(progress=progress, stop=stop, state=state, log=log), stop)
        except KeyboardInterrupt:
            return _interrupted(out, setup, state)
    if res.status == SIMULATION_FAILED or not (np.all(np.isfinite(res.estimates)) and np.isfinite(res.cost_final)):
        raise SimulationError(f"the fit failed: {res.stopped} (final cost {res.cost_final:g}); check the initial "
                              "values, the inputs and the window")

    if res.status == INTERRUPTED_STATUS:  # Ctrl-C reached the fit itself (no worker thread)
        return _interrupted(out, setup, state, res)
    report, written = write_fit_outputs(out, setup, res)
    for name, unit, entry in zip(names, unit_list, report["parameters"].values()):
        se = entry["std_error"]
        se_text = f"{se:.3g}" if se is not None else "inf"
        print(f"{PROG}: fit: {name} = {entry['estimate']:.6g} +- {se_text} {unit} (initial {entry['initial']:.6g})")
    print(f"{PROG}: fit: {res.status} after {res.iterations} iterations ({res.stopped}); cost {res.cost_initial:.4g} "
          f"-> {res.cost_final:.4g}, residual variance {res.residual_variance:.3g}, {res.wall_s:.1f} s")
    print(f"{PROG}: fit: {res.status}: {res.reason}")
    if res.next:
        print(f"{PROG}: fit: next: {res.next}")
    for line in res.identifiability:
        print(f"{PROG}: fit: identifiability: {line}")
    print(f"{PROG}: wrote {out}/{', '.join(written)}")
    return 0


def _interrupted(out, setup, state, res=None) -> int:
    """Ctrl-C: write the best point reached (if any) and exit 130 without waiting for a solve in flight."""
    from identification.fit import result_from_state
    from identification.report import write_fit_outputs

    res = result_from_state(setup.experiments, setup.shared, state) if res is None else res
    if res is None:
        print(f"{PROG}: fit: interrupted before the first evaluation; nothing written", file=sys.stderr)
    else:  # said before the writing (plots take seconds), so that the key is acknowledged at once
        print(f"{PROG}: fit: interrupted after {res.iterations} iteration(s): writing the best parameters so far "
              f"(cost {res.cost_final:.4g})", file=sys.stderr, flush=True)
        _, written = write_fit_outputs(out, setup, res)
        print(f"{PROG}: fit: wrote {out}/{', '.join(written)}", file=sys.stderr)
    print(f"{PROG}: interrupted", file=sys.stderr)
    return exit_now(130) if in_worker.abandoned else 130  # a solve still in flight: do not wait for it
