"""The valve fit's outputs: ``valve_fit.json``, ``<curve>_model.csv``, ``<curve>.png`` and
``valve_parameters.toml``, moved into the output folder together."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fcsjax.files import output
from fcsjax.files.parameters import dumps
from fcsjax.physics import units
from identification.valve.curves import (
    COLUMNS,
    FLOW_GAIN,
    FLOW_VS_DP,
    LEAKAGE,
    LPM,
    MA,
    PRESSURE_GAIN,
    PSI,
    SWEPT,
    TITLES,
    Curve,
)
from identification.valve.features import sweep_direction
from identification.valve.fit import ValveFit


def result_json(res: ValveFit) -> dict:
    """The ``valve_fit.json`` content (JSON-ready)."""
    c = res.spec.cond
    curves = {k: dict(file=cv.path, points=cv.n, x_column=cv.x_column, y_column=cv.y_column, unit=cv.y_unit,
                      polarity=res.polarity[k], sigma_si=res.sigma[k], one_sided=k in res.one_sided)
              for k, cv in res.curves.items()}
    nd = res.not_determined
    hyst = {k: dict(measured_ma=res.hysteresis_measured.get(k, 0.0) / MA,
                    fitted_ma=(float(res.estimates[res.names.index(f"hysteresis_{k}")]) / MA
                               if f"hysteresis_{k}" in res.names else None))
            for k in SWEPT if k in res.curves}
    out = dict(res.figures)  # None (JSON null) where not determined, the reason in not_determined
    out.update(
        not_determined=dict(nd),
        warnings=list(res.warnings),
        figure_std_errors=res.figure_std_errors,
        figures_depend_on_unfitted=res.unfitted,
        parameters=res.parameters(),
        fixed_parameters={n: dict(value=v, unit=u) for n, (v, u) in res.fixed.items()},
        rms={k: res.rms[k] for k in res.curves},
        rms_units={k: res.curves[k].y_unit for k in res.curves},
        polarity={k: res.polarity[k] for k in res.curves},
        hysteresis=hyst,
        null_current_ma=None if "null_current_ma" in nd else -float(res.ehsv.null_bias) / MA,
        null_current_measured_ma=(None if "null_current_measured_ma" in nd or res.null_current_measured is None
                                  else res.null_current_measured / MA),
        flow_vs_pressure_drop_current_ma=res.fvd_current / MA if FLOW_VS_DP in res.curves else None,
        conditions=dict(supply_psi=c.supply / PSI, return_psi=c.return_pressure / PSI,
                        flow_gain_dp_psi=c.flow_gain_dp / PSI, rated_current_ma=c.rated_current / MA,
                        tare_leakage_lpm=c.tare / LPM, flow_gain_linear_range_pct=100 * c.linear_range,
                        rated_opening_mm=c.rated_opening * 1e3, fit_static_gain=c.fit_static_gain,
                        hysteresis_offsets=c.hysteresis),
        curves=curves,
        correlation=dict(names=res.names, matrix=np.asarray(res.correlation)),
        identifiability=list(res.identifiability),
        cost_initial=res.cost_initial, cost_final=res.cost_final, iterations=res.iterations,
        converged=res.converged, stopped=res.stopped, wall_s=res.wall_s,
        n_points=int(sum(cv.n for cv in res.curves.values())),
        frequency_response=None if res.dynamic is None else dynamic_json(res.dynamic),
    )
    return output.jsonable(out)


def dynamic_json(d) -> dict:
    """The ``frequency_response`` entry of ``valve_fit.json`` (a DynamicFit)."""
    return dict(
        file=d.data.path, points=d.data.n, columns=list(d.data.columns), pilot_drop_psi=d.dp_pilot / PSI,
        parameters=d.parameters(), figures=dict(d.figures), figure_std_errors=dict(d.figure_std_errors),
        measured_figures=dict(d.measured_figures), rms_db=d.rms_db, rms_deg=d.rms_deg,
        correlation=dict(names=list(d.names), matrix=np.asarray(d.correlation)),
        identifiability=list(d.identifiability), cost_initial=d.cost_initial, cost_final=d.cost_final,
        iterations=d.iterations, converged=d.converged, stopped=d.stopped, wall_s=d.wall_s)


def write_dynamic_csv(path: Path, d) -> None:
    """Measured and fitted amplitude and phase at the measured frequencies."""
    fr = d.data
    with open(path, "w", newline="\n") as f:
        f.write("frequency [Hz],amplitude_measured [dB],amplitude_model [dB],phase_measured [deg],phase_model [deg]\n")
        f.writelines(f"{a!r},{b!r},{c!r},{e!r},{g!r}\n" for a, b, c, e, g in zip(
            fr.frequency_hz.tolist(), fr.amplitude_db.tolist(), d.model_amplitude_db.tolist(), fr.phase_deg.tolist(),
            d.model_phase_deg.tolist()))


def plot_dynamic(path: Path, d) -> None:
    """Bode plot of the measured response and the fitted model."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from identification.valve.dynamic import FR_TITLE

    fr = d.data
    fig = Figure(figsize=(7.5, 6.0), layout="constrained")
    FigureCanvasAgg(fig)
    ax, axp = fig.subplots(2, 1, sharex=True)
    gf, ga, gp = d.grid
    measured_phase = np.degrees(np.unwrap(np.radians(fr.phase_deg)))
    shift = 360.0 * np.round((np.interp(fr.frequency_hz[0], gf, gp) - measured_phase[0]) / 360.0)
    ax.semilogx(fr.frequency_hz, fr.amplitude_db, "o", ms=3, color="0.4", label="measured")
    ax.semilogx(gf, ga, "-", lw=1.2, color="C3", label="model, fitted")
    axp.semilogx(fr.frequency_hz, measured_phase + shift, "o", ms=3, color="0.4", label="measured")
    axp.semilogx(gf, gp, "-", lw=1.2, color="C3", label="model, fitted")
    ax.set_ylabel("amplitude ratio [dB]")
    axp.set_ylabel("phase [deg]")
    axp.set_xlabel("frequency [Hz]")
    for a in (ax, axp):
        a.grid(True, which="both", lw=0.3)
    ax.legend(loc="best", fontsize="small")
    w = d.figures["pilot_natural_frequency_hz"]
    ax.set_title(f"{FR_TITLE}\npilot {w:.4g} Hz, damping {d.estimates[1]:.3g}; rms {d.rms_db:.3g} dB, "
                 f"{d.rms_deg:.3g} deg", fontsize="medium")
    fig.savefig(path, format="png", dpi=100)


