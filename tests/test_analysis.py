"""Step metrics, sine fits and frequency-response analyses against closed-form responses.

Every reference value is analytic (first- and second-order responses, a rate-limited ramp, delays and
integrating loops); tolerances follow from the sampling, as noted at each test.
"""

import math

import numpy as np
import pytest

from fcsjax.analysis import (
    Margins,
    StepMetrics,
    bandwidth,
    bode,
    frequency_response_from_sines,
    margins,
    resonance,
    sine_fit,
    step_metrics,
)

DT = 1e-5  # s: step-response sampling
T_STEP = 0.1  # s


def first_order(t, amplitude, tau, initial=0.0):
    """``initial + amplitude (1 - exp(-(t - T_STEP) / tau))`` after the step, ``initial`` before."""
    return initial + amplitude * -np.expm1(-np.clip(t - T_STEP, 0.0, None) / tau)


def second_order(t, final, zeta, wn):
    """Unit-gain underdamped second-order step response to ``final``, stepping at T_STEP."""
    x = np.clip(t - T_STEP, 0.0, None)
    wd = wn * math.sqrt(1 - zeta**2)
    return final * (1 - np.exp(-zeta * wn * x) * (np.cos(wd * x) + zeta / math.sqrt(1 - zeta**2) * np.sin(wd * x)))


# ---------------------------------------------------------------------------------------------------
# Step metrics
# ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("amplitude, initial", [(15.0, 0.0), (-25.0, 5.0)])
def test_first_order_lag(amplitude, initial):
    tau = 0.05
    t = np.arange(0.0, T_STEP + 20 * tau, DT)  # the last 5 % lies beyond 19 tau: final = A within e^-19
    y = first_order(t, amplitude, tau, initial)
    m = step_metrics(t, y, t_step=T_STEP, command=initial + amplitude)
    # Linear interpolation of exp(-t/tau) between samples errs by at most dt^2 / (8 tau) ~ 3e-10 s in
    # a crossing time; the default final value errs by ~e^-19 |A|, which moves ts, where the response
    # creeps at 0.02 |A| / tau, by e^-19 tau / 0.02 ~ 1.4e-8 s.
    tol = 1e-7
    assert m.td_s == pytest.approx(tau * math.log(2), abs=tol)
    assert m.tr1_s == pytest.approx(tau * math.log(10 / 9), abs=tol)
    assert m.tr2_s == pytest.approx(tau * math.log(10), abs=tol)
    assert m.ts_s == pytest.approx(tau * math.log(50), abs=tol)
    assert m.rate_deg_s == pytest.approx(0.8 * abs(amplitude) / (tau * math.log(9)), rel=1e-6)
    assert m.delay_s == pytest.approx(tau * (math.log(2) - 0.5 * math.log(9) / 0.8), abs=tol)
    assert m.final_deg == pytest.approx(initial + amplitude, abs=1e-6)
    assert m.peak_deg == pytest.approx(m.final_deg, abs=1e-6)  # monotone: the peak is the last sample
    assert abs(m.mp_percent) < 1e-6
    assert m.ess_deg < 1e-6


def test_first_order_lag_on_a_non_uniform_grid():
    tau, amplitude = 0.05, 15.0
    rng = np.random.default_rng(0)
    t = np.concatenate(([0.0], np.cumsum(rng.uniform(2e-4, 2e-3, 1200))))  # ~1.3 s, dt up to 2 ms
    t = np.union1d(t, [T_STEP])  # a sample on the step, as the simulator steps onto jump times
    m = step_metrics(t, first_order(t, amplitude, tau), t_step=T_STEP, command=amplitude)
    # Crossing-time error of linear interpolation: dt^2/8 |y''| / |y'| = dt^2 / (8 tau) = 1e-5 s at dt = 2 ms.
    tol = 1e-5
    assert m.td_s == pytest.approx(tau * math.log(2), abs=tol)
    assert m.tr1_s == pytest.approx(tau * math.log(10 / 9), abs=tol)
    assert m.tr2_s == pytest.approx(tau * math.log(10), abs=tol)
    assert m.ts_s == pytest.approx(tau * math.log(50), abs=tol)


