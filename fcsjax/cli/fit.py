"""``fcsjax fit EXPERIMENT.toml --out DIR``: fit parameters to bench records.

Reads an experiment file (:mod:`identification.experiment`: bench-record CSVs, the fitted parameters
with their bounds, the noise levels), fits the parameters through the simulator
(:func:`identification.fit.fit`, printing the cost of every iteration) and writes ``DIR/fit.json``,
``DIR/fitted_parameters.toml`` and the plots (:mod:`identification.report`), all moved in together.
"""

from __future__ import annotations

import math

import numpy as np

from fcsjax.cli.common import PROG, SimulationError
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

    import jax

    from fcsjax.solve.simulate import SolverConfig
    from identification.fit import fit, simulate_experiment, with_values
    from identification.report import write_fit_outputs

    enable_compilation_cache()
    first = []

    def progress(it, cost):
        first.append(cost)
        width, n = 20, setup.options.max_iterations
        done = min(width, round(width * (it + 1) / n))
        drop = f", {cost / first[0]:.2e} of the initial" if it and math.isfinite(first[0]) and first[0] > 0 else ""
        print(f"{PROG}: fit: iteration {it} cost {cost:.3e} [{'#' * done}{'.' * (width - done)}] "
              f"{it + 1}/{n}{drop}", flush=True)

    with cacheable_error_checks():
        res = fit(setup.experiments, setup.shared, method=setup.options.method,
                  max_iterations=setup.options.max_iterations, rtol=setup.options.rtol, progress=progress)
        fitted_outputs = []
        k = len(setup.shared)
        for e in setup.experiments:
            values = list(res.estimates[: len(setup.shared)]) + list(res.estimates[k:k + len(e.local)])
            p = with_values(e.params, list(setup.shared) + list(e.local), [float(v) for v in values])
            k += len(e.local)
            tr = simulate_experiment(e, p, SolverConfig())
            jax.block_until_ready(tr.outputs)
            fitted_outputs.append({c: np.asarray(tr.outputs[c]) for c in e.channels()})
    if not (np.all(np.isfinite(res.estimates)) and np.isfinite(res.cost_final)):
        raise SimulationError(f"the fit failed: {res.stopped} (final cost {res.cost_final:g}); check the initial "
                              "values, the inputs and the window")

    report, written = write_fit_outputs(out, setup, res, fitted_outputs)
    for name, unit, entry in zip(names, unit_list, report["parameters"].values()):
        se = entry["std_error"]
        se_text = f"{se:.3g}" if se is not None else "inf"
        print(f"{PROG}: fit: {name} = {entry['estimate']:.6g} +- {se_text} {unit} (initial {entry['initial']:.6g})")
    state = "converged" if res.converged else "NOT converged"
    print(f"{PROG}: fit: {state} after {res.iterations} iterations ({res.stopped}); cost {res.cost_initial:.4g} -> "
          f"{res.cost_final:.4g}, residual variance {res.residual_variance:.3g}, {res.wall_s:.1f} s")
    for line in res.identifiability:
        print(f"{PROG}: fit: identifiability: {line}")
    print(f"{PROG}: wrote {out}/{', '.join(written)}")
    return 0
