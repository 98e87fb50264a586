"""Servovalve acceptance tests: fit the EHSV to its static bench curves (``fcsjax fit-valve``).

::

    fcsjax fit-valve [--flow-gain F.csv] [--pressure-gain P.csv] [--leakage L.csv] [--flow-vs-dp D.csv]
                     --supply-psi 2980 --rated-current-ma 25 [--flow-gain-dp-psi 1000]
                     [--tare-leakage-lpm 0.64] [--return-psi 0] --out DIR

Curves (any subset of the four static tests of SAE ARP490, each a CSV of two columns in the order the
bench recorded them, the current swept up and down; the headers name the units, as ``current [mA]``
or ``current_A``, any unit of the right kind that :mod:`fcsjax.units` knows):

- flow gain: ``current``, ``flow``: no-load control flow, ports joined, at ``--flow-gain-dp-psi``;
- pressure gain: ``current``, ``load_pressure``: P_A - P_B with both ports blocked, at the supply;
- internal leakage: ``current``, ``flow`` (or ``leakage``): supply-to-return flow, ports blocked,
  including the bench's constant tare ``--tare-leakage-lpm`` (given, not fitted: the floor of the
  curve is the tare plus the pilot flow, and the two cannot be told apart from one curve);
- flow versus valve pressure drop: ``valve_pressure_drop``, ``flow``: no-load flow at rated current
  (its points may exceed ``--supply-psi``: that test raises the supply with the drop).

Model: each point is a steady state of the project's EHSV equations under that test's boundary
conditions (:mod:`fcsjax.valve_static`). Fitted: the metering ``area_gradient``, the land ``lap``,
the ``radial_clearance`` (land leakage), the ``pilot_leak_area`` (pilot-stage flow), the
``null_bias``, and per current-swept curve a hysteresis width: the model itself has no hysteresis, so
each sweep is fitted at the current offset by half the width against the sweep's direction
(``i - sign(di/dt) h / 2``, the lag of a torque motor's magnetic hysteresis). Fitting the curves
through both sweeps without it would smear the steep pressure-gain curve (the real valve's hysteresis,
about 0.9 mA, is wider than its whole +-40 % pressure range) and bias the clearance and the pressure
gain. The model is then the mid-curve between the sweeps.

Identifiability of the first-stage static gain: the second stage's areas depend on the spool position
``x_v = Ks (i + i_bias)`` only through ``w Ks`` (flow per current), ``lap / Ks`` and
``radial_clearance / Ks`` (currents) - an exact scaling symmetry of the static curves, broken only
where the spool reaches its end stops. A valve whose flow curve stays linear to rated current does not
reach them, so Ks is fixed, not fitted: the torque constant is set so that rated current opens the
spool by ``--rated-opening-mm`` (default 0.25 mm, the default valve's 83 % of its 0.3 mm stroke), the
feedback geometry and the stroke keep their values. ``--fit-static-gain`` fits the torque constant
too, for a valve whose flow curve saturates at the stroke; the fit then reports the correlation. The
discharge coefficient (only ``cd w`` is seen) and the fluid are fixed at the parameter tree's values.

Sign conventions differ between benches and tests (positive current may give negative flow): the
polarity of the flow-gain and pressure-gain curves is detected from the sign of the correlation of
the measured quantity with current, and reported; the model's outputs are multiplied by it. The
flow-versus-drop test's current is plus or minus rated current, the sign that makes its flow meter
agree with the flow-gain test's polarity (the same bench), or plus where no flow-gain curve is given.

Fit: residuals ``(model - measured) / sigma_c`` per curve, Levenberg-Marquardt on the exact Jacobian
(``jax.jacfwd``) in the bounded coordinates of :class:`identification.fit.FitParameter`, twice: first
with sigma_c = 2 % of the curve's range, then with sigma_c = each curve's rms residual (the maximum
likelihood weights when each curve has its own noise level). Standard errors are the Gauss-Newton
ones; with residuals correlated along a curve (hysteresis, quantisation of the bench's export) they
are lower bounds.

Outputs (written in a temporary folder beside DIR, moved in at the end): ``valve_fit.json`` (the
acceptance figures, the parameters with standard errors, rms per curve in the curve's own unit,
polarity, hysteresis, correlations, identifiability), ``<curve>_model.csv`` (measured and model per
point), ``<curve>.png`` (model on measurement) and ``valve_parameters.toml`` (the default parameter
tree, or ``--parameters``, with both actuators' EHSV replaced by the fitted one), which scenario files
load as ``simulation.parameters``.
"""

from __future__ import annotations

import dataclasses
import math
import re
import time
from pathlib import Path
from typing import Callable

import numpy as np

from fcsjax import units
from fcsjax.io import CsvError

FLOW_GAIN, PRESSURE_GAIN, LEAKAGE, FLOW_VS_DP = "flow_gain", "pressure_gain", "internal_leakage", "flow_vs_pressure_drop"
CURVES = (FLOW_GAIN, PRESSURE_GAIN, LEAKAGE, FLOW_VS_DP)
SWEPT = (FLOW_GAIN, PRESSURE_GAIN, LEAKAGE)
MIN_POINTS = 20
PSI = 6894.757293168361
LPM = 1e-3 / 60.0
MA = 1e-3


class ValveDataError(CsvError):
    """A curve file or a test condition that the valve fit cannot use (one line naming file and line)."""


# --------------------------------------------------------------------------------------------------
# Reading the curves
# --------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Column:
    names: tuple  # accepted column names, the first the canonical one
    si_unit: str
    example: str  # an example header in the message of a missing column


