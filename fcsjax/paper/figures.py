"""Figures (PNG) of the paper job's results (paper Section 4).

Input is the ``results`` dict of the paper job (:mod:`fcsjax.paper.job`): plain numpy arrays, floats
and strings; angles in deg, times in s, forces in N, pressures in psi, frequencies in Hz. The keys each
plot reads are named in its docstring. Figures are built on :class:`matplotlib.figure.Figure` directly
(Agg canvas, no pyplot global state) and written with ``savefig``; every function writes into the
directory or file it is given and nothing else.

    ======================= =====================================================================
    :func:`plot_step`        a step response (paper Fig. 4-2 .. 4-5) with its figures marked
    :func:`plot_bode_loop`   open-loop Bode with the gain and phase margins (Fig. 4-6)
    :func:`plot_bode_closed` closed-loop Bode, linear curve and sine-simulation points (Fig. 4-7)
    :func:`plot_ehsv`        servovalve spool / current Bode, pilot-stage frequency (Fig. 4-8)
    :func:`plot_force_fight` force-fight amplitude per deg of command vs frequency
    :func:`plot_failure`     the hydraulic-loss failure case: angle, lug forces, pressures, mode
    :func:`write_figures`    all of the above under fixed names (:data:`~fcsjax.paper.format.FIGURE_NAMES`)
    ======================= =====================================================================

Missing or non-finite figures (``None``, ``nan``) are drawn as nothing; a section absent from
``results`` is skipped by :func:`write_figures`.
"""

from __future__ import annotations

import math
import textwrap
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import MultipleLocator
from matplotlib.transforms import blended_transform_factory

from fcsjax.analysis import bode
from fcsjax.paper.format import (
    CLOSED_FIGURE,
    EHSV_FIGURE,
    FAILURE_FIGURE,
    FORCE_FIGHT_FIGURE,
    LOOP_FIGURE,
    STEP_FIGURES,
    STEP_ROWS,
    align_phase,
    cplx,
    fmt,
    log_interp,
    num,
    ok,
    real,
)

__all__ = ["plot_bode_closed", "plot_bode_loop", "plot_ehsv", "plot_failure", "plot_force_fight", "plot_step",
           "write_figures"]

_DPI = 130
_BOX = dict(boxstyle="round,pad=0.35", facecolor="white", edgecolor="0.6", alpha=0.9)
_LABEL_BOX = dict(boxstyle="round,pad=0.15", facecolor="white", edgecolor="none", alpha=0.8)


def _label(ax, text: str, xy, offset, **kw) -> None:
    """A boxed label at ``xy`` (data coordinates), shifted by ``offset`` points."""
    ax.annotate(text, xy, xytext=offset, textcoords="offset points", bbox=_LABEL_BOX, **kw)


def _save(fig: Figure, path: str | Path) -> None:
    fig.savefig(Path(path), dpi=_DPI)
    fig.clear()  # no pyplot manager holds it; dropping the artists frees the memory at once


def _phase_ticks(ax, phase: np.ndarray) -> None:
    finite = phase[np.isfinite(phase)]
    if finite.size:
        span = float(np.ptp(finite))
        ax.yaxis.set_major_locator(MultipleLocator(45 if span <= 360 else 90 if span <= 900 else 180))


def _gm_text(db: float, hz: float) -> str:
    return f"GM = {db:.2f} dB\nat {hz:.2f} Hz"


# Units to decimals in the report's numbers; anything else is printed to 4 significant digits.



def _step_box_text(step: Mapping[str, Any]) -> str:
    metrics, paper = step.get("metrics") or {}, step.get("paper") or {}

    def cell(x: float, unit: str) -> str:
        return fmt(x, unit) if ok(x) else "-"

    lines = [f"{'':12s}{'model':>8s}{'paper':>8s}"]
    for key, label, unit in STEP_ROWS:
        lines.append(f"{label:6s}{unit:6s}{cell(num(metrics, key), unit):>8s}{cell(num(paper, key), unit):>8s}")
    for key, label, unit in (("rate_deg_s", "rate", "deg/s"), ("delay_s", "delay", "s")):
        x = num(metrics, key)
        if ok(x):
            lines.append(f"{label:6s}{unit:6s}{cell(x, unit):>8s}")
    hm = num(step, "hinge_moment")
    if ok(hm):
        lines.append(f"{'HM':6s}{'N m':6s}{hm:>8.0f}")
    return "\n".join(lines)