def _display_x(curve: Curve) -> tuple[str, str]:
    """(column name, display unit) of a curve's x axis: current in mA, the valve drop in the file's unit."""
    if curve.kind == FLOW_VS_DP:
        return "valve_pressure_drop", curve.x_unit
    return "current", "mA"


def _y_name(kind: str) -> str:
    return {FLOW_GAIN: "flow", PRESSURE_GAIN: "load_pressure", LEAKAGE: "leakage", FLOW_VS_DP: "flow"}[kind]


def write_model_csv(path: Path, res: ValveFit, kind: str) -> None:
    c = res.curves[kind]
    xname, xunit = _display_x(c)
    si_x, si_y = COLUMNS[kind][0].si_unit, COLUMNS[kind][1].si_unit
    x = units.from_si(c.x, si_x, xunit)
    ym = units.from_si(c.y, si_y, c.y_unit)
    yf = units.from_si(res.model[kind], si_y, c.y_unit)
    d = sweep_direction(c.x) if kind in SWEPT else np.zeros(c.n)
    name = _y_name(kind)
    with open(path, "w", newline="\n") as f:
        f.write(f"{xname} [{xunit}],sweep [1],{name}_measured [{c.y_unit}],{name}_model [{c.y_unit}]\n")
        f.writelines(f"{a!r},{int(s)},{b!r},{m!r}\n" for a, s, b, m in zip(x.tolist(), d.tolist(), ym.tolist(), yf.tolist()))


