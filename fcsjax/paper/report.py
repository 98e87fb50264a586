"""The Markdown report of the paper job's results (paper Section 4): the acceptance checks, the step
figures, the frequency-domain figures beside the paper's, the EHSV, the force fight and the failure
case, with the figures embedded. :func:`render_report` returns the text; :func:`write_report` writes
``out/report.md``. A section absent from ``results`` is skipped; missing figures print as ``-``."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from fcsjax.analysis import bode
from fcsjax.files.output import write_text
from fcsjax.paper.format import (
    CLOSED_FIGURE,
    EHSV_FIGURE,
    FAILURE_FIGURE,
    FORCE_FIGHT_FIGURE,
    LOOP_FIGURE,
    PAPER_REFERENCE,
    STEP_FIGURES,
    STEP_ROWS,
    align_phase,
    cplx,
    fmt,
    log_interp,
    md,
    num,
    ok,
    real,
    table,
    unit_of_key,
)

__all__ = ["render_report", "write_report"]


_CAPTIONS = {
    "fig4-2_step_+15.png": "Step 0 -> +15 deg, no load (paper Fig. 4-2)",
    "fig4-3_step_-25.png": "Step 0 -> -25 deg, no load (paper Fig. 4-3)",
    "fig4-4_step_+15_opposing.png": "Step 0 -> +15 deg, opposing load (paper Fig. 4-4)",
    "fig4-5_step_+15_aiding.png": "Step 0 -> +15 deg, aiding load (paper Fig. 4-5)",
    LOOP_FIGURE: "Open-loop Bode with gain and phase margins (paper Fig. 4-6)",
    CLOSED_FIGURE: "Closed-loop Bode, linearised and from sine simulations (paper Fig. 4-7)",
    EHSV_FIGURE: "Servovalve frequency response (paper Fig. 4-8)",
    FORCE_FIGHT_FIGURE: "Force fight per deg of command vs frequency",
    FAILURE_FIGURE: "Loss of hydraulic system 1",
}


def _embed(name: str, caption: str | None = None) -> list[str]:
    return [f"![{caption or _CAPTIONS.get(name, name)}]({name})", ""]


def _checks_section(checks: Sequence[Mapping[str, Any]]) -> list[str]:
    rows = []
    for c in checks:
        unit = str(c.get("unit") or "")
        rows.append(
            [
                md(c.get("figure", "")),
                md(unit),
                fmt(c.get("paper"), unit),
                fmt(c.get("model"), unit),
                fmt(c.get("difference"), unit),
                fmt(c.get("tolerance"), unit),
                "yes" if c.get("ok") else "**NO**",
            ]
        )
    return table(["figure", "unit", "paper", "model", "difference", "tolerance", "ok"], rows)


def _steps_section(steps: Mapping[str, Any], figures: set[str]) -> list[str]:
    lines = ["## Step responses (paper Fig. 4-2 to 4-5)", ""]
    lines += [
        "Times from the step instant; Td, Tr1, Tr2 are the first crossings of 50, 10 and 90 % of the "
        "response's own change, Ts the 2 % settling time, Mp the overshoot of the command, "
        "Ess = |command - final|. Each cell reads model (paper).",
        "",
    ]
    header = ["case", "HM (N m)", *(f"{label} ({unit})" for _, label, unit in STEP_ROWS), "rate (deg/s)", "delay (s)"]
    rows = []
    for key, step in steps.items():
        m, p = step.get("metrics") or {}, step.get("paper") or {}
        row = [md(step.get("title", key)), fmt(step.get("hinge_moment"), "N m")]
        for k, _, unit in STEP_ROWS:
            model, paper = num(m, k), num(p, k)
            row.append(fmt(model, unit) + (f" ({fmt(paper, unit)})" if ok(paper) else ""))
        row += [fmt(m.get("rate_deg_s"), "deg/s"), fmt(m.get("delay_s"), "s")]
        rows.append(row)
    lines += table(header, rows) + [""]
    for key, name in STEP_FIGURES.items():
        if name in figures:
            title = steps.get(key, {}).get("title")
            lines += _embed(name, md(title) if title else None)
    return lines


def _frequency_section(freq: Mapping[str, Any], figures: set[str]) -> list[str]:
    lines = ["## Frequency response (paper Fig. 4-6, 4-7)", ""]
    def row(label: str, key: str, unit: str) -> list[str]:
        paper = PAPER_REFERENCE.get(key)
        return [label, f"{fmt(freq.get(key), unit)} {unit}", "-" if paper is None else f"{fmt(paper, unit)} {unit}"]

    rows = [
        row("gain margin", "gain_margin_db", "dB"),
        row("phase crossover", "phase_crossover_hz", "Hz"),
        row("phase margin", "phase_margin_deg", "deg"),
        row("gain crossover", "gain_crossover_hz", "Hz"),
        row("closed-loop bandwidth (-3 dB)", "bandwidth_hz", "Hz"),
    ]
    lines += table(["quantity", "model", "paper"], rows) + [""]

    f = real(freq.get("f_hz"))
    h = cplx(freq.get("closed_loop"))
    sf = real(freq.get("sine_f_hz"))
    sh = cplx(freq.get("sine_closed_loop"))
    if f.size >= 2 and f.size == h.size and sf.size and sf.size == sh.size:
        mag, phase = bode(h)
        keep = (sf > 0) & (np.abs(sh) > 0)
        sf, sh = sf[keep], sh[keep]
        lin_mag, lin_phase = log_interp(sf, f, mag), log_interp(sf, f, phase)
        s_mag = 20 * np.log10(np.abs(sh))
        s_phase = align_phase(np.degrees(np.angle(sh)), sf, f, phase)
        d_mag, d_phase = s_mag - lin_mag, s_phase - lin_phase
        inside = (sf >= f[0]) & (sf <= f[-1])
        if inside.any():
            lines += [
                f"Linearised vs nonlinear sine simulations at {int(inside.sum())} frequencies "
                f"({fmt(sf[inside].min(), 'Hz')} to {fmt(sf[inside].max(), 'Hz')} Hz): largest difference "
                f"{fmt(np.max(np.abs(d_mag[inside])), 'dB')} dB in magnitude and "
                f"{fmt(np.max(np.abs(d_phase[inside])), 'deg')} deg in phase.",
                "",
            ]
        rows = []
        for k in range(sf.size):
            rows.append(
                [
                    fmt(sf[k], "Hz") + ("" if inside[k] else " (outside the linear band)"),
                    fmt(s_mag[k], "dB"),
                    fmt(lin_mag[k], "dB"),
                    fmt(d_mag[k], "dB"),
                    fmt(s_phase[k], "deg"),
                    fmt(lin_phase[k], "deg"),
                    fmt(d_phase[k], "deg"),
                ]
            )
        lines += table(
            ["f (Hz)", "sine (dB)", "linear (dB)", "diff (dB)", "sine (deg)", "linear (deg)", "diff (deg)"], rows
        ) + [""]
    for name in (LOOP_FIGURE, CLOSED_FIGURE):
        if name in figures:
            lines += _embed(name)
    return lines


def _ehsv_section(ehsv: Mapping[str, Any], figures: set[str]) -> list[str]:
    lines = ["## Servovalve (EHSV, paper Fig. 4-8)", ""]
    pilot = num(ehsv, "pilot_hz")
    rows = [
        [
            "pilot-stage natural frequency",
            f"{fmt(pilot, 'Hz')} Hz ({fmt(2 * math.pi * pilot, 'rad/s')} rad/s)",
            f"{fmt(PAPER_REFERENCE['pilot_hz'], 'Hz')} Hz (501.3 rad/s)",
        ],
        ["resonance peak frequency", fmt(ehsv.get("peak_hz"), "Hz") + " Hz", "-"],
        ["resonance peak height", fmt(ehsv.get("peak_db"), "dB") + " dB", "-"],
    ]
    lines += table(["quantity", "model", "paper"], rows) + [""]
    if EHSV_FIGURE in figures:
        lines += _embed(EHSV_FIGURE)
    return lines


def _force_fight_section(ff: Mapping[str, Any], figures: set[str]) -> list[str]:
    lines = ["## Force fight", ""]
    lines += [
        f"Static force fight (no command, the mismatch below only): {fmt(ff.get('static_n'), 'N')} N.",
        "",
    ]
    mismatch = ff.get("mismatch") or {}
    if mismatch:
        lines += table(["mismatch (actuator 1 vs 2)", "value"], [[md(k), md(v)] for k, v in mismatch.items()]) + [""]
    f = real(ff.get("f_hz"))
    lin = real(ff.get("linear_n_per_deg"))
    sf = real(ff.get("sine_f_hz"))
    sv = real(ff.get("sine_n_per_deg"))
    if f.size >= 2 and f.size == lin.size and sf.size and sf.size == sv.size and np.all(lin > 0):
        lin_at = np.exp(log_interp(sf, f, np.log(lin)))
        rows = [
            [fmt(x, "Hz"), fmt(v, "N/deg"), fmt(lv, "N/deg"), fmt(100 * (v / lv - 1), "%")]
            for x, v, lv in zip(sf, sv, lin_at)
        ]
        lines += table(["f (Hz)", "sine (N/deg)", "linear (N/deg)", "sine / linear - 1 (%)"], rows) + [""]
    if FORCE_FIGHT_FIGURE in figures:
        lines += _embed(FORCE_FIGHT_FIGURE)
    return lines


def _failure_section(fail: Mapping[str, Any], figures: set[str]) -> list[str]:
    lines = ["## Failure case", ""]
    if fail.get("description"):
        lines += [str(fail["description"]).strip(), ""]
    if ok(num(fail, "failure_time")):
        lines += [f"Failure at t = {fmt(fail['failure_time'], 's')} s.", ""]
    summary = fail.get("summary") or {}
    if summary:
        rows = []
        for key, value in summary.items():
            unit = unit_of_key(key)
            rows.append([md(key), fmt(value, unit), unit or ""])
        lines += table(["quantity", "value", "unit"], rows) + [""]
    if FAILURE_FIGURE in figures:
        lines += _embed(FAILURE_FIGURE)
    return lines


def render_report(results: Mapping[str, Any], figures: Sequence[str]) -> str:
    """The Markdown report: summary, checks table, a section per study, notes, every figure embedded.

    ``figures`` are the names :func:`write_figures` returned (files beside ``report.md``; a path is
    reduced to its file name). Each is embedded once, in its section; names the sections do not know
    go into a closing "Other figures" section.
    """
    names = [Path(str(f)).name for f in figures]
    known = set(names)
    checks = list(results.get("checks") or [])
    passed = sum(1 for c in checks if c.get("ok"))
    failed = [c for c in checks if not c.get("ok")]

    lines = ["# fcsjax: reproduction of the paper's Section 4 results", ""]
    summary = (
        "Simulated results of the active-active hydraulic flight-control actuation model compared with "
        "the published figures of Constantino, Góes and Moreira (Section 4). "
    )
    if results.get("physics") == "bench":
        summary += "**The bench model** (every bench option of docs/model.md on; see the notes), not the paper's. "
    if checks:
        summary += f"**{passed} of {len(checks)} checks pass** within their tolerance"
        if failed:
            misses = ", ".join(
                f"{c.get('figure', '?')} (model {fmt(c.get('model'), c.get('unit'))} vs paper "
                f"{fmt(c.get('paper'), c.get('unit'))} {c.get('unit') or ''})".replace(" )", ")")
                for c in failed
            )
            summary += f"; missed: {misses}."
        else:
            summary += "."
    else:
        summary += "No checks were made."
    freq = results.get("frequency") or {}
    if freq:
        summary += (
            f" Gain margin {fmt(freq.get('gain_margin_db'), 'dB')} dB, phase margin "
            f"{fmt(freq.get('phase_margin_deg'), 'deg')} deg, closed-loop bandwidth "
            f"{fmt(freq.get('bandwidth_hz'), 'Hz')} Hz."
        )
    lines += [summary, ""]

    lines += ["## Checks against the paper", ""]
    lines += (_checks_section(checks) if checks else ["(none)"]) + [""]

    embedded: set[str] = set()
    sections = (
        ("steps", _steps_section, set(STEP_FIGURES.values())),
        ("frequency", _frequency_section, {LOOP_FIGURE, CLOSED_FIGURE}),
        ("ehsv", _ehsv_section, {EHSV_FIGURE}),
        ("force_fight", _force_fight_section, {FORCE_FIGHT_FIGURE}),
        ("failure", _failure_section, {FAILURE_FIGURE}),
    )
    for key, section, own in sections:
        if results.get(key):
            lines += section(results[key], known)
            embedded |= own & known

    notes = results.get("notes") or []
    if notes:
        lines += ["## Notes", ""] + [f"- {str(n).strip()}" for n in notes] + [""]
    rest = [n for n in names if n not in embedded]
    if rest:
        lines += ["## Other figures", ""]
        for name in rest:
            lines += _embed(name)
    return "\n".join(lines).rstrip() + "\n"


def write_report(results: Mapping[str, Any], out: str | Path, figures: Sequence[str]) -> None:
    """Write :func:`render_report` to ``out/report.md`` (UTF-8)."""
    write_text(Path(out) / "report.md", render_report(results, figures))