def plot_step(step: Mapping[str, Any], path: str | Path) -> None:
    """Surface angle and rate-limited reference vs time after the step (paper Fig. 4-2 .. 4-5 style).

    Reads ``t``, ``theta_deg``, ``reference_deg``, ``command_deg``, ``title``, ``hinge_moment``,
    ``metrics`` (``td_s tr1_s tr2_s tp_s ts_s mp_percent ess_deg rate_deg_s delay_s final_deg peak_deg``)
    and ``paper``. The upper panel marks the 10 / 50 / 90 % levels (Tr1, Td, Tr2) and carries a
    model-vs-paper table; the lower panel zooms on the final value: the 2 % settling band and Ts, the
    peak (Tp, Mp), the final value and Ess against the command.
    """
    t = real(step["t"])
    y = real(step["theta_deg"])
    ref = real(step.get("reference_deg"))
    command = float(step["command_deg"])
    metrics = step.get("metrics") or {}

    initial = float(np.interp(0.0, t, y)) if t[0] <= 0.0 <= t[-1] else float(y[0])
    final = num(metrics, "final_deg")
    if not ok(final):
        final = float(y[-1])
    change = final - initial
    sign = 1.0 if change >= 0 else -1.0
    half_band = 0.02 * abs(change)

    fig = Figure(figsize=(9.0, 7.0), layout="constrained")
    grid = fig.add_gridspec(2, 1, height_ratios=[2.3, 1.0])
    ax = fig.add_subplot(grid[0])
    zoom = fig.add_subplot(grid[1], sharex=ax)

    for a in (ax, zoom):
        if ref.size == t.size:
            a.plot(t, ref, color="0.45", ls="--", lw=1.2, label="reference (rate-limited)")
        a.plot(t, y, color="C0", lw=1.8, label="surface angle")
        a.axhline(command, color="C3", ls=":", lw=1.0, label=f"command {command:+g} deg")
        a.grid(True, lw=0.4, alpha=0.5)

    # Upper panel: 10 / 50 / 90 % levels with Tr1, Td, Tr2.
    levels = ((0.1, "tr1_s", "Tr1", "C2"), (0.5, "td_s", "Td", "C1"), (0.9, "tr2_s", "Tr2", "C4"))
    for fraction, key, name, color in levels:
        tk = num(metrics, key)
        if not ok(tk):
            continue
        level = initial + fraction * change
        ax.plot([t[0], tk], [level, level], color=color, lw=0.7, ls="-.", alpha=0.8)
        ax.plot([tk], [level], "o", color=color, ms=5, zorder=5)
        _label(ax, f"{name} = {tk:.3f} s ({fraction:.0%})", (tk, level), (7, 0),
               va="center", ha="left", fontsize=8, color=color)
    ax.set_xlim(t[0], t[-1])
    ax.set_ylabel("surface angle (deg)")
    ax.set_title(str(step.get("title", "step response")), fontsize=11)
    ax.legend(loc="upper left" if sign > 0 else "lower left", fontsize=8, framealpha=0.9)
    ax.text(
        0.985,
        0.04 if sign > 0 else 0.96,
        _step_box_text(step),
        transform=ax.transAxes,
        ha="right",
        va="bottom" if sign > 0 else "top",
        multialignment="left",
        family="monospace",
        fontsize=7.5,
        bbox=_BOX,
    )

    # Lower panel: zoom on the final value.
    peak, tp, ts, ess, mp = (num(metrics, k) for k in ("peak_deg", "tp_s", "ts_s", "ess_deg", "mp_percent"))
    spread = [3.0 * half_band, 2.0 * abs(command - final), 0.02 * abs(change) + 0.05]
    if ok(peak):
        spread.append(2.2 * abs(peak - final))
    half_height = max(x for x in spread if ok(x))
    zoom.set_ylim(final - half_height, final + half_height)
    zoom.axhspan(final - half_band, final + half_band, color="C2", alpha=0.15, lw=0, label="2 % band")
    zoom.axhline(final, color="C0", lw=0.7, alpha=0.7)
    yaxis_blend = blended_transform_factory(zoom.transData, zoom.transAxes)
    if ok(ts):
        zoom.axvline(ts, color="C2", lw=1.0, ls="--")
        zoom.text(
            ts,
            0.06 if sign > 0 else 0.94,
            f" Ts = {ts:.3f} s",
            transform=yaxis_blend,
            va="bottom" if sign > 0 else "top",
            ha="left",
            fontsize=8,
            color="C2",
            bbox=_LABEL_BOX,
        )
    if ok(peak) and ok(tp):
        zoom.plot([tp], [peak], "v" if sign < 0 else "^", color="C3", ms=6, zorder=5)
        text = f"Tp = {tp:.3f} s" + (f", Mp = {fmt(mp, '%')} %" if ok(mp) else "")
        where = (tp - t[0]) / (t[-1] - t[0]) if t[-1] > t[0] else 0.5
        _label(zoom, text, (tp, peak), (0, 9 * sign),
               ha="right" if where > 0.8 else "left" if where < 0.2 else "center",
               va="bottom" if sign > 0 else "top", fontsize=8, color="C3")
    final_text = f"final = {final:.3f} deg" + (f"\nEss = {ess:.3f} deg" if ok(ess) else "")
    zoom.text(
        0.985,
        0.06 if sign > 0 else 0.94,
        final_text,
        transform=zoom.transAxes,
        ha="right",
        va="bottom" if sign > 0 else "top",
        fontsize=8,
        bbox=_BOX,
    )
    zoom.legend(loc="upper right" if sign > 0 else "lower right", fontsize=7, ncol=4, framealpha=0.9)
    zoom.set_xlabel("time from the step (s)")
    zoom.set_ylabel("zoom (deg)")
    _save(fig, path)