def plot_curve(path: Path, res: ValveFit, kind: str) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    c = res.curves[kind]
    xname, xunit = _display_x(c)
    si_x, si_y = COLUMNS[kind][0].si_unit, COLUMNS[kind][1].si_unit
    step = max(1, c.n // 4000)
    x = units.from_si(c.x, si_x, xunit)[::step]
    ym = units.from_si(c.y, si_y, c.y_unit)[::step]
    yf = units.from_si(res.model[kind], si_y, c.y_unit)[::step]
    gx, gy = res.mid_curve[kind]
    fig = Figure(figsize=(7.5, 6.0), layout="constrained")
    FigureCanvasAgg(fig)
    ax, axr = fig.subplots(2, 1, sharex=True, gridspec_kw=dict(height_ratios=[3, 1.3]))
    ax.plot(x, ym, ".", ms=2, color="0.55", label="measured", rasterized=True)
    if kind in SWEPT and res.spec.cond.hysteresis:
        ax.plot(x, yf, ".", ms=1.5, color="C0", label="model, each sweep (hysteresis offset)", rasterized=True)
    ax.plot(units.from_si(gx, si_x, xunit), units.from_si(gy, si_y, c.y_unit), "-", lw=1.2, color="C3",
            label="model" + (" mid-curve" if kind in SWEPT else ""))
    ax.set_ylabel(f"{_y_name(kind)} [{c.y_unit}]")
    ax.grid(True, lw=0.3)
    ax.legend(loc="best", fontsize="small")
    ax.set_title(f"{TITLES[kind]}: rms residual {res.rms[kind]:.3g} {c.y_unit}", fontsize="medium")
    axr.plot(x, yf - ym, ".", ms=1.5, color="C3", rasterized=True)
    axr.set_ylabel(f"residual [{c.y_unit}]", fontsize="small")
    axr.set_xlabel(f"{xname} [{xunit}]")
    axr.grid(True, lw=0.3)
    fig.savefig(path, format="png", dpi=100)


def parameter_file_text(res: ValveFit, base=None) -> str:
    """The params TOML: ``base`` (default: the defaults) with both actuators' EHSV the fitted one."""
    import equinox as eqx

    from fcsjax.physics.params import Params, validate

    p = Params() if base is None else base
    p = eqx.tree_at(lambda t: (t.actuator_1.ehsv, t.actuator_2.ehsv), p, (res.ehsv, res.ehsv))
    validate(p)
    sources = [f"the static curves {', '.join(str(c.path) for c in res.curves.values())}"] if res.curves else []
    if res.dynamic is not None:
        sources.append(f"the frequency response {res.dynamic.data.path}")
    return (f"# fitted by fcsjax fit-valve from {' and '.join(sources)}: the parameter tree with both actuators' "
            "EHSV replaced by the fitted one\n" + dumps(p))


def write_outputs(out, res: ValveFit, base=None) -> list[str]:
    """Write every output into ``out``, moved in together (:func:`fcsjax.files.output.output_folder`);
    returns the names written."""
    report = result_json(res)
    toml = parameter_file_text(res, base)
    names = ["valve_fit.json", "valve_parameters.toml"]
    with output.output_folder(out) as tmp:
        output.write_json(tmp / "valve_fit.json", report)
        output.write_text(tmp / "valve_parameters.toml", toml)
        for k in res.curves:
            write_model_csv(tmp / f"{k}_model.csv", res, k)
            plot_curve(tmp / f"{k}.png", res, k)
            names += [f"{k}_model.csv", f"{k}.png"]
        if res.dynamic is not None:
            write_dynamic_csv(tmp / "frequency_response_model.csv", res.dynamic)
            plot_dynamic(tmp / "frequency_response.png", res.dynamic)
            names += ["frequency_response_model.csv", "frequency_response.png"]
    return names
