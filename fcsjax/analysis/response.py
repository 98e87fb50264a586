"""Analyses of a time history or a frequency response, simulated or measured.

Plain numpy: every function accepts array-likes (numpy or jax arrays, lists), converts them with
``np.asarray`` and returns Python floats, frozen dataclasses or numpy arrays. Times are in s,
frequencies in Hz, angles in whatever unit the caller's signal uses (deg in the names below).

Step response, :func:`step_metrics`
    With ``initial`` the value before the step, ``final`` the settled value and ``D = final - initial``
    the response's own change, every time is measured from the step instant ``t_step``; a level
    ``initial + p D`` is "reached" when the response first crosses it in the direction of ``D``
    (linear interpolation between samples, so negative steps and non-uniform sampling work).

    ========== ==========================================================================
    td         delay time: first crossing of 50 % of D
    tr1, tr2   first crossings of 10 % and 90 % of D
    tp, peak   time and value of the extreme of the response in the direction of D
    ts         settling time: last (interpolated) exit from ``final +- band |D|``
    Mp         ``100 (peak - command) / (command - initial)``: overshoot of the *command*, so a
               loaded response that stops short of the command has a negative Mp
    ess        ``|command - final|``
    rate       ``0.8 |D| / (tr2 - tr1)``, the 10-90 % rate
    delay      ``td - 0.5 |D| / rate``, the pure delay of a rate-limited step (a ramp at ``rate``
               starting ``delay`` after the step passes 50 % at ``td``)
    ========== ==========================================================================

Sine fitting, :func:`sine_fit` and :func:`frequency_response_from_sines`
    Linear least squares of ``y`` on ``[sin(2 pi f t), cos(2 pi f t), 1, t - t_mid]``: the response
    is ``offset + A sin(2 pi f t + phase)`` plus a linear drift, the drift absorbed (not reported) so
    that a slowly wandering offset does not bias the amplitude and phase. ``offset`` is the level at
    the middle ``t_mid`` of the fitted samples; the phase is referred to ``t = 0`` of the time axis.
    The frequency response of ``y`` to ``u`` is the ratio of their fitted phasors ``A e^{j phase}``.

Frequency responses, :func:`bode`, :func:`margins`, :func:`bandwidth`, :func:`resonance`
    ``f`` increasing in Hz, ``h`` complex. Phases are unwrapped with the first point in (-180, 180].
    Margins take the open loop ``L`` of a negative-feedback loop (closed loop ``L / (1 + L)``): the
    gain crossover is the first fall of ``|L|`` through 0 dB, ``PM = 180 + phase(L)`` there; the
    phase crossover is the first fall of the unwrapped phase through -180 deg, ``GM = -|L|_dB`` there.
    Every crossing is interpolated linearly in ``log f`` (on dB and deg); ``nan`` marks a crossing
    that the sampled band does not contain.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

# ---------------------------------------------------------------------------------------------------
# Step response
# ---------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StepMetrics:
    """Step-response figures; times in s measured from the step, angles in deg (see the module doc)."""

    td_s: float
    tr1_s: float
    tr2_s: float
    tp_s: float
    ts_s: float
    mp_percent: float
    ess_deg: float
    rate_deg_s: float
    delay_s: float
    final_deg: float
    peak_deg: float

    def to_dict(self) -> dict[str, float]:
        """The figures as a ``{field name: value}`` dict."""
        return dataclasses.asdict(self)


def _time_history(t: ArrayLike, y: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """``t`` and ``y`` as float arrays, checked to be 1-D, of one length and ``t`` strictly increasing."""
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    if t.ndim != 1 or t.shape != y.shape or t.size < 2:
        raise ValueError(f"t and y must be 1-D arrays of one length >= 2, got shapes {t.shape} and {y.shape}")
    if np.any(np.diff(t) <= 0):
        raise ValueError("t must be strictly increasing")
    return t, y


def _first_rise(tau: np.ndarray, z: np.ndarray, level: float) -> float | None:
    """First time at which ``z`` rises to ``level``, interpolated between samples; None if it never does."""
    reached = np.flatnonzero(z >= level)
    if reached.size == 0:
        return None
    k = reached[0]
    if k == 0:
        return float(tau[0])
    return float(np.interp(level, z[k - 1 : k + 1], tau[k - 1 : k + 1]))


def _settling_time(tau: np.ndarray, y: np.ndarray, final: float, half_width: float) -> float:
    """Last (interpolated) time at which ``y`` leaves ``final +- half_width`` for good."""
    outside = np.flatnonzero(np.abs(y - final) > half_width)
    if outside.size == 0:
        return float(tau[0])
    k = outside[-1]
    if k == y.size - 1:
        raise ValueError("the response does not settle inside its band before the record ends")
    edge = final + math.copysign(half_width, y[k] - final)
    return float(tau[k] + (edge - y[k]) / (y[k + 1] - y[k]) * (tau[k + 1] - tau[k]))


def step_metrics(
    t: ArrayLike,
    y: ArrayLike,
    *,
    t_step: float,
    command: float,
    initial: float | None = None,
    final: float | None = None,
    band: float = 0.02,
    final_window: float = 0.05,
) -> StepMetrics:
    """Delay, rise, peak and settling figures of a step response (definitions in the module doc).

    ``t`` (s, strictly increasing, may be non-uniform) and ``y`` (deg) are the record; ``t_step`` the
    instant the command steps, inside the record; ``command`` the commanded final value. ``initial``
    defaults to ``y`` interpolated at ``t_step``; ``final`` to the mean of the samples in the last
    ``final_window`` fraction of the record's duration (the last sample at least). ``band`` is the
    settling band's half width as a fraction of ``|final - initial|``. Raises ValueError when the
    response does not change, does not reach 10, 50 or 90 % of its change, or does not settle.
    """
    t, y = _time_history(t, y)
    if not t[0] <= t_step < t[-1]:
        raise ValueError(f"t_step = {t_step} s lies outside the record [{t[0]}, {t[-1]}) s")
    if not 0.0 < final_window <= 1.0:
        raise ValueError(f"final_window must lie in (0, 1], got {final_window}")
    if initial is None:
        initial = float(np.interp(t_step, t, y))
    if final is None:
        final = float(np.mean(y[t >= t[-1] - final_window * (t[-1] - t[0])]))
    change = final - initial
    if change == 0.0:
        raise ValueError("the response does not change: final equals initial")
    if command == initial:
        raise ValueError("the command equals the initial value: the overshoot is undefined")

    after = t > t_step
    tau = np.concatenate(([0.0], t[after] - t_step))
    ys = np.concatenate(([np.interp(t_step, t, y)], y[after]))
    progress = (ys - initial) / change  # 0 at initial, 1 at final, whatever the sign of the step

    crossings = {}
    for percent in (10, 50, 90):
        crossing = _first_rise(tau, progress, percent / 100)
        if crossing is None:
            raise ValueError(f"the response never reaches {percent} % of its final value")
        crossings[percent] = crossing
    tr1, td, tr2 = crossings[10], crossings[50], crossings[90]

    k_peak = int(np.argmax(progress))
    peak = float(ys[k_peak])
    rate = 0.8 * abs(change) / (tr2 - tr1) if tr2 > tr1 else math.inf
    return StepMetrics(
        td_s=td,
        tr1_s=tr1,
        tr2_s=tr2,
        tp_s=float(tau[k_peak]),
        ts_s=_settling_time(tau, ys, final, band * abs(change)),
        mp_percent=100.0 * (peak - command) / (command - initial),
        ess_deg=abs(command - final),
        rate_deg_s=rate,
        delay_s=td - 0.5 * abs(change) / rate,
        final_deg=final,
        peak_deg=peak,
    )


# ---------------------------------------------------------------------------------------------------
# Sine fitting
# ---------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SineFit:
    """``y ~ offset + amplitude sin(2 pi f t + phase_rad)`` (+ an unreported drift); rms of the residual."""

    amplitude: float
    phase_rad: float
    offset: float
    residual_rms: float


def sine_fit(
    t: ArrayLike, y: ArrayLike, frequency: float, *, window: tuple[float, float] | None = None
) -> SineFit:
    """Least-squares sine of known ``frequency`` (Hz) in ``y(t)``, over the samples in ``window``.

    Regressors ``[sin, cos, 1, t - t_mid]``; ``offset`` is the level at ``t_mid``, the middle of the
    fitted samples; ``amplitude >= 0``; ``phase_rad`` in (-pi, pi], referred to ``t = 0``.
    ``window = (t_start, t_end)`` keeps the samples with ``t_start <= t <= t_end`` (default: all).
    """
    t, y = _time_history(t, y)
    if window is not None:
        keep = (t >= window[0]) & (t <= window[1])
        t, y = t[keep], y[keep]
    if t.size < 4:
        raise ValueError(f"a sine fit needs at least 4 samples, the window holds {t.size}")
    wt = 2.0 * np.pi * frequency * t
    regressors = np.column_stack([np.sin(wt), np.cos(wt), np.ones_like(t), t - 0.5 * (t[0] + t[-1])])
    coef, *_ = np.linalg.lstsq(regressors, y, rcond=None)
    residual = y - regressors @ coef
    return SineFit(
        amplitude=float(np.hypot(coef[0], coef[1])),
        phase_rad=float(np.arctan2(coef[1], coef[0])),
        offset=float(coef[2]),
        residual_rms=float(np.sqrt(np.mean(residual**2))),
    )


def frequency_response_from_sines(
    t: ArrayLike, u: ArrayLike, y: ArrayLike, frequency: float, *, window: tuple[float, float] | None = None
) -> complex:
    """Ratio of the fitted phasors of output ``y`` and input ``u`` at ``frequency``: gain ``abs``, phase ``angle``."""
    fit_u = sine_fit(t, u, frequency, window=window)
    fit_y = sine_fit(t, y, frequency, window=window)
    if fit_u.amplitude == 0.0:
        raise ValueError("the input has no component at this frequency")
    return complex(fit_y.amplitude / fit_u.amplitude * np.exp(1j * (fit_y.phase_rad - fit_u.phase_rad)))


# ---------------------------------------------------------------------------------------------------
# Frequency responses
# ---------------------------------------------------------------------------------------------------


def _frequency_response(f: ArrayLike, h: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """``f`` and ``h`` as arrays, checked: 1-D, one length, ``f`` positive and strictly increasing."""
    f = np.asarray(f, dtype=float)
    h = np.asarray(h, dtype=complex)
    if f.ndim != 1 or f.shape != h.shape or f.size < 2:
        raise ValueError(f"f and h must be 1-D arrays of one length >= 2, got shapes {f.shape} and {h.shape}")
    if f[0] <= 0 or np.any(np.diff(f) <= 0):
        raise ValueError("f must be positive and strictly increasing")
    return f, h


def _first_fall(v: np.ndarray, level: float) -> tuple[int, float] | None:
    """``(k, s)``: ``v`` first falls through ``level`` at fraction ``s`` of the way from sample k to k + 1."""
    falls = np.flatnonzero((v[:-1] >= level) & (v[1:] < level))
    if falls.size == 0:
        return None
    k = int(falls[0])
    return k, float((v[k] - level) / (v[k] - v[k + 1]))


def _at(f: np.ndarray, v: np.ndarray, k: int, s: float) -> tuple[float, float]:
    """Frequency and value of ``v`` at fraction ``s`` of the way from sample k to k + 1, linear in log f."""
    return float(f[k] * (f[k + 1] / f[k]) ** s), float(v[k] + s * (v[k + 1] - v[k]))


def bode(h: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """``(magnitude in dB, phase in deg)`` of ``h``, the phase unwrapped with its first point in (-180, 180]."""
    h = np.asarray(h, dtype=complex)
    phase = np.degrees(np.unwrap(np.angle(h)))
    phase -= 360.0 * np.ceil((phase[0] - 180.0) / 360.0)
    return 20.0 * np.log10(np.abs(h)), phase


@dataclass(frozen=True)
class Margins:
    """Stability margins of an open loop; ``nan`` where the sampled band holds no crossover."""

    gain_margin_db: float
    phase_crossover_hz: float
    phase_margin_deg: float
    gain_crossover_hz: float


def margins(f: ArrayLike, loop: ArrayLike) -> Margins:
    """Gain and phase margins of the open loop ``loop`` sampled at ``f`` (Hz), negative feedback."""
    f, loop = _frequency_response(f, loop)
    mag_db, phase = bode(loop)
    gain_crossover_hz = phase_margin_deg = phase_crossover_hz = gain_margin_db = math.nan
    gain_crossing = _first_fall(mag_db, 0.0)
    if gain_crossing is not None:
        gain_crossover_hz, phase_at = _at(f, phase, *gain_crossing)
        phase_margin_deg = 180.0 + phase_at
    phase_crossing = _first_fall(phase, -180.0)
    if phase_crossing is not None:
        phase_crossover_hz, mag_at = _at(f, mag_db, *phase_crossing)
        gain_margin_db = -mag_at
    return Margins(gain_margin_db, phase_crossover_hz, phase_margin_deg, gain_crossover_hz)


def _relative_db(h: np.ndarray) -> np.ndarray:
    """``20 log10 |h / h[0]|``."""
    return 20.0 * np.log10(np.abs(h / h[0]))


def bandwidth(f: ArrayLike, h: ArrayLike, *, db: float = -3.0) -> float:
    """First frequency (Hz, log-interpolated) where ``|h / h[0]|`` falls below ``db`` dB; nan if never."""
    f, h = _frequency_response(f, h)
    rel = _relative_db(h)
    crossing = _first_fall(rel, db)
    return math.nan if crossing is None else _at(f, rel, *crossing)[0]


def resonance(f: ArrayLike, h: ArrayLike) -> tuple[float, float]:
    """``(peak_hz, peak_db)``: the maximum of ``|h / h[0]|`` in dB, refined by a parabola in ``log f``.

    The parabola passes through the largest sample and its two neighbours; a maximum at either end
    of the band (no interior peak) is returned as sampled.
    """
    f, h = _frequency_response(f, h)
    rel = _relative_db(h)
    k = int(np.argmax(rel))
    if 0 < k < f.size - 1:
        x = np.log(f[k - 1 : k + 2] / f[k])
        a, b, c = np.polyfit(x, rel[k - 1 : k + 2], 2)
        if a < 0:
            return float(f[k] * np.exp(-b / (2 * a))), float(c - b * b / (4 * a))
    return float(f[k]), float(rel[k])