# ---------------------------------------------------------------------------------------------------
# Frequency responses (Fig. 4-6, 4-7, 4-8)
# ---------------------------------------------------------------------------------------------------


def _bode_axes(title: str, size=(8.5, 7.0)):
    fig = Figure(figsize=size, layout="constrained")
    ax_mag, ax_phase = fig.subplots(2, 1, sharex=True)
    for a in (ax_mag, ax_phase):
        a.set_xscale("log")
        a.grid(True, which="major", lw=0.5, alpha=0.6)
        a.grid(True, which="minor", lw=0.3, alpha=0.3)
    ax_mag.set_title(title, fontsize=11)
    ax_mag.set_ylabel("magnitude (dB)")
    ax_phase.set_ylabel("phase (deg)")
    ax_phase.set_xlabel("frequency (Hz)")
    return fig, ax_mag, ax_phase


def plot_bode_loop(freq: Mapping[str, Any], path: str | Path) -> None:
    """Open-loop Bode (paper Fig. 4-6) with the gain and phase margins marked and annotated.

    Reads ``f_hz``, ``loop`` (L broken at the valve current, negative feedback), ``gain_margin_db``,
    ``phase_crossover_hz``, ``phase_margin_deg``, ``gain_crossover_hz``. The gain margin is drawn as a
    double arrow from ``|L|`` up to 0 dB at the phase crossover, the phase margin as one from -180 deg
    up to the phase of L at the gain crossover.
    """
    f = real(freq["f_hz"])
    mag, phase = bode(cplx(freq["loop"]))
    gm, f_pc = num(freq, "gain_margin_db"), num(freq, "phase_crossover_hz")
    pm, f_gc = num(freq, "phase_margin_deg"), num(freq, "gain_crossover_hz")

    fig, ax_mag, ax_phase = _bode_axes("open loop L, broken at the valve current (paper Fig. 4-6)")
    ax_mag.plot(f, mag, color="C0", lw=1.6, label="|L|")
    ax_phase.plot(f, phase, color="C0", lw=1.6, label="phase of L")
    ax_mag.axhline(0.0, color="0.3", lw=0.8)
    ax_phase.axhline(-180.0, color="0.3", lw=0.8)
    ax_mag.set_xlim(f[0], f[-1])
    _phase_ticks(ax_phase, np.concatenate([phase, [-180.0]]))

    notes = []
    if ok(gm) and ok(f_pc):
        for a in (ax_mag, ax_phase):
            a.axvline(f_pc, color="C3", lw=0.8, ls="--")
        ax_phase.plot([f_pc], [-180.0], "o", color="C3", ms=5, zorder=5)
        ax_mag.plot([f_pc], [-gm], "o", color="C3", ms=5, zorder=5)
        ax_mag.annotate("", xy=(f_pc, 0.0), xytext=(f_pc, -gm), arrowprops=dict(arrowstyle="<->", color="C3", lw=1.4))
        _label(ax_mag, _gm_text(gm, f_pc), (f_pc, -0.5 * gm), (8, 0), ha="left", va="center", fontsize=9, color="C3")
    else:
        notes.append("no phase crossover in the band")
    if ok(pm) and ok(f_gc):
        for a in (ax_mag, ax_phase):
            a.axvline(f_gc, color="C2", lw=0.8, ls="--")
        ax_mag.plot([f_gc], [0.0], "o", color="C2", ms=5, zorder=5)
        ax_phase.plot([f_gc], [pm - 180.0], "o", color="C2", ms=5, zorder=5)
        ax_phase.annotate(
            "", xy=(f_gc, pm - 180.0), xytext=(f_gc, -180.0), arrowprops=dict(arrowstyle="<->", color="C2", lw=1.4)
        )
        _label(ax_phase, f"PM = {pm:.2f} deg\nat {f_gc:.2f} Hz\n(phase {pm - 180:.2f} deg)",
               (f_gc, -180.0 + 0.5 * pm), (-8, 0), ha="right", va="center", fontsize=9, color="C2")
    else:
        notes.append("no gain crossover in the band")
    if notes:
        ax_mag.text(
            0.99, 0.97, "; ".join(notes), transform=ax_mag.transAxes, ha="right", va="top", fontsize=8, bbox=_BOX
        )
    _save(fig, path)


