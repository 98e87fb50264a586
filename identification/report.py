"""The outputs of a fit: ``fit.json``, ``fitted_parameters.toml`` and the plots (measured and fitted
channels with residuals per experiment, the cost by iteration)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fcsjax.files import output, records
from fcsjax.files.parameters import dumps
from fcsjax.physics import units


def fit_json(setup, res) -> dict:
    """The JSON document of a fit: estimates with units, standard errors and bounds, correlations,
    costs, residuals and the identifiability notes."""
    names, unit_list = setup.names(), setup.units()
    parameters = {}
    for k, (name, fp, unit) in enumerate(zip(names, setup.fitted(), unit_list)):
        parameters[name] = dict(estimate=res.estimates[k], unit=unit, std_error=res.std_errors[k],
                                initial=res.initial[k], lower=fp.lower, upper=fp.upper, paths=list(fp.paths))
    return output.jsonable(dict(
        source=setup.source, rig=setup.rig, method=setup.options.method, parameters=parameters,
        correlation=dict(names=names, matrix=np.asarray(res.correlation)),
        cost_initial=res.cost_initial, cost_final=res.cost_final, iterations=res.iterations, converged=res.converged,
        stopped=res.stopped, wall_s=res.wall_s, history=list(res.history), rms_residual=res.rms_residual,
        residual_variance=res.residual_variance, n_residuals=res.n_residuals, identifiability=list(res.identifiability),
    ))


def plot_experiment(path: Path, e, fitted: dict, title: str) -> None:
    """Measured and fitted channels of one experiment, each with its residual beneath (PNG)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    chans = e.channels()
    t = np.asarray(e.ts)
    fig = Figure(figsize=(8.0, 2.6 * len(chans) + 0.6), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(2 * len(chans), 1, sharex=True, squeeze=False,
                        gridspec_kw=dict(height_ratios=[3, 1.3] * len(chans)))[:, 0]
    for k, c in enumerate(chans):
        ch = records.CHANNELS[c]
        meas = units.from_si(np.asarray(e.data[c], dtype=float), ch.si_unit, ch.unit)
        sim = units.from_si(np.asarray(fitted[c], dtype=float), ch.si_unit, ch.unit)
        ax, axr = axes[2 * k], axes[2 * k + 1]
        ax.plot(t, meas, lw=0.8, color="0.45", label="measured")
        ax.plot(t, sim, lw=1.1, color="C0", label="fitted")
        ax.set_ylabel(f"{c} [{ch.unit}]")
        ax.grid(True, lw=0.3)
        ax.legend(loc="best", fontsize="small")
        sigma = units.from_si(float(e.sigma[c]), ch.si_unit, ch.unit)
        axr.plot(t, sim - meas, lw=0.7, color="C3")
        axr.axhline(sigma, lw=0.6, ls="--", color="0.5")
        axr.axhline(-sigma, lw=0.6, ls="--", color="0.5")
        axr.set_ylabel(f"residual [{ch.unit}]", fontsize="small")
        axr.grid(True, lw=0.3)
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(title, fontsize="medium")
    fig.savefig(path, format="png", dpi=100)


def plot_cost(path: Path, history) -> None:
    """The cost by iteration, on a log scale (PNG)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.0, 3.6), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    h = np.asarray(history, dtype=float)
    it = np.arange(h.size)
    ok = np.isfinite(h) & (h > 0)
    ax.semilogy(it[ok], h[ok], "o-", ms=3, lw=1.0)
    ax.set_xlabel("iteration")
    ax.set_ylabel("cost 0.5 sum r^2")
    ax.grid(True, which="both", lw=0.3)
    ax.set_title("fit cost by iteration", fontsize="medium")
    fig.savefig(path, format="png", dpi=100)


def write_fit_outputs(out, setup, res, fitted_outputs) -> tuple[dict, list[str]]:
    """Write ``fit.json``, ``fitted_parameters.toml``, ``fit_<experiment>.png`` and ``cost.png`` into
    ``out`` together (:func:`fcsjax.files.output.output_folder`); returns the document and the names."""
    report = fit_json(setup, res)
    names = ["fit.json", "fitted_parameters.toml", "cost.png"] + [f"fit_{e.name}.png" for e in setup.experiments]
    with output.output_folder(out) as tmp:
        output.write_json(tmp / "fit.json", report)
        output.write_text(tmp / "fitted_parameters.toml",
                          f"# fitted by fcsjax fit from {setup.source}: the {setup.rig} rig's parameters (defaults "
                          "and the fixed overrides common to all experiments) with the shared estimates\n"
                          + dumps(setup.with_estimates(res.estimates)))
        for e, fo in zip(setup.experiments, fitted_outputs):
            plot_experiment(tmp / f"fit_{e.name}.png", e, fo, f"{setup.rig}: experiment {e.name}, measured and fitted")
        plot_cost(tmp / "cost.png", res.history)
    return report, names
