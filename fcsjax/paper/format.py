"""The paper report's shared vocabulary: the figures' file names, the published reference values, and
the number formatting and small conversions that the figures and the Markdown report both use."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

#: Step case (key of ``results["steps"]``) -> file name, in paper order.
STEP_FIGURES = {
    "step_+15": "fig4-2_step_+15.png",
    "step_-25": "fig4-3_step_-25.png",
    "step_+15_opposing": "fig4-4_step_+15_opposing.png",
    "step_+15_aiding": "fig4-5_step_+15_aiding.png",
}
LOOP_FIGURE = "fig4-6_loop_bode.png"
CLOSED_FIGURE = "fig4-7_closed_loop_bode.png"
EHSV_FIGURE = "fig4-8_ehsv_bode.png"
FORCE_FIGHT_FIGURE = "force_fight.png"
FAILURE_FIGURE = "failure_hydraulic_loss_1.png"

#: Every file :func:`write_figures` writes, in the order it returns them.
FIGURE_NAMES = (*STEP_FIGURES.values(), LOOP_FIGURE, CLOSED_FIGURE, EHSV_FIGURE, FORCE_FIGHT_FIGURE, FAILURE_FIGURE)

#: Published frequency-domain figures (paper Section 4, read back in docs/paper_model.md), shown
#: beside the model's in the report's tables. The pass/fail verdicts come from ``results["checks"]`` only.
PAPER_REFERENCE = {
    "gain_margin_db": 14.37,
    "phase_margin_deg": 105.57,
    "bandwidth_hz": 8.28,
    "pilot_hz": 79.8,
}


def num(mapping: Mapping[str, Any] | None, key: str) -> float:
    """``float(mapping[key])``, ``nan`` where the key is absent, None or not a number."""
    if not mapping:
        return math.nan
    value = mapping.get(key)
    if value is None:
        return math.nan
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


def ok(x: float) -> bool:
    return x is not None and math.isfinite(x)


def real(a: Any) -> np.ndarray:
    return np.asarray(a, dtype=float).ravel() if a is not None else np.zeros(0)


def cplx(a: Any) -> np.ndarray:
    return np.asarray(a, dtype=complex).ravel() if a is not None else np.zeros(0, dtype=complex)




def log_interp(x: np.ndarray, xp: np.ndarray, fp: np.ndarray) -> np.ndarray:
    """Interpolate ``fp(xp)`` at ``x``, linear in ``log x`` (``x``, ``xp`` positive, ``xp`` increasing)."""
    return np.interp(np.log(x), np.log(xp), fp)


def align_phase(phase: np.ndarray, f: np.ndarray, f_ref: np.ndarray, phase_ref: np.ndarray) -> np.ndarray:
    """Shift each point of ``phase`` by whole turns to lie nearest the reference curve at its frequency."""
    if phase.size == 0 or phase_ref.size == 0:
        return phase
    target = log_interp(f, f_ref, phase_ref)
    return phase + 360.0 * np.round((target - phase) / 360.0)






DECIMALS = {
    "s": 3,
    "ms": 1,
    "dB": 2,
    "db": 2,
    "deg": 2,
    "%": 2,
    "percent": 2,
    "deg/s": 2,
    "Hz": 2,
    "hz": 2,
    "rad/s": 1,
    "N": 1,
    "kN": 3,
    "N m": 1,
    "Nm": 1,
    "N/deg": 1,
    "psi": 1,
    "gpm": 3,
    "mm": 3,
}


def fmt(value: Any, unit: str | None = None) -> str:
    """A number for the report: decimals by unit (:data:`DECIMALS`), ``-`` for None, text as is."""
    if value is None:
        return "-"
    if isinstance(value, (bool, np.bool_)):
        return "yes" if value else "no"
    try:
        x = float(value)
    except (TypeError, ValueError):
        return md(str(value))
    if math.isnan(x):
        return "nan"
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    decimals = DECIMALS.get(unit.strip()) if unit else None
    text = f"{x:.4g}" if decimals is None else f"{x:.{decimals}f}"
    return text[1:] if text.startswith("-") and float(text) == 0.0 else text  # no "-0.00"


def unit_of_key(key: str) -> str | None:
    """Unit of a summary key by its suffix (``max_surface_error_deg`` -> deg)."""
    suffixes = {
        "_s": "s",
        "_deg": "deg",
        "_deg_s": "deg/s",
        "_n": "N",
        "_N": "N",
        "_psi": "psi",
        "_db": "dB",
        "_hz": "Hz",
        "_percent": "%",
        "_gpm": "gpm",
        "_mm": "mm",
    }
    for suffix in sorted(suffixes, key=len, reverse=True):
        if key.endswith(suffix):
            return suffixes[suffix]
    return None


def md(text: Any) -> str:
    """Text made safe for a Markdown table cell."""
    return str(text).replace("|", "\\|").replace("\n", " ")


def table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join("---" for _ in header) + " |"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return lines


# (metrics key, label, unit) in the order of the paper's table.
# (metrics key, label, unit) in the order of the paper's table.
STEP_ROWS = (
    ("td_s", "Td", "s"),
    ("tr1_s", "Tr1", "s"),
    ("tr2_s", "Tr2", "s"),
    ("tp_s", "Tp", "s"),
    ("ts_s", "Ts", "s"),
    ("mp_percent", "Mp", "%"),
    ("ess_deg", "Ess", "deg"),
)