def plot_bode_closed(freq: Mapping[str, Any], path: str | Path) -> None:
    """Closed-loop Bode, surface angle / command (paper Fig. 4-7): linear curve, sine-simulation points.

    Reads ``f_hz``, ``closed_loop``, ``bandwidth_hz``, ``sine_f_hz``, ``sine_closed_loop``. Marks the line
    3 dB below the low-frequency gain and the bandwidth where the linear curve crosses it. Sine-point
    phases are moved by whole turns onto the linear curve's branch.
    """
    f = real(freq["f_hz"])
    h = cplx(freq["closed_loop"])
    mag, phase = bode(h)
    sf = real(freq.get("sine_f_hz"))
    sh = cplx(freq.get("sine_closed_loop"))
    bw = num(freq, "bandwidth_hz")

    fig, ax_mag, ax_phase = _bode_axes("closed loop, surface angle / command (paper Fig. 4-7)")
    ax_mag.plot(f, mag, color="C0", lw=1.6, label="linearised")
    ax_phase.plot(f, phase, color="C0", lw=1.6, label="linearised")
    if sf.size and sf.size == sh.size:
        keep = (sf > 0) & (np.abs(sh) > 0)
        sf, sh = sf[keep], sh[keep]
        s_phase = align_phase(np.degrees(np.angle(sh)), sf, f, phase)
        marker = dict(ls="none", marker="o", mfc="none", mec="C1", mew=1.4, ms=6, label="nonlinear sine simulations")
        ax_mag.plot(sf, 20 * np.log10(np.abs(sh)), **marker)
        ax_phase.plot(sf, s_phase, **marker)
    level = mag[0] - 3.0
    ax_mag.axhline(level, color="C3", lw=0.9, ls="--", label="-3 dB")
    if ok(bw):
        for a in (ax_mag, ax_phase):
            a.axvline(bw, color="C3", lw=0.8, ls=":")
        ax_mag.plot([bw], [level], "o", color="C3", ms=5, zorder=5)
        _label(ax_mag, f"bandwidth (-3 dB)\n{bw:.2f} Hz", (bw, level), (-10, -8),
               ha="right", va="top", fontsize=9, color="C3")
        phase_at_bw = float(log_interp(np.array([bw]), f, phase)[0])
        ax_phase.plot([bw], [phase_at_bw], "o", color="C3", ms=5, zorder=5)
        _label(ax_phase, f"{phase_at_bw:.1f} deg", (bw, phase_at_bw), (-8, -4),
               ha="right", va="top", fontsize=8, color="C3")
    ax_mag.set_xlim(min(f[0], sf.min() if sf.size else f[0]), max(f[-1], sf.max() if sf.size else f[-1]))
    ax_mag.legend(loc="lower left", fontsize=8, framealpha=0.9)
    _phase_ticks(ax_phase, phase)
    _save(fig, path)


