"""The limit: ``figure pP <= value`` read (:func:`parse_limit`), the figures a limit may name, the margin."""

from __future__ import annotations

import dataclasses
import math
import re

from fcsjax.physics import units

MAGNITUDES = ("force_fight_peak_N", "force_fight_rms_N", "force_fight_initial_abs_N", "force_fight_final_abs_N",
              "lug_1_peak_N", "lug_2_peak_N", "lug_load_peak_N", "surface_error_peak_deg", "surface_error_final_abs_deg")
"""The figures that are magnitudes (peaks, rms, absolute values): none can be kept below a negative limit."""

FIGURES = {
    "force_fight_peak_N": ("force_fight_peak_N", False, "N"),
    "force_fight_rms_N": ("force_fight_rms_N", False, "N"),
    "force_fight_initial_abs_N": ("force_fight_initial_N", True, "N"),
    "force_fight_final_abs_N": ("force_fight_final_N", True, "N"),
    "lug_1_peak_N": ("lug_1_peak_N", False, "N"),
    "lug_2_peak_N": ("lug_2_peak_N", False, "N"),
    "lug_load_peak_N": ("lug_load_peak_N", False, "N"),
    "surface_error_peak_deg": ("surface_error_peak_deg", False, "deg"),
    "surface_error_final_abs_deg": ("surface_error_final_deg", True, "deg"),
    "pressure_max_Pa": ("pressure_max_Pa", False, "Pa"),
    "pressure_min_Pa": ("pressure_min_Pa", False, "Pa"),
}
"""The figures a limit may name (as ``summary.json`` names them): ``(metric, absolute value, unit)``."""

FEASIBLE = 1e-3
"""Relative excess over the limit within which ratios count as meeting it (the root finds' tolerance)."""

WEIGHT_MASS = 1.0 - 1e-6
"""The share of the smooth quantile's weight whose samples are differentiated."""


class AllocationError(ValueError):
    """A limit that cannot be read or met, or an allocation that cannot go on: one line."""


# --------------------------------------------------------------------------------------------------
# The limit
# --------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Limit:
    """``figure pP <= value`` (or ``>=``): ``value`` in the figure's unit (N, deg or Pa). The allocation
    aims at :attr:`target`, ``margin`` (a fraction of the value) inside it."""

    figure: str
    percentile: float
    bound: str
    value: float
    text: str
    margin: float = 0.0

    @property
    def sign(self) -> float:
        return 1.0 if self.bound == "<=" else -1.0

    @property
    def target(self) -> float:
        return self.value - self.sign * self.margin * abs(self.value)

    @property
    def metric(self) -> tuple[str, bool]:
        name, absolute, _ = FIGURES[self.figure]
        return name, absolute

    @property
    def unit(self) -> str:
        return FIGURES[self.figure][2]

    def excess(self, q: float) -> float:
        """How far ``q`` is past the target, relative to the limit (negative: within it)."""
        return self.sign * (q - self.target) / abs(self.value)

    def excess_stated(self, q: float) -> float:
        """How far ``q`` is past the limit itself (the margin aside), relative to it."""
        return self.sign * (q - self.value) / abs(self.value)


def with_margin(limit: Limit, margin: float) -> Limit:
    """``limit`` aimed at ``margin`` (a fraction) inside its value."""
    return dataclasses.replace(limit, margin=float(margin))


def parse_limit(text: str) -> Limit:
    """``"force_fight_peak_N p99 <= 15 kN"`` read into a :class:`Limit` (AllocationError, one line)."""
    m = re.match(r"^\s*([A-Za-z0-9_]+)\s+p(\d+(?:\.\d*)?)\s*(<=|>=)\s*(.+?)\s*$", str(text))
    if not m:
        raise AllocationError(f"--limit {text!r}: expected 'FIGURE pP <= VALUE', e.g. "
                              "'force_fight_peak_N p99 <= 15 kN'")
    figure, p, bound, raw = m.group(1), float(m.group(2)), m.group(3), m.group(4)
    if figure not in FIGURES:
        raise AllocationError(f"--limit {text!r}: unknown figure {figure!r} (choose from {', '.join(FIGURES)})")
    if not 0.0 < p < 100.0:
        raise AllocationError(f"--limit {text!r}: the percentile p{m.group(2)} must lie strictly between 0 and 100")
    unit = FIGURES[figure][2]
    si = "rad" if unit == "deg" else unit
    try:
        value = float(units.toml_quantity(raw, si))
    except units.UnitError as e:
        raise AllocationError(f"--limit {text!r}: {e}") from None
    if unit == "deg":
        value = math.degrees(value)
    if value == 0.0:
        raise AllocationError(f"--limit {text!r}: a limit of zero (the relative tolerances need a nonzero one)")
    if figure in MAGNITUDES and value < 0.0 and bound == "<=":
        raise AllocationError(f"--limit {text!r}: {figure} is a magnitude (never negative): no widths can keep "
                              "it below a negative value")
    return Limit(figure=figure, percentile=p, bound=bound, value=value, text=str(text).strip())



def format_value(x: float, unit: str) -> str:
    """``x`` in kN, MPa or its unit, for messages."""
    if unit == "N":
        return f"{x / 1e3:.4g} kN"
    if unit == "Pa":
        return f"{x / 1e6:.4g} MPa"
    return f"{x:.4g} {unit}"
