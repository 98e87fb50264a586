"""The servovalve's static test curves: reading them (``name [unit]`` or ``name_unit`` headers, in the
bench's recorded order) and the test conditions."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from fcsjax.files import records
from fcsjax.files.records import CsvError
from fcsjax.physics import units

FLOW_GAIN, PRESSURE_GAIN, LEAKAGE, FLOW_VS_DP = "flow_gain", "pressure_gain", "internal_leakage", "flow_vs_pressure_drop"
CURVES = (FLOW_GAIN, PRESSURE_GAIN, LEAKAGE, FLOW_VS_DP)
SWEPT = (FLOW_GAIN, PRESSURE_GAIN, LEAKAGE)
MIN_POINTS = 20
PSI, LPM, MA = units.PSI, units.LPM, units.MA


class ValveDataError(CsvError):
    """A curve file or a test condition that the valve fit cannot use (one line naming file and line)."""



@dataclasses.dataclass(frozen=True)
class Column:
    names: tuple  # accepted column names, the first the canonical one
    si_unit: str
    example: str  # an example header in the message of a missing column


_CURRENT = Column(("current", "i"), "A", "'current [mA]' or 'current_A'")
_FLOW = Column(("flow", "control_flow", "no_load_flow"), "m^3/s", "'flow [L/min]' or 'flow_gpm'")
_LEAK = Column(("flow", "leakage", "internal_leakage", "leakage_flow"), "m^3/s", "'flow [L/min]' or 'flow_gpm'")
_LOAD_P = Column(("load_pressure", "p_load", "delta_p"), "Pa", "'load_pressure [psi]' or 'load_pressure_psi'")
_VALVE_DP = Column(("valve_pressure_drop", "pressure_drop", "valve_dp"), "Pa",
                    "'valve_pressure_drop [psi]' or 'valve_pressure_drop_psi'")
COLUMNS = {FLOW_GAIN: (_CURRENT, _FLOW), PRESSURE_GAIN: (_CURRENT, _LOAD_P), LEAKAGE: (_CURRENT, _LEAK),
          FLOW_VS_DP: (_VALVE_DP, _FLOW)}
TITLES = {FLOW_GAIN: "flow gain (no-load flow)", PRESSURE_GAIN: "pressure gain (blocked ports)",
           LEAKAGE: "internal leakage (blocked ports)", FLOW_VS_DP: "flow versus valve pressure drop"}

# name_unit headers: the suffix spellings read, and the fcsjax.physics.units name of each
_SUFFIX = {"a": "A", "ma": "mA", "gpm": "gpm", "lpm": "lpm", "psi": "psi", "bar": "bar", "pa": "Pa", "kpa": "kPa",
           "mpa": "MPa", "m3s": "m^3/s", "hz": "Hz", "khz": "kHz", "db": "dB", "deg": "deg", "rad": "rad"}


@dataclasses.dataclass
class Curve:
    """One measured curve in SI: ``x`` (current in A, or valve drop in Pa), ``y`` (flow m^3/s or load
    pressure Pa), in recorded order, with the file's column names and units (for reports)."""

    kind: str
    path: str
    x: np.ndarray
    y: np.ndarray
    x_column: str
    y_column: str
    x_unit: str
    y_unit: str

    @property
    def n(self) -> int:
        return int(self.x.size)


def header_cell(cell: str) -> tuple[str, str | None]:
    """``(name, unit)`` of a header cell ``name [unit]`` or ``name_unit`` (unit None if neither)."""
    bracketed = records.header_cell(cell)
    if bracketed is not None:
        return bracketed[0].lower(), bracketed[1]
    cell = cell.lstrip(records.BOM).strip()
    if "_" in cell:
        name, suffix = cell.rsplit("_", 1)
        if suffix.lower() in _SUFFIX:
            return name.lower(), _SUFFIX[suffix.lower()]
    return cell.lower(), None


def csv_lines(path: str) -> list[str]:
    """A valve test CSV's lines (Excel's byte order mark dropped); :class:`ValveDataError` naming the
    file where it is missing, a folder or not UTF-8 text."""
    try:
        with open(path, newline="", encoding=records.ENCODING) as f:
            return f.read().splitlines()
    except FileNotFoundError:
        raise ValveDataError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ValveDataError(f"{path}: is a folder, expected a CSV file") from None
    except UnicodeDecodeError:
        raise ValveDataError(f"{path}: not a UTF-8 text CSV file") from None