def plot_ehsv(ehsv: Mapping[str, Any], path: str | Path) -> None:
    """Servovalve Bode, spool position / current relative to its low-frequency value (paper Fig. 4-8).

    Reads ``f_hz``, ``response``, ``pilot_hz`` (pilot-stage natural frequency, marked by a vertical
    line), ``peak_hz`` and ``peak_db`` (the resonance peak, marked on the magnitude).
    """
    f = real(ehsv["f_hz"])
    r = cplx(ehsv["response"])
    mag, phase = bode(r / r[0])
    pilot, peak_hz, peak_db = num(ehsv, "pilot_hz"), num(ehsv, "peak_hz"), num(ehsv, "peak_db")

    fig, ax_mag, ax_phase = _bode_axes("servovalve (EHSV), spool position / current (paper Fig. 4-8)")
    ax_mag.plot(f, mag, color="C0", lw=1.6, label="spool / current")
    ax_phase.plot(f, phase, color="C0", lw=1.6)
    ax_mag.axhline(0.0, color="0.3", lw=0.7)
    ax_mag.axhline(-3.0, color="0.5", lw=0.8, ls="--", label="-3 dB")
    ax_mag.set_xlim(f[0], f[-1])
    if ok(pilot):
        for a in (ax_mag, ax_phase):
            a.axvline(pilot, color="C3", lw=1.0, ls="--")
        ax_phase.text(
            pilot,
            0.06,
            f" pilot stage\n f_hp = {pilot:.1f} Hz\n ({2 * math.pi * pilot:.1f} rad/s)",
            transform=blended_transform_factory(ax_phase.transData, ax_phase.transAxes),
            ha="right",
            va="bottom",
            fontsize=8.5,
            color="C3",
            bbox=_LABEL_BOX,
        )
    if ok(peak_hz) and ok(peak_db):
        ax_mag.plot([peak_hz], [peak_db], "^", color="C1", ms=7, zorder=5)
        _label(ax_mag, f"peak {peak_db:+.2f} dB\nat {peak_hz:.1f} Hz", (peak_hz, peak_db), (-12, 6),
               ha="right", va="bottom", fontsize=8.5, color="C1")
        lo, hi = ax_mag.get_ylim()
        ax_mag.set_ylim(lo, max(hi, peak_db + 0.25 * (hi - lo)))
    ax_mag.legend(loc="lower left", fontsize=8, framealpha=0.9)
    _phase_ticks(ax_phase, phase)
    _save(fig, path)


# ---------------------------------------------------------------------------------------------------
# Force fight, failure
# ---------------------------------------------------------------------------------------------------