def test_underdamped_second_order():
    zeta, wn = 0.3, 20.0
    wd = wn * math.sqrt(1 - zeta**2)
    t = np.arange(0.0, 3.0, DT)  # e^(-zeta wn 2.75 s) ~ 1e-7: settled
    y = second_order(t, 1.0, zeta, wn)
    m = step_metrics(t, y, t_step=T_STEP, command=1.0)
    # The sampled maximum lies within dt/2 of the true peak, where the response is flat to second
    # order: |y''| dt^2 / 8 ~ 1e-8 in value.
    assert m.tp_s == pytest.approx(math.pi / wd, abs=DT)
    assert m.mp_percent == pytest.approx(100 * math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2)), abs=1e-5)
    assert m.final_deg == pytest.approx(1.0, abs=1e-6)
    # Brute force on the same samples: the first sample after which every sample stays in the band.
    inside = np.abs(y - m.final_deg) <= 0.02
    stays = np.flip(np.logical_and.accumulate(np.flip(inside)))
    ts_brute = t[np.argmax(stays)] - T_STEP
    assert ts_brute - DT <= m.ts_s <= ts_brute
    # Envelope bound: |y - 1| = e^(-zeta wn t) |sin(.)| / sqrt(1 - zeta^2) touches its envelope once every
    # half period, so the last exit lies within half a damped period before the envelope's exit.
    ts_envelope = math.log(1 / (0.02 * math.sqrt(1 - zeta**2))) / (zeta * wn)
    assert ts_envelope - math.pi / wd < m.ts_s <= ts_envelope


def test_rate_limited_ramp_with_delay():
    amplitude, rate, delay = 15.0, 40.0, 0.022
    t = np.arange(0.0, 1.0, DT)
    y = np.clip(rate * (t - T_STEP - delay), 0.0, amplitude)
    m = step_metrics(t, y, t_step=T_STEP, command=amplitude)
    # Linear interpolation is exact on the ramp; only rounding remains.
    assert m.delay_s == pytest.approx(delay, abs=1e-9)
    assert m.rate_deg_s == pytest.approx(rate, rel=1e-9)
    assert m.td_s == pytest.approx(delay + amplitude / (2 * rate), abs=1e-9)
    assert m.ts_s == pytest.approx(delay + 0.98 * amplitude / rate, abs=1e-9)
    assert m.mp_percent == pytest.approx(0.0, abs=1e-12)


def test_loaded_response_stops_short_of_the_command():
    # An opposing load: the response peaks at 14.97 deg and settles at 14.894 deg on a 15 deg command.
    final, peak, command = 14.894, 14.97, 15.0
    log_ratio = math.log((peak - final) / final)  # overshoot of the response's own final value
    zeta = -log_ratio / math.sqrt(math.pi**2 + log_ratio**2)
    t = np.arange(0.0, 1.0, DT)
    m = step_metrics(t, second_order(t, final, zeta, 40.0), t_step=T_STEP, command=command)
    assert m.final_deg == pytest.approx(final, abs=1e-9)
    assert m.peak_deg == pytest.approx(peak, abs=1e-8)  # sampled peak: flat to |y''| dt^2 / 8 ~ 1e-9
    assert m.mp_percent == pytest.approx(-0.2, abs=1e-6)
    assert m.ess_deg == pytest.approx(0.106, abs=1e-9)


def test_paper_delay_reading():
    # +15 deg, Td = 0.208 s, 40.4 deg/s: delay 0.022 s. A ramp at 40.4 deg/s delayed 0.0224 s reproduces it.
    amplitude, rate = 15.0, 40.4
    delay = 0.208 - 0.5 * amplitude / rate
    t = np.arange(0.0, 1.5, DT)
    m = step_metrics(t, np.clip(rate * (t - T_STEP - delay), 0.0, amplitude), t_step=T_STEP, command=amplitude)
    assert m.td_s == pytest.approx(0.208, abs=1e-9)
    assert round(m.delay_s, 3) == 0.022


def test_explicit_initial_and_final_and_to_dict():
    t = np.arange(0.0, 1.0, 1e-3)
    y = first_order(t, 10.0, 0.05, initial=2.0)
    m = step_metrics(t, y, t_step=T_STEP, command=12.0, initial=2.0, final=12.0)
    assert isinstance(m, StepMetrics)
    d = m.to_dict()
    assert list(d) == [
        "td_s", "tr1_s", "tr2_s", "tp_s", "ts_s", "mp_percent", "ess_deg", "rate_deg_s", "delay_s", "final_deg",
        "peak_deg",
    ]  # fmt: skip
    assert all(type(v) is float for v in d.values())
    assert d["final_deg"] == 12.0 and d["ess_deg"] == 0.0
    assert d["td_s"] == pytest.approx(0.05 * math.log(2), abs=3e-6)  # dt^2 / (8 tau) = 2.5e-6 s


def test_never_reaches_ninety_percent():
    tau = 0.05
    t = np.arange(0.0, T_STEP + 2 * tau, DT)  # stops at 86 % of the way
    y = first_order(t, 15.0, tau)
    with pytest.raises(ValueError, match="never reaches 90 % of its final value"):
        step_metrics(t, y, t_step=T_STEP, command=15.0, final=15.0)