def read_curve(path, kind: str) -> Curve:
    """Read one test's CSV to SI. Raises :class:`ValveDataError` naming the file, line and column for a
    missing column or unit, a unit of the wrong kind, a non-number or NaN, too few points, or (for the
    flow-versus-drop test) a valve drop that is not positive."""
    if kind not in COLUMNS:
        raise ValueError(f"unknown curve {kind!r} (one of {', '.join(CURVES)})")
    path = str(path)
    lines = csv_lines(path)
    if not lines or not lines[0].strip():
        raise ValveDataError(f"{path}:1: empty file, expected a header such as {COLUMNS[kind][0].example}")
    cells = [c.strip() for c in lines[0].split(",")]
    parsed = [header_cell(c) for c in cells]
    picked = []
    for col in COLUMNS[kind]:
        k = next((j for j, (name, _) in enumerate(parsed) if name in col.names and j not in picked), None)
        if k is None:
            raise ValveDataError(f"{path}:1: no {col.names[0]} column for the {kind} curve (expected e.g. "
                                 f"{col.example}; the header has {', '.join(repr(c) for c in cells)})")
        picked.append(k)
    factors, units_ = [], []
    for col, k in zip(COLUMNS[kind], picked):
        unit = parsed[k][1]
        if not unit:
            raise ValveDataError(f"{path}:1: column {cells[k]!r} has no unit (write e.g. {col.example})")
        try:
            factors.append(units.conversion_factor(unit, col.si_unit))
        except units.UnitError as e:
            raise ValveDataError(f"{path}:1: column {cells[k]!r}: {e}") from None
        units_.append(unit)
    rows = [row for _, row in records.data_rows(path, lines, cells, picked, ValveDataError)]
    if len(rows) < MIN_POINTS:
        raise ValveDataError(f"{path}: {len(rows)} data points, a {kind} curve needs at least {MIN_POINTS}")
    data = np.asarray(rows, dtype=float) * np.asarray(factors)
    x, y = data[:, 0], data[:, 1]
    if kind == FLOW_VS_DP and np.any(x <= 0.0):
        n = int(np.argmax(x <= 0.0))
        raise ValveDataError(f"{path}: data point {n + 1}: the valve pressure drop must be positive, got "
                             f"{rows[n][0]:g} {units_[0]}")
    if np.ptp(x) <= 0.0:
        raise ValveDataError(f"{path}: column {cells[picked[0]]!r} is constant: the test must sweep it")
    return Curve(kind, path, x, y, cells[picked[0]], cells[picked[1]], units_[0], units_[1])


# --------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Conditions:
    """Test conditions (SI): supply and return pressure, the flow-gain test's valve drop, rated current,
    the bench's tare leakage, the flow-gain linear range (fraction of rated current about null), the
    spool opening at rated current that fixes the static gain, and the fit's options."""

    supply: float
    rated_current: float
    flow_gain_dp: float = 1000 * PSI
    return_pressure: float = 0.0
    tare: float = 0.0
    linear_range: float = 0.5
    rated_opening: float = 0.25e-3
    fit_static_gain: bool = False
    hysteresis: bool = True

    def check(self, stroke: float = 3e-4) -> None:
        """Raise ValveDataError for an impossible test condition (one line)."""
        for name, v, _unit, _scale in (("supply pressure", self.supply, "psi", PSI),
                                     ("rated current", self.rated_current, "mA", MA),
                                     ("flow-gain valve pressure drop", self.flow_gain_dp, "psi", PSI),
                                     ("return pressure", self.return_pressure, "psi", PSI),
                                     ("tare leakage", self.tare, "L/min", LPM),
                                     ("rated opening", self.rated_opening, "mm", 1e-3)):
            if not math.isfinite(v):
                raise ValveDataError(f"the {name} must be a finite number, got {v}")
        if self.supply <= 0.0:
            raise ValveDataError(f"the supply pressure must be positive, got {self.supply / PSI:g} psi")
        if self.rated_current <= 0.0:
            raise ValveDataError(f"the rated current must be positive, got {self.rated_current / MA:g} mA")
        if self.return_pressure < 0.0 or self.return_pressure >= self.supply:
            raise ValveDataError(f"the return pressure {self.return_pressure / PSI:g} psi must be >= 0 and below the "
                                 f"supply pressure {self.supply / PSI:g} psi")
        if self.flow_gain_dp <= 0.0:
            raise ValveDataError(f"the flow-gain valve pressure drop must be positive, got {self.flow_gain_dp / PSI:g} psi")
        if self.flow_gain_dp > self.supply - self.return_pressure:
            raise ValveDataError(f"the flow-gain valve pressure drop {self.flow_gain_dp / PSI:g} psi exceeds the supply "
                                 f"less return, {(self.supply - self.return_pressure) / PSI:g} psi")
        if self.tare < 0.0:
            raise ValveDataError(f"the tare leakage must be >= 0, got {self.tare / LPM:g} L/min")
        if not 0.0 < self.linear_range <= 1.0:
            raise ValveDataError(f"the flow-gain linear range must be in (0, 100] % of rated current, got "
                                 f"{100 * self.linear_range:g} %")
        if not 0.0 < self.rated_opening < stroke:
            raise ValveDataError(f"the rated spool opening must be positive and below the spool stroke "
                                 f"{stroke * 1e3:g} mm, got {self.rated_opening * 1e3:g} mm")


# --------------------------------------------------------------------------------------------------


def write_curve_csv(path, curve: Curve) -> None:
    """Write a curve as a two-column CSV in its own units (``name [unit]`` headers)."""
    xs, ys = COLUMNS[curve.kind]
    x = units.from_si(curve.x, xs.si_unit, curve.x_unit)
    y = units.from_si(curve.y, ys.si_unit, curve.y_unit)
    with open(path, "w", newline="\n") as f:
        f.write(f"{xs.names[0]} [{curve.x_unit}],{ys.names[0]} [{curve.y_unit}]\n")
        f.writelines(f"{a!r},{b!r}\n" for a, b in zip(x.tolist(), y.tolist()))


# --------------------------------------------------------------------------------------------------