def plot_force_fight(ff: Mapping[str, Any], path: str | Path) -> None:
    """Force-fight amplitude per deg of command amplitude vs frequency, log-log.

    Reads ``f_hz``, ``linear_n_per_deg``, ``sine_f_hz``, ``sine_n_per_deg``, ``static_n`` and
    ``mismatch`` (parameter -> value text), the last two listed in a text panel beside the plot.
    """
    f = real(ff["f_hz"])
    lin = real(ff["linear_n_per_deg"])
    sf = real(ff.get("sine_f_hz"))
    sv = real(ff.get("sine_n_per_deg"))
    static = num(ff, "static_n")
    mismatch = ff.get("mismatch") or {}

    fig = Figure(figsize=(10.0, 5.2), layout="constrained")
    ax, side = fig.subplots(1, 2, width_ratios=[2.6, 1.0])
    keep = (f > 0) & (lin > 0) & np.isfinite(lin)
    ax.loglog(f[keep], lin[keep], color="C0", lw=1.6, label="linearised")
    if sf.size and sf.size == sv.size:
        keep = (sf > 0) & (sv > 0) & np.isfinite(sv)
        ax.loglog(sf[keep], sv[keep], "o", mfc="none", mec="C1", mew=1.4, ms=6, label="nonlinear sine simulations")
    ax.grid(True, which="major", lw=0.5, alpha=0.6)
    ax.grid(True, which="minor", lw=0.3, alpha=0.3)
    ax.set_xlabel("frequency (Hz)")
    ax.set_ylabel("force-fight amplitude per command amplitude (N/deg)")
    ax.set_title("force fight between the two actuators, sine command", fontsize=11)
    ax.legend(loc="best", fontsize=8, framealpha=0.9)

    side.axis("off")
    lines = ["mismatch between actuators 1 and 2:", ""]
    for key, value in mismatch.items():
        lines += textwrap.wrap(f"{key}: {value}", width=34, subsequent_indent="    ") or [""]
    if not mismatch:
        lines.append("(none given)")
    lines += ["", "static force fight", "(no command, mismatch only):", f"    {fmt(static, 'N')} N"]
    box = dict(transform=side.transAxes, ha="left", va="top", family="monospace", fontsize=8, bbox=_BOX)
    side.text(0.0, 1.0, "\n".join(lines), **box)
    _save(fig, path)


def _mode_values(mode: Any) -> tuple[np.ndarray, list[str] | None]:
    """``mode`` as floats for a step plot, with category names where it holds text."""
    arr = np.asarray(mode).ravel()
    try:
        return arr.astype(float), None
    except (TypeError, ValueError):
        names, codes = np.unique(arr.astype(str), return_inverse=True)
        return codes.astype(float), [str(n) for n in names]