_CURRENT = _Column(("current", "i"), "A", "'current [mA]' or 'current_A'")
_FLOW = _Column(("flow", "control_flow", "no_load_flow"), "m^3/s", "'flow [L/min]' or 'flow_gpm'")
_LEAK = _Column(("flow", "leakage", "internal_leakage", "leakage_flow"), "m^3/s", "'flow [L/min]' or 'flow_gpm'")
_LOAD_P = _Column(("load_pressure", "p_load", "delta_p"), "Pa", "'load_pressure [psi]' or 'load_pressure_psi'")
_VALVE_DP = _Column(("valve_pressure_drop", "pressure_drop", "valve_dp"), "Pa",
                    "'valve_pressure_drop [psi]' or 'valve_pressure_drop_psi'")
_SPECS = {FLOW_GAIN: (_CURRENT, _FLOW), PRESSURE_GAIN: (_CURRENT, _LOAD_P), LEAKAGE: (_CURRENT, _LEAK),
          FLOW_VS_DP: (_VALVE_DP, _FLOW)}
_TITLES = {FLOW_GAIN: "flow gain (no-load flow)", PRESSURE_GAIN: "pressure gain (blocked ports)",
           LEAKAGE: "internal leakage (blocked ports)", FLOW_VS_DP: "flow versus valve pressure drop"}

_BRACKET = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*\[([^\[\]]*)\]\s*$")
# name_unit headers: the suffix spellings read, and the fcsjax.units name of each
_SUFFIX = {"a": "A", "ma": "mA", "gpm": "gpm", "lpm": "lpm", "psi": "psi", "bar": "bar", "pa": "Pa", "kpa": "kPa",
           "mpa": "MPa", "m3s": "m^3/s"}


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


def _header_cell(cell: str) -> tuple[str, str | None]:
    """``(name, unit)`` of a header cell ``name [unit]`` or ``name_unit`` (unit None if neither)."""
    m = _BRACKET.match(cell)
    if m:
        return m.group(1).lower(), m.group(2).strip()
    cell = cell.strip()
    if "_" in cell:
        name, suffix = cell.rsplit("_", 1)
        if suffix.lower() in _SUFFIX:
            return name.lower(), _SUFFIX[suffix.lower()]
    return cell.lower(), None