def test_does_not_settle():
    tau = 0.05
    t = np.arange(0.0, T_STEP + 3 * tau, DT)  # 95 %: past 90 %, short of the 2 % band
    with pytest.raises(ValueError, match="does not settle"):
        step_metrics(t, first_order(t, 15.0, tau), t_step=T_STEP, command=15.0, final=15.0)


def test_no_change_is_refused():
    t = np.arange(0.0, 1.0, 1e-3)
    with pytest.raises(ValueError, match="does not change"):
        step_metrics(t, np.full_like(t, 3.0), t_step=T_STEP, command=15.0)


# ---------------------------------------------------------------------------------------------------
# Sine fits
# ---------------------------------------------------------------------------------------------------


def test_sine_fit_with_noise_and_drift():
    rng = np.random.default_rng(1)
    frequency, amplitude, phase, offset, drift, sigma = 3.0, 2.5, 0.7, 1.2, 0.3, 0.05
    t = np.arange(0.0, 2.0, 1e-3)  # 2000 samples; fit window [0.5, 1.9]: 1401 samples, mid 1.2 s
    y = offset + drift * (t - 1.2) + amplitude * np.sin(2 * np.pi * frequency * t + phase)
    y += sigma * rng.standard_normal(t.size)
    y[t < 0.5] += 5.0  # a start-up transient the window leaves out
    fit = sine_fit(t, y, frequency, window=(0.5, 1.9))
    # Least-squares standard errors: sigma sqrt(2 / N) ~ 1.9e-3 in amplitude, /A in phase; 5 sigma bounds.
    se = sigma * math.sqrt(2 / 1401)
    assert fit.amplitude == pytest.approx(amplitude, abs=5 * se)
    assert fit.phase_rad == pytest.approx(phase, abs=5 * se / amplitude)
    assert fit.offset == pytest.approx(offset, abs=5 * sigma / math.sqrt(1401))
    assert fit.residual_rms == pytest.approx(sigma, rel=0.1)


def test_sine_fit_absorbs_a_drift_exactly():
    # Over a non-integer number of periods a drift leaks into a fit on [sin, cos, 1] alone; with the
    # drift regressor, noise-free data are fitted exactly.
    t = np.arange(0.0, 1.37, 1e-3)
    y = 0.5 + 2.0 * t + 1.5 * np.sin(2 * np.pi * 2.0 * t - 1.0)
    fit = sine_fit(t, y, 2.0)
    assert fit.amplitude == pytest.approx(1.5, abs=1e-10)
    assert fit.phase_rad == pytest.approx(-1.0, abs=1e-10)
    assert fit.offset == pytest.approx(0.5 + 2.0 * 0.5 * t[-1], abs=1e-10)  # the level at mid-record
    assert fit.residual_rms < 1e-10


def test_frequency_response_of_gain_and_delay():
    frequency, gain, delay = 4.0, 0.6, 0.013
    t = np.arange(0.0, 2.0, 5e-4)
    u = 0.3 + np.sin(2 * np.pi * frequency * t)
    y = -1.0 + gain * np.sin(2 * np.pi * frequency * (t - delay)) + 0.05 * t
    y[t < 0.25] = 0.0  # output transient outside the window
    h = frequency_response_from_sines(t, u, y, frequency, window=(0.25, 2.0))
    assert isinstance(h, complex)
    assert h == pytest.approx(gain * np.exp(-2j * np.pi * frequency * delay), abs=1e-12)


# ---------------------------------------------------------------------------------------------------
# Frequency responses
# ---------------------------------------------------------------------------------------------------

F = np.logspace(-3, 3, 6001)  # Hz: 1000 points a decade, spacing dx = ln(10) / 1000 = 2.3e-3 in ln f
S = 2j * np.pi * F
# Linear interpolation in ln f errs by <= dx^2 / 8 |v''| ~ 7e-7 |v''| on a value (dB, deg): 1e-5 at
# the curvatures below (|v''| of a few dB or tens of deg per ln-unit squared); frequencies to ~1e-6.


def test_bode_unwraps_and_starts_in_the_principal_interval():
    delay = 0.01
    mag_db, phase = bode(np.exp(-S * delay) * 2.0)
    assert mag_db == pytest.approx(np.full(F.size, 20 * math.log10(2.0)), abs=1e-12)
    assert phase == pytest.approx(-360.0 * F * delay, abs=1e-9)  # continuous well past -180 deg
    # np.angle gives -180 for a negative-zero imaginary part: shifted to +180, and the rest with it.
    assert bode(np.array([complex(-1.0, -0.0), 1j]))[1] == pytest.approx([180.0, 90.0])


