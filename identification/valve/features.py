"""What the valve's curves say directly (numpy, no model): the sweeps' directions, the polarity, the
null and the hysteresis, the leakage peak: the fit's starting values and its checks."""

from __future__ import annotations

import numpy as np

from identification.valve.curves import Curve, ValveDataError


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


def flow_one_sided(curve: Curve, share: float = 0.1) -> bool:
    """Whether a flow-gain curve lies on one side of null: its flow of one sign only, the other sign's
    largest flow under ``share`` of the first's (noise about zero flow does not count as the other side)."""
    pos, neg = max(float(np.max(curve.y)), 0.0), max(float(-np.min(curve.y)), 0.0)
    return min(pos, neg) < share * max(pos, neg)


def pressure_through_null(curve: Curve, supply: float, fraction: float = 0.4) -> bool:
    """Whether a pressure-gain curve passes through null: its load pressure reaches both -``fraction``
    and +``fraction`` of the supply (ARP490's pressure gain is the slope between those two points)."""
    return float(np.min(curve.y)) <= -fraction * supply and float(np.max(curve.y)) >= fraction * supply


def leakage_without_peak(curve: Curve, direction) -> str | None:
    """Why an internal-leakage curve shows no null peak (None where it does): the smoothed leakage must
    rise above its floor by more than ten times the point-to-point noise, to a maximum more than 5 % of
    the current range from either end. A curve measured on one side of null either stays flat (far
    from null) or rises to its current nearest null."""
    i_peak, peak, floor, _ = leakage_peak(curve, direction)
    lo, hi = float(np.min(curve.x)), float(np.max(curve.x))
    d = np.diff(curve.y)
    noise = 1.4826 * float(np.median(np.abs(d - np.median(d)))) / np.sqrt(2.0)
    if not peak - floor > 10.0 * noise:
        return "stays flat (no peak above its noise)"
    if i_peak <= lo + 0.05 * (hi - lo):
        return "rises to its lowest current"
    if i_peak >= hi - 0.05 * (hi - lo):
        return "rises to its highest current"
    return None


# --------------------------------------------------------------------------------------------------
