"""The outputs: ``design.json``, ``scenario.toml`` (the designed test), the figures, and an
interrupted run's best design so far."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from fcsjax.files import records as _io, toml as _toml
from fcsjax.physics import units
from identification.design.criteria import CRITERION_DEFINITIONS
from identification.design.run import STAGES, DesignResult, DesignState
from identification.design.solver import TestReport, solver_config
from identification.design.space import Space
from identification.design.verification import verification_json

# --------------------------------------------------------------------------------------------------
# Outputs
# --------------------------------------------------------------------------------------------------


def _report_json(space: Space, rep: TestReport) -> dict:
    return {
        "predicted_std_error": {p: {"value": float(se), "unit": u, "relative": float(rel)} for p, u, se, rel in
                                zip(space.paths, space.units, rep.std_errors, rep.relative_std_errors)},
        "criterion_value": rep.criterion_value,
        "correlation": [[float(c) for c in row] for row in rep.correlation],
        "limits": rep.limits,
    }


def design_json(res: DesignResult) -> dict:
    """``design.json``: the criterion, the parameters, the designed and the baseline test, the limits'
    margins on the designed record and the designed tones."""
    sp = res.space
    ratio = res.designed.std_errors / res.baseline.std_errors
    return {
        "status": "complete",
        "source": sp.source,
        "criterion": sp.criterion,
        "relative_to": sp.relative_to,
        "criterion_definition": CRITERION_DEFINITIONS[sp.criterion]
        + (" (M: the Fisher information on parameters relative to their nominal values)" if sp.relative_to == "nominal"
           else " (M: the Fisher information on parameters in units of the baseline test's standard errors)"),
        "parameters": {p: {"nominal": float(v), "unit": u} for p, v, u in zip(sp.paths, sp.nominal, sp.units)},
        "sensors": {c: {"sigma": float(res.sigma[c]), "unit": _io.CHANNELS[c].si_unit} for c in sp.channels},
        "designed": _report_json(sp, res.designed),
        "baseline": _report_json(sp, res.baseline),
        "std_error_ratio": {p: float(r) for p, r in zip(sp.paths, ratio)},
        "limits": res.designed.limits,
        "input_type": sp.input_type,
        "tones": [{"frequency_Hz": float(f), "amplitude_A": float(a), "phase_rad": float(p)}
                  for f, a, p in zip(res.frequencies, res.amplitudes, res.phases)],
        "steps": [{"time_s": float(t), "level_A": float(v)} for t, v in zip(sp.step_times, res.levels)],
        "start_s": sp.start,
        "small_signal": {"criterion_value": res.small_signal_value, "per_start": res.small_signal_values},
        "refinement": res.refinement,
        "scaled_down": res.scaled_down,
        "wall_s": res.wall_s,
    }


def scenario_toml(res: DesignResult) -> str:
    """The designed test as a scenario ``fcsjax simulate`` runs: the SPACE's bench, the designed
    current, the solver method the design evaluated it with, and the sensors' noise as absolute values."""
    sp = res.space
    head = [f"# Designed by fcsjax design-test from {sp.source}: {sp.criterion}-optimal for "
            + ", ".join(sp.paths) + ".",
            "# Predicted relative standard errors (designed / baseline): "
            + ", ".join(f"{p.rsplit('.', 1)[-1]} {100 * d:.3g} % / {100 * b:.3g} %" for p, d, b in
                        zip(sp.paths, res.designed.relative_std_errors, res.baseline.relative_std_errors))]
    return _scenario_text(sp, res.sigma, res.amplitudes, res.phases, res.frequencies, res.levels, head)


def _scenario_text(sp: Space, sigma: dict, amplitudes, phases, frequencies, levels, head: list[str]) -> str:
    raw = json.loads(json.dumps(sp.raw))  # a copy
    raw.setdefault("simulation", {})["description"] = f"test designed by fcsjax design-test ({sp.criterion}-optimal)"
    inputs = raw.setdefault("inputs", {})
    terms = [{"type": "sine", "amplitude": f"{float(a) * 1e3!r} mA", "frequency": f"{float(f)!r} Hz",
              "phase": f"{float(p)!r} rad", "start": f"{float(sp.start)!r} s"}
             for a, f, p in zip(amplitudes, frequencies, phases)]
    if len(sp.step_times):
        terms.append({"type": "sequence", "steps": [{"time": f"{float(t)!r} s", "value": f"{float(v) * 1e3!r} mA"}
                                                    for t, v in zip(sp.step_times, levels)]})
    inputs["current_1"] = {"type": "sum", "terms": terms}
    # the solver the design evaluated the record with ("auto" picks another one for a plain simulation)
    raw.setdefault("solver", {})["method"] = solver_config(sp).method
    noise = {"seed": sp.scenario.noise.seed}
    for c in sp.channels:
        noise[c] = f"{float(sigma[c])!r} {_io.CHANNELS[c].si_unit}"
    raw["noise"] = noise
    # parameters: the nominal values the design was made at
    params = raw.setdefault("parameters", {})
    for p, v, u in zip(sp.paths, sp.nominal, sp.units):
        node = params
        parts = p.split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = f"{float(v)!r} {u}"
    return "\n".join(head) + "\n\n" + _toml.dumps(raw)