def test_margins_of_integrator_with_delay():
    gain, delay = 10.0, 0.02  # rad/s, s
    m = margins(F, gain * np.exp(-S * delay) / S)
    assert isinstance(m, Margins)
    wp = math.pi / (2 * delay)  # -90 deg - w d = -180 deg
    assert m.gain_crossover_hz == pytest.approx(gain / (2 * math.pi), rel=1e-9)  # |L| dB linear in ln f
    assert m.phase_margin_deg == pytest.approx(90.0 - math.degrees(gain * delay), abs=1e-4)
    assert m.phase_crossover_hz == pytest.approx(wp / (2 * math.pi), rel=1e-5)
    assert m.gain_margin_db == pytest.approx(-20 * math.log10(gain / wp), abs=1e-4)


def test_margins_of_third_order_loop():
    gain, a, b = 20.0, 10.0, 50.0  # K / (s (1 + s/a) (1 + s/b)), rad/s
    m = margins(F, gain / (S * (1 + S / a) * (1 + S / b)))
    # |L(jw)| = K  <=>  x (1 + x/a^2) (1 + x/b^2) = K^2 with x = w^2: one positive real root.
    roots = np.roots([1 / (a * b) ** 2, 1 / a**2 + 1 / b**2, 1.0, -(gain**2)])
    wc = math.sqrt(max(r.real for r in roots if abs(r.imag) < 1e-12))
    assert m.gain_crossover_hz == pytest.approx(wc / (2 * math.pi), rel=1e-5)
    assert m.phase_margin_deg == pytest.approx(90.0 - math.degrees(math.atan(wc / a) + math.atan(wc / b)), abs=1e-4)
    # atan(w/a) + atan(w/b) = 90 deg at w = sqrt(a b), where |L| = K / (a + b).
    assert m.phase_crossover_hz == pytest.approx(math.sqrt(a * b) / (2 * math.pi), rel=1e-5)
    assert m.gain_margin_db == pytest.approx(20 * math.log10((a + b) / gain), abs=1e-4)


def test_margins_are_nan_without_crossings():
    m = margins(F, 0.5 / (1 + S / 10.0))  # |L| < 1 everywhere, phase above -90 deg
    assert all(math.isnan(v) for v in (m.gain_margin_db, m.phase_crossover_hz, m.phase_margin_deg, m.gain_crossover_hz))


def test_bandwidth_first_order():
    wc = 2 * math.pi * 5.0
    h = 1 / (1 + S / wc)
    assert bandwidth(F, h, db=-10 * math.log10(2)) == pytest.approx(5.0, rel=1e-5)  # half power at wc
    assert bandwidth(F, h) == pytest.approx(5.0 * math.sqrt(10**0.3 - 1), rel=1e-5)  # -3.000 dB
    assert math.isnan(bandwidth(F[:1000], h[:1000]))  # the band stops at 1 Hz


@pytest.mark.parametrize("zeta", [0.3, 0.7])
def test_bandwidth_second_order(zeta):
    wn = 2 * math.pi * 8.0
    h = wn**2 / (S**2 + 2 * zeta * wn * S + wn**2)
    # |h|^2 = g^2 at r = w/wn with r^4 + (4 zeta^2 - 2) r^2 + 1 - 1/g^2 = 0.
    inv_g2 = 10 ** (3.0 / 10)
    r2 = 1 - 2 * zeta**2 + math.sqrt((1 - 2 * zeta**2) ** 2 - 1 + inv_g2)
    assert bandwidth(F, h) == pytest.approx(8.0 * math.sqrt(r2), rel=1e-5)


def test_resonance_of_lightly_damped_second_order():
    zeta, fn = 0.1, 5.0
    wn = 2 * math.pi * fn
    f = np.logspace(-2, 3, 501)  # a coarse 100 points a decade: 2.3 % steps across a peak 20 % wide
    s = 2j * np.pi * f
    h = wn**2 / (s**2 + 2 * zeta * wn * s + wn**2)
    peak_hz, peak_db = resonance(f, h)
    expected_hz = fn * math.sqrt(1 - 2 * zeta**2)
    expected_db = -20 * math.log10(2 * zeta * math.sqrt(1 - zeta**2))
    # The parabola is exact on a quadratic; its error is the peak's cubic term, small against the grid
    # step: measured 2.5e-4 in frequency and 6e-3 dB, where the nearest sample is 1 % and 0.05 dB off.
    assert peak_hz == pytest.approx(expected_hz, rel=1e-3)
    assert peak_db == pytest.approx(expected_db, abs=1e-2)
    k = int(np.argmax(np.abs(h)))
    assert f[k] != pytest.approx(expected_hz, rel=1e-3)  # so the refinement is what passes the checks
    assert 20 * math.log10(abs(h[k] / h[0])) != pytest.approx(expected_db, abs=1e-2)


def test_resonance_without_interior_peak_is_the_first_sample():
    h = 1 / (1 + S / 10.0)
    assert resonance(F, h) == (F[0], 0.0)
