"""The outputs of a fit: ``fit.json``, ``fitted_parameters.toml`` and the plots (measured, initial and
fitted channels with residuals per experiment, the residuals' spectra and autocorrelations, the cost
by iteration)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fcsjax.files import output, records
from fcsjax.files.parameters import dumps
from fcsjax.physics import units

UNITS = dict(cost_initial="1", cost_final="1", history="1", residual_variance="1", wall_s="s")
"""The units of fit.json's figures that are not parameters (the costs are half the sum of squared
residuals normalised by their noise levels: dimensionless; each ``rms_residual`` carries its own)."""


def _rms_unit(key: str) -> str:
    return records.CHANNELS[key.rsplit("/", 1)[1]].si_unit


def fit_json(setup, res) -> dict:
    """The JSON document of a fit: estimates with units, standard errors and bounds, correlations,
    costs, residuals per channel (rms with its unit, whiteness), the experiments' consistency and the
    identifiability notes."""
    names, unit_list = setup.names(), setup.units()
    parameters = {}
    for k, (name, fp, unit) in enumerate(zip(names, setup.fitted(), unit_list)):
        parameters[name] = dict(estimate=res.estimates[k], unit=unit, std_error=res.std_errors[k],
                                initial=res.initial[k], lower=fp.lower, upper=fp.upper, paths=list(fp.paths))
    rms = {k: dict(value=v, unit=_rms_unit(k)) for k, v in res.rms_residual.items()}
    diag = res.diagnostics or {}
    return output.jsonable(dict(
        source=setup.source, rig=setup.rig, method=setup.options.method, parameters=parameters,
        correlation=dict(names=names, matrix=np.asarray(res.correlation)),
        cost_initial=res.cost_initial, cost_final=res.cost_final, iterations=res.iterations,
        coarse_iterations=res.coarse_iterations, converged=res.converged, status=res.status, reason=res.reason,
        next=res.next, noise_test=res.noise or None, global_search=res.global_search, stopped=res.stopped, wall_s=res.wall_s, history=list(res.history), rms_residual=rms,
        residual_variance=res.residual_variance, n_residuals=res.n_residuals, units=UNITS,
        consistency=diag.get("consistency"), whiteness=diag.get("whiteness"),
        identifiability=list(res.identifiability),
    ))


def plot_experiment(path: Path, e, fitted: dict, title: str, initial: dict | None = None) -> None:
    """Measured, fitted (and, given, initial-guess) channels of one experiment, each with its residual
    beneath (PNG). The measured samples are drawn over the fitted line, so that a good fit does not hide them."""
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
        if initial is not None and c in initial:
            ini = units.from_si(np.asarray(initial[c], dtype=float), ch.si_unit, ch.unit)
            ax.plot(t, ini, lw=0.9, ls=":", color="C1", label="initial guess", zorder=1)
        ax.plot(t, sim, lw=1.6, color="C0", alpha=0.8, label="fitted", zorder=2)
        ax.plot(t, meas, ls="none", marker=".", ms=2.0, color="k", label="measured", zorder=3)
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
    from matplotlib.ticker import MaxNLocator

    ax.semilogy(it[ok], h[ok], "o-", ms=3, lw=1.0)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("iteration")
    ax.set_ylabel("cost 0.5 sum r^2")
    ax.grid(True, which="both", lw=0.3)
    ax.set_title("fit cost by iteration", fontsize="medium")
    fig.savefig(path, format="png", dpi=100)


def plot_residuals(path: Path, e, fitted: dict, title: str) -> None:
    """Each channel's residual spectrum (Welch, in its unit^2/Hz) and autocorrelation with the 95 %
    band of white noise (PNG): a model error shows as a peak or a slow decay."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from identification import diagnostics

    chans = e.channels()
    t = np.asarray(e.ts)
    dt = float(np.median(np.diff(t))) if t.size > 1 else 1.0
    fig = Figure(figsize=(9.0, 2.4 * len(chans) + 0.6), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(chans), 2, squeeze=False)
    for k, c in enumerate(chans):
        ch = records.CHANNELS[c]
        res = units.from_si(np.asarray(fitted[c], dtype=float) - np.asarray(e.data[c], dtype=float), ch.si_unit, ch.unit)
        f, psd = diagnostics.spectrum(res, dt)
        ax, axc = axes[k]
        pos = psd[1:] > 0  # a residual of exact zeros (a stand-in) has no log-scale spectrum
        if np.any(pos):
            ax.semilogy(f[1:][pos], psd[1:][pos], lw=0.9)
        ax.set_xlabel("frequency [Hz]")
        ax.set_ylabel(f"{c} residual PSD\n[{ch.unit}^2/Hz]", fontsize="small")
        ax.grid(True, which="both", lw=0.3)
        lags = max(1, min(4 * diagnostics.MAX_LAGS, res.size // 2))
        _, rho = diagnostics.ljung_box(res, lags)
        # One line collection, not a bar per lag: the same picture, a third of the figure's drawing time.
        axc.vlines(np.arange(1, lags + 1), 0.0, rho, lw=2.0, color="C0")
        band = 1.96 / np.sqrt(res.size)
        axc.axhline(band, lw=0.7, ls="--", color="0.4")
        axc.axhline(-band, lw=0.7, ls="--", color="0.4")
        axc.set_xlabel("lag [samples]")
        axc.set_ylabel("autocorrelation", fontsize="small")
        axc.grid(True, lw=0.3)
    fig.suptitle(title, fontsize="medium")
    fig.savefig(path, format="png", dpi=100)


def write_fit_outputs(out, setup, res, fitted_outputs=None) -> tuple[dict, list[str]]:
    """Write ``fit.json``, ``fitted_parameters.toml``, ``fit_<experiment>.png``,
    ``residuals_<experiment>.png`` and ``cost.png`` into ``out`` together
    (:func:`fcsjax.files.output.output_folder`); returns the document and the names. The simulated
    channels are the result's own (``res.fitted_outputs``) unless ``fitted_outputs`` is given."""
    report = fit_json(setup, res)
    fitted_outputs = res.fitted_outputs if fitted_outputs is None else fitted_outputs
    initial = res.initial_outputs or [None] * len(setup.experiments)
    names = (["fit.json", "fitted_parameters.toml", "cost.png"] + [f"fit_{e.name}.png" for e in setup.experiments]
             + [f"residuals_{e.name}.png" for e in setup.experiments])
    with output.output_folder(out) as tmp:
        output.write_json(tmp / "fit.json", report)
        output.write_text(tmp / "fitted_parameters.toml",
                          f"# fitted by fcsjax fit from {setup.source}: the {setup.rig} rig's parameters (defaults "
                          "and the fixed overrides common to all experiments) with the shared estimates\n"
                          + dumps(setup.with_estimates(res.estimates)))
        for e, fo, io in zip(setup.experiments, fitted_outputs, initial):
            plot_experiment(tmp / f"fit_{e.name}.png", e, fo, f"{setup.rig}: experiment {e.name}, measured and fitted",
                            initial=io)
            plot_residuals(tmp / f"residuals_{e.name}.png", e, fo, f"{setup.rig}: experiment {e.name}, residuals")
        plot_cost(tmp / "cost.png", res.history)
    return report, names