def plot_failure(fail: Mapping[str, Any], path: str | Path) -> None:
    """The failure case: 4 stacked panels over one time axis, a vertical line at the failure.

    Reads ``t``, ``reference_deg``, ``theta_deg`` (panel 1), ``force_1``, ``force_2`` (panel 2, lug forces),
    ``p_a_1``, ``p_b_1``, ``p_a_2``, ``p_b_2`` (panel 3, chamber pressures), ``mode_1`` (panel 4),
    ``failure_time`` and ``description`` (title).
    """
    t = real(fail["t"])
    t_fail = num(fail, "failure_time")
    fig = Figure(figsize=(9.0, 10.0), layout="constrained")
    axes = fig.subplots(4, 1, sharex=True, height_ratios=[1.3, 1.2, 1.4, 0.55])
    ax_angle, ax_force, ax_p, ax_mode = axes

    def series(key):
        v = fail.get(key)
        v = real(v) if v is not None else np.zeros(0)
        return v if v.size == t.size else None

    ref, theta = series("reference_deg"), series("theta_deg")
    if ref is not None:
        ax_angle.plot(t, ref, color="0.45", ls="--", lw=1.2, label="reference")
    if theta is not None:
        ax_angle.plot(t, theta, color="C0", lw=1.6, label="surface angle")
    ax_angle.set_ylabel("angle (deg)")

    forces = [v for v in (series("force_1"), series("force_2")) if v is not None]
    scale, unit = (1e3, "kN") if forces and max(np.nanmax(np.abs(v)) for v in forces) > 2e4 else (1.0, "N")
    for key, color, name in (("force_1", "C0", "actuator 1"), ("force_2", "C3", "actuator 2")):
        v = series(key)
        if v is not None:
            ax_force.plot(t, v / scale, color=color, lw=1.3, label=f"lug force, {name}")
    ax_force.axhline(0.0, color="0.5", lw=0.6)
    ax_force.set_ylabel(f"lug force ({unit})")

    for key, color, ls, name in (
        ("p_a_1", "C0", "-", "actuator 1, chamber A"),
        ("p_b_1", "C0", "--", "actuator 1, chamber B"),
        ("p_a_2", "C3", "-", "actuator 2, chamber A"),
        ("p_b_2", "C3", "--", "actuator 2, chamber B"),
    ):
        v = series(key)
        if v is not None:
            ax_p.plot(t, v, color=color, ls=ls, lw=1.2, label=name)
    ax_p.set_ylabel("pressure (psi)")
    if ax_p.lines and min(float(np.nanmin(line.get_ydata())) for line in ax_p.lines) >= 0:
        ax_p.set_ylim(bottom=0.0)

    mode = fail.get("mode_1")
    if mode is not None and np.asarray(mode).size == t.size:
        values, names = _mode_values(mode)
        ax_mode.step(t, values, where="post", color="C0", lw=1.4)
        if names is not None:
            ax_mode.set_yticks(range(len(names)), names)
        else:
            lo, hi = float(np.nanmin(values)), float(np.nanmax(values))
            if hi - lo <= 6 and np.allclose(values, np.round(values)):
                ax_mode.set_yticks(np.arange(lo, hi + 1))
            pad = 0.25 * max(hi - lo, 1.0)
            ax_mode.set_ylim(lo - pad, hi + pad)
    ax_mode.set_ylabel("mode, act. 1")
    ax_mode.set_xlabel("time (s)")

    for a in axes:
        a.grid(True, lw=0.4, alpha=0.5)
        if ok(t_fail):
            a.axvline(t_fail, color="k", lw=1.0, ls=":")
        if a is not ax_mode and a.get_legend_handles_labels()[0]:
            a.legend(loc="best", fontsize=7.5, framealpha=0.9, ncol=2 if a is ax_p else 1)
    if ok(t_fail):
        ax_angle.text(
            t_fail,
            1.02,
            f"failure at {t_fail:.3f} s",
            transform=blended_transform_factory(ax_angle.transData, ax_angle.transAxes),
            ha="center",
            va="bottom",
            fontsize=8,
        )
    ax_mode.set_xlim(t[0], t[-1])
    title = str(fail.get("description") or "failure case")
    fig.suptitle("\n".join(textwrap.wrap(title, width=95)), fontsize=10.5)
    _save(fig, path)


# ---------------------------------------------------------------------------------------------------
# All figures, the report
# ---------------------------------------------------------------------------------------------------


def write_figures(results: Mapping[str, Any], out: str | Path) -> list[str]:
    """Every figure into ``out`` under the fixed names of :data:`FIGURE_NAMES`; returns the names written.

    All nine are written, in that order, when ``results`` holds every section (the paper job's
    results do); a step case or section missing from ``results`` is skipped and left out of the list.
    """
    out = Path(out)
    written = []
    steps = results.get("steps") or {}
    for key, name in STEP_FIGURES.items():
        if key in steps:
            plot_step(steps[key], out / name)
            written.append(name)
    for section, plot, name in (
        ("frequency", plot_bode_loop, LOOP_FIGURE),
        ("frequency", plot_bode_closed, CLOSED_FIGURE),
        ("ehsv", plot_ehsv, EHSV_FIGURE),
        ("force_fight", plot_force_fight, FORCE_FIGHT_FIGURE),
        ("failure", plot_failure, FAILURE_FIGURE),
    ):
        if results.get(section):
            plot(results[section], out / name)
            written.append(name)
    return written