def read_curve(path, kind: str) -> Curve:
    """Read one test's CSV to SI. Raises :class:`ValveDataError` naming the file, line and column for a
    missing column or unit, a unit of the wrong kind, a non-number or NaN, too few points, or (for the
    flow-versus-drop test) a valve drop that is not positive."""
    if kind not in _SPECS:
        raise ValueError(f"unknown curve {kind!r} (one of {', '.join(CURVES)})")
    path = str(path)
    try:
        with open(path, newline="") as f:
            lines = f.read().splitlines()
    except FileNotFoundError:
        raise ValveDataError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ValveDataError(f"{path}: is a folder, expected a CSV file") from None
    except UnicodeDecodeError:
        raise ValveDataError(f"{path}: not a text CSV file") from None
    if not lines or not lines[0].strip():
        raise ValveDataError(f"{path}:1: empty file, expected a header such as {_SPECS[kind][0].example}")
    cells = [c.strip() for c in lines[0].split(",")]
    parsed = [_header_cell(c) for c in cells]
    picked = []
    for col in _SPECS[kind]:
        k = next((j for j, (name, _) in enumerate(parsed) if name in col.names and j not in picked), None)
        if k is None:
            raise ValveDataError(f"{path}:1: no {col.names[0]} column for the {kind} curve (expected e.g. "
                                 f"{col.example}; the header has {', '.join(repr(c) for c in cells)})")
        picked.append(k)
    factors, units_ = [], []
    for col, k in zip(_SPECS[kind], picked):
        unit = parsed[k][1]
        if not unit:
            raise ValveDataError(f"{path}:1: column {cells[k]!r} has no unit (write e.g. {col.example})")
        try:
            factors.append(units.conversion_factor(unit, col.si_unit))
        except units.UnitError as e:
            raise ValveDataError(f"{path}:1: column {cells[k]!r}: {e}") from None
        units_.append(unit)
    rows = []
    for n, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        vals = line.split(",")
        if len(vals) != len(cells):
            raise ValveDataError(f"{path}:{n}: {len(vals)} values, expected {len(cells)} like the header")
        row = []
        for k in picked:
            try:
                v = float(vals[k])
            except ValueError:
                raise ValveDataError(f"{path}:{n}: column {cells[k]!r}: {vals[k].strip()!r} is not a number") from None
            if not math.isfinite(v):
                raise ValveDataError(f"{path}:{n}: column {cells[k]!r}: {vals[k].strip()} is not a finite number")
            row.append(v)
        rows.append(row)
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
# Test conditions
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
        for name, v, unit, scale in (("supply pressure", self.supply, "psi", PSI),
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
# What the data say directly (numpy): sweeps, polarity, null, hysteresis, starting values
# --------------------------------------------------------------------------------------------------


def sweep_direction(current) -> np.ndarray:
    """+1 where the current rises, -1 where it falls, 0 where that is unclear (turning points), from a
    centred difference over 1 % of the record (the bench exports are quantised)."""
    i = np.asarray(current, dtype=float)
    n = i.size
    h = max(1, n // 200)
    pad = np.concatenate([np.full(h, i[0]), i, np.full(h, i[-1])])
    d = pad[2 * h:] - pad[:-2 * h]
    tol = 1e-9 * max(np.ptp(i), 1e-300)
    return np.where(d > tol, 1.0, np.where(d < -tol, -1.0, 0.0))


def polarity(curve: Curve) -> float:
    """+1 or -1: the sign of the correlation of the measured quantity with current."""
    with np.errstate(invalid="ignore", divide="ignore"):
        c = np.corrcoef(curve.x, curve.y)[0, 1]
    if not np.isfinite(c) or abs(c) < 0.3:
        raise ValveDataError(f"{curve.path}: {curve.y_column} does not follow the current (correlation "
                             f"{c:.2f}); is it a {curve.kind} curve?")
    return 1.0 if c > 0 else -1.0


def _crossing(i, y, band) -> float:
    """Current where ``y`` crosses zero: least squares of i on y over the points with |y| <= band."""
    m = np.abs(y) <= band
    if m.sum() < 3 or np.ptp(y[m]) <= 0:
        return float(i[np.argmin(np.abs(y))])
    return float(np.polyval(np.polyfit(y[m], i[m], 1), 0.0))


def null_and_hysteresis(curve: Curve, direction, band) -> tuple[float, float]:
    """``(null current, hysteresis width)`` (A) of a flow- or pressure-gain curve measured from the data:
    the mean and the difference (rising less falling) of the sweeps' zero crossings."""
    up, down = direction > 0, direction < 0
    if up.sum() < 3 or down.sum() < 3:
        i0 = _crossing(curve.x, curve.y, band)
        return i0, 0.0
    i_up = _crossing(curve.x[up], curve.y[up], band)
    i_down = _crossing(curve.x[down], curve.y[down], band)
    return 0.5 * (i_up + i_down), i_up - i_down


def _smoothed(y, n):
    k = max(1, n)
    return np.convolve(y, np.ones(k) / k, mode="same")


def leakage_peak(curve: Curve, direction) -> tuple[float, float, float, float]:
    """``(current at the peak, peak flow, floor flow, hysteresis)`` of an internal-leakage curve: the
    peaks of each sweep (smoothed over 1 % of the record), the median flow away from them."""
    y = _smoothed(curve.y, curve.n // 100)
    peaks = []
    for m in (direction > 0, direction < 0):
        if m.sum() >= 3:
            k = np.argmax(np.where(m, y, -np.inf))
            peaks.append((curve.x[k], y[k]))
    if not peaks:
        k = int(np.argmax(y))
        peaks = [(curve.x[k], y[k])]
    i_peak = float(np.mean([p[0] for p in peaks]))
    peak = float(np.mean([p[1] for p in peaks]))
    span = np.ptp(curve.x)
    far = np.abs(curve.x - i_peak) > 0.3 * span
    floor = float(np.median(curve.y[far])) if far.sum() > 3 else float(np.min(y))
    hyst = float(peaks[0][0] - peaks[1][0]) if len(peaks) == 2 else 0.0
    return i_peak, peak, floor, hyst


# --------------------------------------------------------------------------------------------------
# The fit
# --------------------------------------------------------------------------------------------------

_UNITS = dict(area_gradient="m", lap="m", radial_clearance="m", pilot_leak_area="m^2", null_bias="A",
              torque_constant="N m/A")


@dataclasses.dataclass(frozen=True)
class _Spec:
    """Everything static of one fit (hashable: the jitted residuals are compiled once per structure)."""

    kinds: tuple
    fitted: tuple  # FitParameter, the Ehsv fields first, then the hysteresis widths
    ehsv: object
    fluid: object
    cond: Conditions
    polarity: tuple  # per kind
    fvd_current: float

    @property
    def names(self) -> tuple:
        return tuple(fp.name for fp in self.fitted)


def _ehsv_with(spec: _Spec, values: dict):
    import equinox as eqx

    names = [n for n in values if n in _UNITS]
    if not names:
        return spec.ehsv
    return eqx.tree_at(lambda t: [getattr(t, n) for n in names], spec.ehsv, [values[n] for n in names])


def _predict(spec: _Spec, kind: str, values: dict, x, direction, hysteresis: bool = True):
    """Model of curve ``kind`` at the points ``x`` (SI), in the measured sign convention."""
    from fcsjax import valve_static as vs

    e, fl, c = _ehsv_with(spec, values), spec.fluid, spec.cond
    pol = spec.polarity[spec.kinds.index(kind)]
    if kind == FLOW_VS_DP:
        return pol * vs.flow_vs_pressure_drop_curve(e, fl, spec.fvd_current, x, c.return_pressure)
    h = values.get(f"hysteresis_{kind}", 0.0) if hysteresis else 0.0
    i = x - 0.5 * h * direction
    if kind == FLOW_GAIN:
        return pol * vs.flow_gain_curve(e, fl, i, c.flow_gain_dp, c.return_pressure)
    if kind == PRESSURE_GAIN:
        return pol * vs.pressure_gain_curve(e, fl, i, c.supply, c.return_pressure)
    return vs.internal_leakage_curve(e, fl, i, c.supply, c.return_pressure) + c.tare


def _values(spec: _Spec, u):
    return {fp.name: fp.to_x(u[k]) for k, fp in enumerate(spec.fitted)}


def _residuals(u, sigma, data, spec: _Spec):
    import jax.numpy as jnp

    values = _values(spec, u)
    return jnp.concatenate([(_predict(spec, k, values, data[k][0], data[k][2]) - data[k][1]) / sigma[j]
                            for j, k in enumerate(spec.kinds)])


def _jitted():
    """The jitted residual functions (built once per process)."""
    global _JIT
    if _JIT is None:
        import jax
        import jax.numpy as jnp

        def value_jac(u, sigma, data, spec):
            def f(v):
                r = _residuals(v, sigma, data, spec)
                return r, r

            jac, r = jax.jacfwd(f, has_aux=True)(u)
            return r, jnp.all(jnp.isfinite(r)) & jnp.all(jnp.isfinite(jac)), jac

        def predict(u, data, spec, hysteresis):
            values = _values(spec, u)
            return {k: _predict(spec, k, values, data[k][0], data[k][2], hysteresis) for k in spec.kinds}

        def figures(u, spec):
            from fcsjax import valve_static as vs

            e, fl, c = _ehsv_with(spec, _values(spec, u)), spec.fluid, spec.cond
            return jnp.stack([
                jnp.abs(vs.flow_gain(e, fl, c.flow_gain_dp, c.return_pressure, c.linear_range)) * MA / LPM,
                vs.rated_flow(e, fl, c.flow_gain_dp, c.return_pressure) / LPM,
                vs.null_leakage(e, fl, c.supply, c.return_pressure) / LPM,
                vs.pressure_gain(e, fl, c.supply, c.return_pressure) * MA / 1e5,
            ])

        _JIT = dict(
            value_jac=jax.jit(value_jac, static_argnames="spec"),
            predict=jax.jit(predict, static_argnames=("spec", "hysteresis")),
            figures=jax.jit(figures, static_argnames="spec"),
            figures_jac=jax.jit(jax.jacfwd(figures), static_argnames="spec"),
        )
    return _JIT


_JIT = None
FIGURES = ("flow_gain_lpm_per_ma", "rated_flow_lpm", "null_leakage_lpm", "pressure_gain_bar_per_ma")
_FIGURE_NEEDS = dict(flow_gain_lpm_per_ma=("area_gradient", "lap"), rated_flow_lpm=("area_gradient",),
                     null_leakage_lpm=("area_gradient", "radial_clearance", "pilot_leak_area"),
                     pressure_gain_bar_per_ma=("radial_clearance", "lap"))


@dataclasses.dataclass
class ValveFit:
    """Result of :func:`fit_valve` (SI unless a name says otherwise)."""

    names: list
    estimates: np.ndarray
    initial: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    std_errors: np.ndarray
    correlation: np.ndarray
    figures: dict  # FIGURES -> value
    figure_std_errors: dict
    rms: dict  # kind -> rms residual in the curve's own unit
    sigma: dict  # kind -> the weight used, SI
    polarity: dict
    hysteresis_measured: dict  # kind -> A
    null_current_measured: float  # A, from the data
    model: dict  # kind -> model at the data points (SI, measured convention, with hysteresis)
    mid_curve: dict  # kind -> (x, model without hysteresis) on a grid
    ehsv: object  # the fitted Ehsv
    fixed: dict  # name -> (value, unit) of the fixed EHSV parameters worth reporting
    spec: object
    curves: dict
    cost_initial: float
    cost_final: float
    iterations: int
    converged: bool
    stopped: str
    identifiability: list
    wall_s: float
    fvd_current: float
    unfitted: dict  # figure -> parameters it needs that no curve determined

    def parameters(self) -> dict:
        return {n: dict(estimate=float(x), unit=_unit(n), std_error=float(s), initial=float(i), lower=float(lo),
                        upper=float(hi))
                for n, x, s, i, lo, hi in zip(self.names, self.estimates, self.std_errors, self.initial, self.lower,
                                              self.upper)}


def _unit(name: str) -> str:
    return "A" if name.startswith("hysteresis_") else _UNITS[name]


def _starts(curves: dict, cond: Conditions, e0, fluid) -> tuple[dict, dict, dict, float]:
    """Starting values from the data, the measured hysteresis per curve, directions, null current."""
    ks = cond.rated_opening / cond.rated_current
    rho, cd = float(fluid.density), float(e0.cd)
    ir = cond.rated_current
    dirs = {k: (sweep_direction(c.x) if k in SWEPT else np.zeros(c.n)) for k, c in curves.items()}
    hyst, nulls = {}, []
    start: dict = {}
    if PRESSURE_GAIN in curves:
        c = curves[PRESSURE_GAIN]
        i0, h = null_and_hysteresis(c, dirs[PRESSURE_GAIN], 0.4 * cond.supply)
        hyst[PRESSURE_GAIN] = h
        nulls.append(i0)
    if FLOW_GAIN in curves:
        c = curves[FLOW_GAIN]
        i0, h = null_and_hysteresis(c, dirs[FLOW_GAIN], 0.4 * np.max(np.abs(c.y)))
        hyst[FLOW_GAIN] = h
        nulls.append(i0)
    leak = None
    if LEAKAGE in curves:
        leak = leakage_peak(curves[LEAKAGE], dirs[LEAKAGE])
        hyst[LEAKAGE] = leak[3]
        if not nulls:
            nulls.append(leak[0])
    i_null = float(np.mean(nulls)) if nulls else 0.0
    start["null_bias"] = float(np.clip(-i_null, -0.15 * ir, 0.15 * ir))
    w = None
    if FLOW_GAIN in curves:
        c = curves[FLOW_GAIN]
        m = np.abs(c.x - i_null) <= cond.linear_range * ir
        if m.sum() >= 3:
            slope = abs(np.polyfit(c.x[m], c.y[m], 1)[0])
            w = slope / (cd * ks * math.sqrt(cond.flow_gain_dp / rho))
    if w is None and FLOW_VS_DP in curves:
        c = curves[FLOW_VS_DP]
        w = float(np.median(np.abs(c.y) / np.sqrt(c.x / rho))) / (cd * ks * ir)
    cr = None
    if PRESSURE_GAIN in curves:
        c, d = curves[PRESSURE_GAIN], dirs[PRESSURE_GAIN]
        sign = 1.0 if np.corrcoef(c.x, c.y)[0, 1] > 0 else -1.0
        widths = []
        for m in (d > 0, d < 0) if (d > 0).sum() >= 3 and (d < 0).sum() >= 3 else (np.ones(c.n, bool),):
            yy, ii = sign * c.y[m], c.x[m]
            band = np.abs(yy) <= 0.4 * cond.supply
            if band.sum() >= 3 and np.ptp(yy[band]) > 0:
                widths.append(abs(np.polyfit(yy[band], ii[band], 1)[0]) * 0.8 * cond.supply)
        widths = [float(np.mean(widths))] if widths else []
        if widths and widths[0] > 0:
            cr = ks * widths[0] / 0.58 * math.log(2.0)  # +-40 % of supply spans 0.58 land widths
    if leak is not None:
        _, peak, floor, _ = leak
        null_leak = max(peak - floor, 1e-3 * max(peak, 1e-12))
        if w is None:
            w = float(e0.area_gradient)
        if cr is None:
            cr = null_leak / (2.0 * cd * w * math.sqrt(cond.supply / rho))
        pilot = floor - cond.tare
        start["pilot_leak_area"] = max(pilot, 0.02 * null_leak) / (cd * math.sqrt(2.0 * cond.supply / rho))
    start["area_gradient"] = float(w) if w is not None else float(e0.area_gradient)
    start["radial_clearance"] = float(cr) if cr is not None else float(e0.radial_clearance)
    start["lap"] = 0.0
    return start, hyst, dirs, i_null


def _fit_parameters(curves: dict, cond: Conditions, start: dict, hyst: dict, e0) -> list:
    """The FitParameters this set of curves determines (module docstring)."""
    from identification.fit import FitParameter

    have = set(curves)
    ir, x_r = cond.rated_current, cond.rated_opening
    out = []
    if have & {FLOW_GAIN, FLOW_VS_DP, LEAKAGE}:
        w = start["area_gradient"]
        out.append(FitParameter("area_gradient", w, w / 20.0, w * 20.0))
    if have & set(SWEPT):
        out.append(FitParameter("lap", start["lap"], -0.2 * x_r, 0.2 * x_r))
    if have & {PRESSURE_GAIN, LEAKAGE}:
        c = start["radial_clearance"]
        out.append(FitParameter("radial_clearance", c, c / 30.0, c * 30.0))
    if LEAKAGE in have:
        a = start["pilot_leak_area"]
        out.append(FitParameter("pilot_leak_area", a, 0.0, 50.0 * a))
    if have & set(SWEPT):
        lim = min(0.2 * ir, 0.01)
        out.append(FitParameter("null_bias", float(np.clip(start["null_bias"], -0.9 * lim, 0.9 * lim)), -lim, lim))
    if cond.fit_static_gain:
        kt = float(e0.torque_constant)
        out.append(FitParameter("torque_constant", kt, kt / 5.0, kt * 5.0))
    if cond.hysteresis:
        for k in SWEPT:
            if k in have:
                h = float(np.clip(hyst.get(k, 0.0), 0.01 * ir, 0.3 * ir))
                out.append(FitParameter(f"hysteresis_{k}", h, 0.0, 0.4 * ir))
    return out


def _lm(value_jac, u0, max_iterations, rtol, progress):
    """identification.fit's Levenberg-Marquardt. Returns ``(u, history, stopped)``."""
    from identification.fit import levenberg_marquardt

    u, history, stopped, _ = levenberg_marquardt(value_jac, u0, max_iterations, rtol, 1e-10, progress)
    return u, history, stopped


def fit_valve(curves: dict, cond: Conditions, *, ehsv=None, fluid=None, max_iterations: int = 100,
              rtol: float = 1e-10, passes: int = 2, progress: Callable | None = None) -> ValveFit:
    """Fit the EHSV to the static curves ``{kind: Curve}`` measured under ``cond`` (module docstring).

    ``ehsv`` and ``fluid`` (default: the parameter tree's defaults) give the fixed parameters; the
    rated current comes from ``cond`` and the torque constant from ``cond.rated_opening``.
    """
    import jax
    import jax.numpy as jnp

    from fcsjax.params import Ehsv, Fluid
    from identification.fit import covariance, identifiability_report

    t0 = time.perf_counter()
    kinds = tuple(k for k in CURVES if k in curves)
    if not kinds:
        raise ValveDataError("no curve given: name at least one of --flow-gain, --pressure-gain, --leakage, --flow-vs-dp")
    e = Ehsv() if ehsv is None else ehsv
    fluid = Fluid() if fluid is None else fluid
    cond.check(float(e.spool_stroke))
    rb = float(e.flapper_length) + float(e.feedback_length)
    kt = cond.rated_opening / cond.rated_current * rb * float(e.feedback_spring)
    e0 = dataclasses.replace(e, rated_current=float(cond.rated_current), torque_constant=kt)
    e0 = jax.tree.map(float, e0)
    fluid = jax.tree.map(float, fluid)

    pol = {}
    for k in kinds:
        pol[k] = polarity(curves[k]) if k in (FLOW_GAIN, PRESSURE_GAIN) else 1.0
    fvd_current = cond.rated_current
    if FLOW_VS_DP in curves:
        flow_sign = 1.0 if np.mean(curves[FLOW_VS_DP].y) >= 0 else -1.0
        meter = pol.get(FLOW_GAIN, 1.0)
        pol[FLOW_VS_DP] = meter
        fvd_current = flow_sign * meter * cond.rated_current
    start, hyst, dirs, i_null = _starts(curves, cond, e0, fluid)
    fitted = _fit_parameters(curves, cond, start, hyst, e0)
    spec = _Spec(kinds, tuple(fitted), e0, fluid, cond, tuple(pol[k] for k in kinds), float(fvd_current))
    data = {k: (jnp.asarray(curves[k].x), jnp.asarray(curves[k].y), jnp.asarray(dirs[k])) for k in kinds}
    fns = _jitted()

    u = jnp.asarray([fp.to_u(fp.initial) for fp in fitted])
    sigma = np.asarray([0.02 * max(np.ptp(curves[k].y), 1e-300) for k in kinds])
    history, iterations, stopped = [], 0, ""
    cost_initial = None
    for _ in range(max(1, passes)):
        sig = jnp.asarray(sigma)
        u, hist, stopped = _lm(lambda v: fns["value_jac"](v, sig, data, spec), u, max_iterations, rtol, progress)
        if cost_initial is None:
            cost_initial = hist[0] if hist else float("nan")
        history += hist
        iterations += len(hist)
        pred = fns["predict"](u, data, spec, True)
        rms_si = np.asarray([float(np.sqrt(np.mean((np.asarray(pred[k]) - curves[k].y) ** 2))) for k in kinds])
        sigma = np.maximum(rms_si, 1e-9 * np.asarray([max(np.ptp(curves[k].y), 1e-300) for k in kinds]))
    sig = jnp.asarray(sigma)
    r, ok, jac = (np.asarray(a) for a in fns["value_jac"](u, sig, data, spec))
    x = np.asarray([float(fp.to_x(u[j])) for j, fp in enumerate(fitted)])
    dxdu = np.asarray([float(jax.grad(fp.to_x)(u[j])) for j, fp in enumerate(fitted)])
    jac_x = jac / np.where(np.abs(dxdu) > 0, dxdu, 1e-300)
    n, p = r.size, x.size
    s2 = float(r @ r) / max(n - p, 1)
    cov, se, corr = covariance(jac_x, x, s2)
    names = [fp.name for fp in fitted]

    fig = np.asarray(fns["figures"](u, spec))
    fig_se = np.full(len(FIGURES), np.nan)
    if np.all(np.isfinite(cov)):
        jf = np.asarray(fns["figures_jac"](u, spec)) / np.where(np.abs(dxdu) > 0, dxdu, 1e-300)
        fig_se = np.sqrt(np.clip(np.einsum("ij,jk,ik->i", jf, cov, jf), 0.0, None))
    model = {k: np.asarray(v) for k, v in pred.items()}
    mid = {}
    for k in kinds:
        c = curves[k]
        grid = np.linspace(np.min(c.x), np.max(c.x), 401)
        gdata = {kk: (jnp.asarray(grid), jnp.zeros(1), jnp.zeros(grid.size)) for kk in kinds}
        mid[k] = (grid, np.asarray(fns["predict"](u, gdata, spec, False)[k]))
    rms = {}
    for k in kinds:
        c = curves[k]
        rms[k] = float(units.from_si(float(np.sqrt(np.mean((model[k] - c.y) ** 2))), _SPECS[k][1].si_unit, c.y_unit))
    values = dict(zip(names, x))
    e_fit = jax.tree.map(float, _ehsv_with(spec, values))
    fixed = {"torque_constant": (float(e_fit.torque_constant), "N m/A"),
             "static_gain": (float(e_fit.torque_constant) / (rb * float(e_fit.feedback_spring)), "m/A"),
             "rated_current": (float(e_fit.rated_current), "A"), "cd": (float(e_fit.cd), "1"),
             "spool_stroke": (float(e_fit.spool_stroke), "m"), "tare_leakage": (cond.tare, "m^3/s")}
    for name in ("area_gradient", "lap", "radial_clearance", "pilot_leak_area", "null_bias"):
        if name not in values:
            fixed[name] = (float(getattr(e_fit, name)), _UNITS[name])
    if "torque_constant" in values:
        fixed.pop("torque_constant")
    unfitted = {f: [n for n in need if n not in values] for f, need in _FIGURE_NEEDS.items()}
    unfitted = {f: v for f, v in unfitted.items() if v}
    converged = stopped.startswith(("gradient", "cost changed", "no step"))
    return ValveFit(
        names=names, estimates=x, initial=np.asarray([fp.initial for fp in fitted]),
        lower=np.asarray([fp.lower for fp in fitted]), upper=np.asarray([fp.upper for fp in fitted]),
        std_errors=se, correlation=corr, figures=dict(zip(FIGURES, map(float, fig))),
        figure_std_errors=dict(zip(FIGURES, map(float, fig_se))), rms=rms, sigma=dict(zip(kinds, map(float, sigma))),
        polarity=pol, hysteresis_measured=hyst, null_current_measured=i_null, model=model, mid_curve=mid, ehsv=e_fit,
        fixed=fixed, spec=spec, curves=curves, cost_initial=float(cost_initial), cost_final=0.5 * float(r @ r),
        iterations=iterations, converged=converged, stopped=stopped,
        identifiability=identifiability_report(names, x, se, corr), wall_s=time.perf_counter() - t0,
        fvd_current=float(fvd_current), unfitted=unfitted,
    )


# --------------------------------------------------------------------------------------------------
# Synthetic curves (tests, benchmark)
# --------------------------------------------------------------------------------------------------


def synthetic_curves(ehsv, fluid, cond: Conditions, n: int = 400, *, noise: float = 0.005,
                     hysteresis: float = 0.0, seed: int = 0, kinds=CURVES) -> dict:
    """Curves made by the model from known parameters: the current swept from -rated to +rated and
    back (``n`` points), each sweep offset by ``hysteresis / 2`` (A) against its direction, Gaussian
    noise of ``noise`` times each curve's range; flow versus drop at rated current from 10 % to 100 % of
    supply. ``ehsv.rated_current`` should be ``cond.rated_current``."""
    import jax.numpy as jnp

    from fcsjax import valve_static as vs

    rng = np.random.default_rng(seed)
    ir = cond.rated_current
    half = n // 2
    i = np.concatenate([np.linspace(-ir, ir, half), np.linspace(ir, -ir, n - half)])
    d = np.concatenate([np.ones(half), -np.ones(n - half)])
    i_eff = jnp.asarray(i - 0.5 * hysteresis * d)
    pr = cond.return_pressure
    out = {}
    for k in kinds:
        if k == FLOW_GAIN:
            x, y, xu, yu = i, np.asarray(vs.flow_gain_curve(ehsv, fluid, i_eff, cond.flow_gain_dp, pr)), "mA", "L/min"
        elif k == PRESSURE_GAIN:
            x, y, xu, yu = i, np.asarray(vs.pressure_gain_curve(ehsv, fluid, i_eff, cond.supply, pr)), "mA", "psi"
        elif k == LEAKAGE:
            x, y = i, np.asarray(vs.internal_leakage_curve(ehsv, fluid, i_eff, cond.supply, pr)) + cond.tare
            xu, yu = "mA", "L/min"
        else:
            x = np.linspace(0.1, 1.0, n) * cond.supply
            y = np.asarray(vs.flow_vs_pressure_drop_curve(ehsv, fluid, ir, jnp.asarray(x), pr))
            xu, yu = "psi", "L/min"
        y = y + noise * np.ptp(y) * rng.standard_normal(y.size)
        xs, ys = _SPECS[k]
        out[k] = Curve(k, f"<synthetic {k}>", x, y, f"{xs.names[0]} [{xu}]", f"{ys.names[0]} [{yu}]", xu, yu)
    return out


def write_curve_csv(path, curve: Curve) -> None:
    """Write a curve as a two-column CSV in its own units (``name [unit]`` headers)."""
    xs, ys = _SPECS[curve.kind]
    x = units.from_si(curve.x, xs.si_unit, curve.x_unit)
    y = units.from_si(curve.y, ys.si_unit, curve.y_unit)
    with open(path, "w", newline="\n") as f:
        f.write(f"{xs.names[0]} [{curve.x_unit}],{ys.names[0]} [{curve.y_unit}]\n")
        f.writelines(f"{a!r},{b!r}\n" for a, b in zip(x.tolist(), y.tolist()))


# --------------------------------------------------------------------------------------------------
# Outputs
# --------------------------------------------------------------------------------------------------


def result_json(res: ValveFit) -> dict:
    """The ``valve_fit.json`` content (JSON-ready)."""
    from fcsjax.io import jsonable

    c = res.spec.cond
    curves = {k: dict(file=cv.path, points=cv.n, x_column=cv.x_column, y_column=cv.y_column, unit=cv.y_unit,
                      polarity=res.polarity[k], sigma_si=res.sigma[k]) for k, cv in res.curves.items()}
    hyst = {k: dict(measured_ma=res.hysteresis_measured.get(k, 0.0) / MA,
                    fitted_ma=(float(res.estimates[res.names.index(f"hysteresis_{k}")]) / MA
                               if f"hysteresis_{k}" in res.names else None))
            for k in SWEPT if k in res.curves}
    out = dict(res.figures)
    out.update(
        figure_std_errors=res.figure_std_errors,
        figures_depend_on_unfitted=res.unfitted,
        parameters=res.parameters(),
        fixed_parameters={n: dict(value=v, unit=u) for n, (v, u) in res.fixed.items()},
        rms={k: res.rms[k] for k in res.curves},
        rms_units={k: res.curves[k].y_unit for k in res.curves},
        polarity={k: res.polarity[k] for k in res.curves},
        hysteresis=hyst,
        null_current_ma=-float(res.ehsv.null_bias) / MA,
        null_current_measured_ma=res.null_current_measured / MA,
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
    )
    return jsonable(out)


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
    si_x, si_y = _SPECS[kind][0].si_unit, _SPECS[kind][1].si_unit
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
    si_x, si_y = _SPECS[kind][0].si_unit, _SPECS[kind][1].si_unit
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
    ax.set_title(f"{_TITLES[kind]}: rms residual {res.rms[kind]:.3g} {c.y_unit}", fontsize="medium")
    axr.plot(x, yf - ym, ".", ms=1.5, color="C3", rasterized=True)
    axr.set_ylabel(f"residual [{c.y_unit}]", fontsize="small")
    axr.set_xlabel(f"{xname} [{xunit}]")
    axr.grid(True, lw=0.3)
    fig.savefig(path, format="png", dpi=100)


def parameter_file_text(res: ValveFit, base=None) -> str:
    """The params TOML: ``base`` (default: the defaults) with both actuators' EHSV the fitted one."""
    import equinox as eqx

    from fcsjax.params import Params, dumps, validate

    p = Params() if base is None else base
    p = eqx.tree_at(lambda t: (t.actuator_1.ehsv, t.actuator_2.ehsv), p, (res.ehsv, res.ehsv))
    validate(p)
    return ("# fitted by fcsjax fit-valve from the static curves "
            f"{', '.join(str(c.path) for c in res.curves.values())}: the parameter tree with both actuators' EHSV "
            "replaced by the fitted one\n" + dumps(p))


def write_outputs(out, res: ValveFit, base=None) -> list[str]:
    """Write every output into ``out`` (atomically: a temporary folder beside it, moved in at the end)."""
    import json
    import os
    import shutil
    import tempfile

    from fcsjax import io
    from fcsjax.cli import _move_into

    out = Path(out)
    report = result_json(res)
    toml = parameter_file_text(res, base)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.resolve().parent))
    names = ["valve_fit.json", "valve_parameters.toml"]
    try:
        (tmp / "valve_fit.json").write_text(json.dumps(report, indent=2, allow_nan=False) + "\n")
        (tmp / "valve_parameters.toml").write_text(toml)
        for k in res.curves:
            write_model_csv(tmp / f"{k}_model.csv", res, k)
            plot_curve(tmp / f"{k}.png", res, k)
            names += [f"{k}_model.csv", f"{k}.png"]
        os.chmod(tmp, 0o777 & ~io._umask())
        _move_into(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return names


# --------------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------------

_OPTIONS = ((FLOW_GAIN, "flow_gain"), (PRESSURE_GAIN, "pressure_gain"), (LEAKAGE, "leakage"), (FLOW_VS_DP, "flow_vs_dp"))


def add_parser(sub, common) -> None:
    """Register ``fit-valve`` on the argparse subparsers ``sub`` (``common``: the parent with --traceback)."""
    p = sub.add_parser(
        "fit-valve", parents=[common], help="fit the EHSV to its static bench curves (ARP490 acceptance tests)",
        description="Fit the servovalve's second-stage and pilot parameters to its static test curves (any subset) "
                    "and write DIR/valve_fit.json, the model curves (CSV), overlays (PNG) and valve_parameters.toml.",
    )
    p.add_argument("--flow-gain", metavar="F.csv", help="no-load flow versus current (columns current, flow)")
    p.add_argument("--pressure-gain", metavar="P.csv", help="blocked-port load pressure versus current")
    p.add_argument("--leakage", metavar="L.csv", help="blocked-port internal leakage versus current (tare included)")
    p.add_argument("--flow-vs-dp", metavar="D.csv", help="no-load flow at rated current versus valve pressure drop")
    p.add_argument("--supply-psi", type=float, required=True, help="supply pressure of the tests (psi)")
    p.add_argument("--return-psi", type=float, default=0.0, help="return pressure (psi, default 0)")
    p.add_argument("--flow-gain-dp-psi", type=float, default=1000.0,
                   help="valve pressure drop of the flow-gain test (psi, default 1000)")
    p.add_argument("--rated-current-ma", type=float, required=True, help="rated current (mA)")
    p.add_argument("--tare-leakage-lpm", type=float, default=0.0,
                   help="the bench's constant tare flow in the leakage curve (L/min, default 0)")
    p.add_argument("--linear-range-pct", type=float, default=50.0,
                   help="flow gain: the range about null, in %% of rated current (default 50)")
    p.add_argument("--rated-opening-mm", type=float, default=0.25,
                   help="spool opening at rated current, which fixes the static gain (mm, default 0.25)")
    p.add_argument("--fit-static-gain", action="store_true",
                   help="also fit the torque constant (only where the flow curve saturates at the spool stroke)")
    p.add_argument("--no-hysteresis", action="store_true", help="fit without the per-sweep hysteresis offset")
    p.add_argument("--parameters", metavar="P.toml", help="base parameter file (fixed EHSV values, fluid)")
    p.add_argument("--max-iterations", type=int, default=100, help="Levenberg-Marquardt iterations per pass")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created; files in it replaced)")
    p.set_defaults(func=run)


def conditions_from_args(args) -> Conditions:
    return Conditions(
        supply=args.supply_psi * PSI, rated_current=args.rated_current_ma * MA, flow_gain_dp=args.flow_gain_dp_psi * PSI,
        return_pressure=args.return_psi * PSI, tare=args.tare_leakage_lpm * LPM, linear_range=args.linear_range_pct / 100,
        rated_opening=args.rated_opening_mm * 1e-3, fit_static_gain=bool(args.fit_static_gain),
        hysteresis=not args.no_hysteresis)


def run(args) -> int:
    """``fcsjax fit-valve``: every input checked before any compiling; outputs written atomically."""
    from fcsjax.cli import PROG, _check_output_folder, enable_compilation_cache
    from fcsjax.params import Params, load

    out = Path(args.out)
    _check_output_folder(out, args.out)
    if args.max_iterations < 1:
        raise ValveDataError(f"--max-iterations must be at least 1, got {args.max_iterations}")
    base = load(args.parameters) if args.parameters else Params()
    cond = conditions_from_args(args)
    cond.check(float(base.actuator_1.ehsv.spool_stroke))
    files = {k: getattr(args, a) for k, a in _OPTIONS if getattr(args, a) is not None}
    if not files:
        raise ValveDataError("no curve given: name at least one of --flow-gain, --pressure-gain, --leakage, --flow-vs-dp")
    curves = {k: read_curve(f, k) for k, f in files.items()}
    for k in (FLOW_GAIN, PRESSURE_GAIN):
        if k in curves:
            polarity(curves[k])
    n = sum(c.n for c in curves.values())
    print(f"{PROG}: fit-valve: {len(curves)} curve(s) ({', '.join(curves)}), {n} points", flush=True)

    enable_compilation_cache()
    progress = lambda it, cost: print(f"{PROG}: fit-valve: iteration {it} cost {cost:.4e}", flush=True)  # noqa: E731
    res = fit_valve(curves, cond, ehsv=base.actuator_1.ehsv, fluid=base.actuator_1.fluid,
                    max_iterations=args.max_iterations, progress=progress)
    if not (np.all(np.isfinite(res.estimates)) and np.isfinite(res.cost_final)):
        raise RuntimeError(f"the valve fit failed: {res.stopped} (final cost {res.cost_final:g})")
    names = write_outputs(out, res, base)
    f = res.figures
    print(f"{PROG}: fit-valve: flow gain {f['flow_gain_lpm_per_ma']:.4g} L/min/mA, rated flow {f['rated_flow_lpm']:.4g} "
          f"L/min, null leakage {f['null_leakage_lpm']:.4g} L/min, pressure gain {f['pressure_gain_bar_per_ma']:.4g} "
          "bar/mA")
    for name, entry in res.parameters().items():
        print(f"{PROG}: fit-valve: {name} = {entry['estimate']:.6g} +- {entry['std_error']:.3g} {entry['unit']}")
    for k, v in res.rms.items():
        print(f"{PROG}: fit-valve: rms {k} {v:.4g} {res.curves[k].y_unit}")
    state = "converged" if res.converged else "NOT converged"
    print(f"{PROG}: fit-valve: {state} after {res.iterations} iterations ({res.stopped}), {res.wall_s:.1f} s")
    for line in res.identifiability:
        print(f"{PROG}: fit-valve: identifiability: {line}")
    print(f"{PROG}: wrote {out}/{', '.join(names)}")
    return 0