def interrupted_json(space: Space, state: DesignState) -> dict:
    """``design.json`` of a run interrupted after its first stage: the best design so far, the stage
    it came from and its criterion, the baseline's (where evaluated), and what was not done."""
    stage, a, ph, freqs, lv, value = state.best
    base = state.baseline
    return {
        "status": "interrupted",
        "stage": stage,
        "source": space.source,
        "criterion": space.criterion,
        "relative_to": space.relative_to,
        "parameters": {p: {"nominal": float(v), "unit": u} for p, v, u in zip(space.paths, space.nominal, space.units)},
        "best_so_far": {"criterion_value": value,
                        "from": "the small-signal model" if stage == STAGES[0] else "the refinement through the solver"},
        "baseline": None if base is None else _report_json(space, base),
        "not_done": "the design's record was neither checked against the limits through the solver nor its "
                    "standard errors predicted: run design-test again to finish",
        "input_type": space.input_type,
        "tones": [{"frequency_Hz": float(f), "amplitude_A": float(x), "phase_rad": float(p)}
                  for f, x, p in zip(freqs, a, ph)],
        "steps": [{"time_s": float(t), "level_A": float(v)} for t, v in zip(space.step_times, lv)],
        "start_s": space.start,
        "wall_s": time.perf_counter() - state.t0,
    }


def write_interrupted_outputs(out, space: Space, state: DesignState) -> list[str]:
    """An interrupted run's ``design.json`` (:func:`interrupted_json`) and ``scenario.toml`` (the best
    design so far, unchecked: its header says so), together into ``out``; no figures (the record was
    not simulated). Nothing (an empty list) before the first stage has ended."""
    from fcsjax.files.output import jsonable, output_folder

    if state.best is None or state.sigma is None:
        return []
    stage, a, ph, freqs, lv, value = state.best
    head = [f"# INTERRUPTED: the best design so far (after the {stage}) by fcsjax design-test from {space.source}: "
            f"{space.criterion}-optimal for " + ", ".join(space.paths) + ".",
            "# Not yet checked against the limits through the solver, nor its standard errors predicted: "
            "run design-test again to finish."]
    doc = interrupted_json(space, state)
    with output_folder(out) as tmp:
        (tmp / "design.json").write_text(json.dumps(jsonable(doc), indent=2) + "\n")
        (tmp / "scenario.toml").write_text(_scenario_text(space, state.sigma, a, ph, freqs, lv, head))
    return ["design.json", "scenario.toml"]


def plot_design(res: DesignResult, folder: Path) -> list[str]:
    from fcsjax.files.output import figure as _figure

    sp, ts = res.space, np.asarray(res.space.scenario.ts)
    names = []
    des, base = res.designed.outputs, res.baseline.outputs
    # the input and its spectrum
    fig = _figure(figsize=(8, 6))
    ax1, ax2 = fig.subplots(2, 1)
    ax1.plot(ts, 1e3 * base["current_1"], color="0.6", label="baseline")
    ax1.plot(ts, 1e3 * des["current_1"], label="designed")
    ax1.axhline(1e3 * sp.limits.current, color="r", ls=":", lw=1)
    ax1.axhline(-1e3 * sp.limits.current, color="r", ls=":", lw=1, label="current limit")
    ax1.set(xlabel="time [s]", ylabel="valve current [mA]")
    ax1.legend(loc="upper right", fontsize=8)
    for y, lab, col in ((base["current_1"], "baseline", "0.6"), (des["current_1"], "designed", None)):
        f = np.fft.rfftfreq(ts.size, ts[1] - ts[0])
        spec = 2 * np.abs(np.fft.rfft(y)) / ts.size
        ax2.semilogx(f[1:], 1e3 * spec[1:], label=lab, color=col)
    ax2.set(xlabel="frequency [Hz]", ylabel="amplitude [mA]")
    ax2.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(folder / "input.png", dpi=110)
    names.append("input.png")
    # the predicted record
    chans = list(dict.fromkeys(list(sp.channels) + ["xp_1", "p_a_1", "p_b_1"]))
    fig = _figure(figsize=(8, 2.2 * len(chans)))
    axes = fig.subplots(len(chans), 1, sharex=True)
    for ax, c in zip(np.atleast_1d(axes), chans):
        ch = _io.CHANNELS[c]
        scale = units.to_si(1.0, ch.unit, ch.si_unit)
        ax.plot(ts, base[c] / scale, color="0.6", label="baseline")
        ax.plot(ts, des[c] / scale, label="designed")
        ax.set(ylabel=f"{c} [{ch.unit}]")
    np.atleast_1d(axes)[0].legend(fontsize=8)
    np.atleast_1d(axes)[-1].set(xlabel="time [s]")
    fig.tight_layout()
    fig.savefig(folder / "record.png", dpi=110)
    names.append("record.png")
    # the information over time
    fig = _figure(figsize=(8, 4))
    ax = fig.subplots()
    for j, p in enumerate(sp.paths):
        line, = ax.semilogy(ts, 100 * res.designed.information_over_time[:, j], label=f"{p} designed")
        ax.semilogy(ts, 100 * res.baseline.information_over_time[:, j], ls="--", color=line.get_color(),
                    label=f"{p} baseline")
    ax.set(xlabel="record ends at [s]", ylabel="predicted std error [% of nominal]")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(folder / "information.png", dpi=110)
    names.append("information.png")
    return names


def write_design_outputs(out, res: DesignResult, verification=None, verification_interrupted=False) -> list[str]:
    """``design.json`` (with ``verified`` where a :class:`Verification` is given; status
    ``verification_interrupted`` where Ctrl-C stopped it), ``scenario.toml`` and the figures, all
    together into ``out``."""
    from fcsjax.files.output import jsonable, output_folder

    doc = design_json(res)
    if verification is not None:
        doc["verified"] = verification_json(res, verification)
    if verification_interrupted:
        doc["status"] = "verification_interrupted"
    with output_folder(out) as tmp:
        (tmp / "design.json").write_text(json.dumps(jsonable(doc), indent=2) + "\n")
        (tmp / "scenario.toml").write_text(scenario_toml(res))
        figs = plot_design(res, tmp)
    return ["design.json", "scenario.toml", *figs]
