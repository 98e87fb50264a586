"""The flight-control-computer lane (``fcsjax.physics.fcc``) on known sequences.

Every expected value is computed here by plain Python/numpy from the equations in the docstrings of
``fcsjax.physics.fcc`` (quantiser, rate limiter, discrete PID, lane signal order), never by the function under
test; where a value can be written down by hand (a ramp of 0.07 rad per sample, 0.49 lsb -> 0) it is.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fcsjax.physics import fcc
from fcsjax.physics.params import Controller, as_arrays, stack

DEG = math.pi / 180.0
MM = 1e-3
T = 1e-3  # s, the default 1 kHz lane


# --------------------------------------------------------------------------------------------------
# Plain-Python references of the documented equations
# --------------------------------------------------------------------------------------------------


def q_ref(x, full_scale, bits):
    """Mid-tread quantiser: lsb * round(x / lsb) after clipping to [-fs, fs - lsb]."""
    lsb = 2.0 * full_scale / 2.0**bits
    xc = min(max(float(x), -full_scale), full_scale - lsb)
    return lsb * float(np.round(xc / lsb))  # numpy rounds half to even, like jnp.round


def rate_ref(previous, target, max_rate, period):
    step = max_rate * period
    return previous + min(max(target - previous, -step), step)


def pid_ref(kp, ki, kd, tf, period, i_lim, u_lim, errors, i0=0.0, d0=0.0, e0=0.0):
    """The docstring recurrence of ``pid_step``; returns lists (u_k, I_{k+1}, D_k)."""
    i, d, e_prev = i0, d0, e0
    us, integ, deriv = [], [], []
    for e in errors:
        d = (tf * d + kd * (e - e_prev)) / (tf + period)
        u_free = kp * e + i + d
        u = min(max(u_free, -u_lim), u_lim)
        winding = abs(u_free) > u_lim and np.sign(e) == np.sign(u_free)
        if not winding:
            i = i + ki * period * e
        i = min(max(i, -i_lim), i_lim)
        e_prev = e
        us.append(u)
        integ.append(i)
        deriv.append(d)
    return us, integ, deriv


def pid_state(i=0.0, d=0.0, e=0.0):
    return fcc.PidState(integrator=jnp.asarray(i, jnp.float64), derivative=jnp.asarray(d, jnp.float64),
                        error=jnp.asarray(e, jnp.float64))


def lane_state(reference=0.0, i=0.0, d=0.0, e=0.0, current=0.0):
    return fcc.LaneState(reference=jnp.asarray(reference, jnp.float64), pid=pid_state(i, d, e),
                         current=jnp.asarray(current, jnp.float64))


def run_pid(c, errors, period, state=None):
    s = pid_state() if state is None else state
    us, integ, deriv = [], [], []
    for e in errors:
        u, s = fcc.pid_step(c, s, jnp.asarray(e, jnp.float64), period)
        us.append(float(u))
        integ.append(float(s.integrator))
        deriv.append(float(s.derivative))
        assert float(s.error) == e
    return np.array(us), np.array(integ), np.array(deriv)


def lane_ref(c: Controller, ref_prev, pid, theta_cmd, lvdt, noise, period):
    """One lane sample by hand, in the documented order; returns a dict of the signals and the PID state."""
    c = {k: float(getattr(c, k)) for k in ("adc_bits", "command_range", "lvdt_range", "dac_bits", "dac_range",
                                         "rate_limit", "angle_limit", "horn_radius", "kp", "ki", "kd",
                                         "derivative_filter", "integrator_limit", "current_limit")}
    cmd = q_ref(theta_cmd, c["command_range"], c["adc_bits"])
    ref = rate_ref(ref_prev, cmd, c["rate_limit"], period)
    ref = min(max(ref, -c["angle_limit"]), c["angle_limit"])
    x_cmd = c["horn_radius"] * math.sin(ref)
    measured = q_ref(lvdt + noise, c["lvdt_range"], c["adc_bits"])
    error = x_cmd - measured
    (u,), (i,), (d,) = pid_ref(c["kp"], c["ki"], c["kd"], c["derivative_filter"], period, c["integrator_limit"],
                               c["current_limit"], [error], *pid)
    current = q_ref(u, c["dac_range"], c["dac_bits"])
    return dict(command=cmd, reference=ref, ram_command=x_cmd, measured=measured, error=error, u=u,
                current=current, integrator=i, derivative=d)


def assert_signals(sig, state, want, rtol=1e-12):
    for name in ("command", "reference", "ram_command", "measured", "error", "current"):
        np.testing.assert_allclose(float(getattr(sig, name)), want[name], rtol=rtol, atol=1e-15, err_msg=name)
    np.testing.assert_allclose(float(state.reference), want["reference"], rtol=rtol, atol=1e-15)
    np.testing.assert_allclose(float(state.current), want["current"], rtol=rtol, atol=1e-15)
    np.testing.assert_allclose(float(state.pid.integrator), want["integrator"], rtol=rtol, atol=1e-15)
    np.testing.assert_allclose(float(state.pid.derivative), want["derivative"], rtol=rtol, atol=1e-15)
    np.testing.assert_allclose(float(state.pid.error), want["error"], rtol=rtol, atol=1e-15)


# --------------------------------------------------------------------------------------------------
# quantise
# --------------------------------------------------------------------------------------------------

FS, BITS = 1.0, 8
LSB = 2.0 * FS / 2**BITS  # 1/128


def test_quantise_lsb_and_grid_values_are_fixed_points():
    assert LSB == 1.0 / 128
    k = np.arange(-128, 128)
    grid = k * LSB
    q = np.asarray(fcc.quantise(jnp.asarray(grid), FS, BITS))
    np.testing.assert_array_equal(q, grid)
    # Off-grid values land on the grid, within half an lsb.
    x = np.linspace(-0.99, 0.98, 997)
    q = np.asarray(fcc.quantise(jnp.asarray(x), FS, BITS))
    np.testing.assert_allclose(q / LSB, np.round(q / LSB), atol=1e-12)
    assert np.max(np.abs(q - x)) <= 0.5 * LSB + 1e-15
    np.testing.assert_array_equal(q, [q_ref(v, FS, BITS) for v in x])


@pytest.mark.parametrize(
    "x_lsb, want_lsb",
    [(0.0, 0), (0.49, 0), (0.51, 1), (-0.49, 0), (-0.51, -1), (1.49, 1), (1.51, 2), (-3.6, -4), (41.2, 41)],
)
def test_quantise_mid_tread_rounding(x_lsb, want_lsb):
    assert float(fcc.quantise(jnp.asarray(x_lsb * LSB), FS, BITS)) == want_lsb * LSB


@pytest.mark.parametrize(
    "x, want",
    [
        (-FS, -FS),  # the bottom code is -full_scale itself
        (-FS - 0.3 * LSB, -FS),
        (-5.0, -FS),
        (FS - LSB, FS - LSB),  # two's complement: the top code is full_scale - lsb
        (FS - 0.6 * LSB, FS - LSB),  # would round to +full_scale without the clip
        (FS, FS - LSB),
        (FS + 0.2, FS - LSB),
        (1e6, FS - LSB),
    ],
)
def test_quantise_clips_to_twos_complement_range(x, want):
    assert float(fcc.quantise(jnp.asarray(x), FS, BITS)) == want


def test_quantise_controller_adc_and_dac_words():
    c = as_arrays(Controller())
    lsb_cmd = 2 * 40 * DEG / 2**16
    lsb_dac = 2 * 0.012 / 2**12
    assert float(fcc.quantise(jnp.asarray(0.51 * lsb_cmd), c.command_range, c.adc_bits)) == pytest.approx(lsb_cmd, rel=1e-14)
    assert float(fcc.quantise(jnp.asarray(0.49 * lsb_cmd), c.command_range, c.adc_bits)) == 0.0
    assert float(fcc.quantise(jnp.asarray(1.0), c.command_range, c.adc_bits)) == pytest.approx(40 * DEG - lsb_cmd, rel=1e-14)
    assert float(fcc.quantise(jnp.asarray(0.02), c.dac_range, c.dac_bits)) == pytest.approx(0.012 - lsb_dac, rel=1e-14)
    assert float(fcc.quantise(jnp.asarray(-0.02), c.dac_range, c.dac_bits)) == pytest.approx(-0.012, rel=1e-14)
    assert float(fcc.quantise(jnp.asarray(-1.49 * lsb_dac), c.dac_range, c.dac_bits)) == pytest.approx(-lsb_dac, rel=1e-14)


@pytest.mark.parametrize("x, want", [(0.0, 1.0), (0.3 * LSB, 1.0), (0.5, 1.0), (-0.77, 1.0), (FS - 2 * LSB, 1.0),
                                     (1.5, 0.0), (-1.5, 0.0), (FS + LSB, 0.0), (-FS - LSB, 0.0)])
def test_quantise_gradient_straight_through_inside_zero_beyond_clip(x, want):
    g = jax.grad(lambda v: fcc.quantise(v, FS, BITS))(jnp.asarray(x, jnp.float64))
    assert float(g) == want


def test_quantise_gradient_vectorised_and_jitted():
    x = jnp.asarray([-2.0, -0.5, 0.001, 0.9, 2.0])
    g = jax.jit(jax.vmap(jax.grad(lambda v: fcc.quantise(v, FS, BITS))))(x)
    np.testing.assert_array_equal(np.asarray(g), [0.0, 1.0, 1.0, 1.0, 0.0])


# --------------------------------------------------------------------------------------------------
# rate_limit
# --------------------------------------------------------------------------------------------------


def _ramp(previous, target, max_rate, period, n):
    out, p = [], jnp.asarray(previous, jnp.float64)
    for _ in range(n):
        p = fcc.rate_limit(p, jnp.asarray(target, jnp.float64), max_rate, period)
        out.append(float(p))
    return np.array(out)


def test_rate_limit_unit_step_ramps_at_max_rate_then_holds_exactly():
    got = _ramp(0.0, 1.0, 0.7, 0.1, 20)
    # 0.07, 0.14, ..., 0.98 (14 samples), then exactly 1 and staying there.
    np.testing.assert_allclose(got[:14], 0.07 * np.arange(1, 15), rtol=1e-12)
    assert np.all(got[14:] == 1.0)
    np.testing.assert_allclose(np.diff(got[:14]), 0.07, rtol=1e-12)
    # and the plain-Python recurrence, bit for bit
    p, want = 0.0, []
    for _ in range(20):
        p = rate_ref(p, 1.0, 0.7, 0.1)
        want.append(p)
    np.testing.assert_array_equal(got, want)


def test_rate_limit_small_change_passes_unchanged():
    assert float(fcc.rate_limit(jnp.asarray(0.3), jnp.asarray(0.33), 0.7, 0.1)) == 0.33
    assert float(fcc.rate_limit(jnp.asarray(0.3), jnp.asarray(0.3 - 0.07), 0.7, 0.1)) == pytest.approx(0.23, abs=1e-15)
    assert float(fcc.rate_limit(jnp.asarray(-0.2), jnp.asarray(-0.2), 0.7, 0.1)) == -0.2


def test_rate_limit_negative_direction():
    got = _ramp(0.5, -1.0, 0.7, 0.1, 25)
    n = 21  # 0.5 - 21 * 0.07 = -0.97, then -1
    np.testing.assert_allclose(got[:n], 0.5 - 0.07 * np.arange(1, n + 1), rtol=1e-12, atol=1e-14)
    assert np.all(got[n:] == -1.0)
    assert np.all(np.diff(got) <= 0)


# --------------------------------------------------------------------------------------------------
# pid_step
# --------------------------------------------------------------------------------------------------

GAINS = dict(kp=5.0, ki=20.0, kd=0.01, derivative_filter=2e-3)


def pid_controller(**kw):
    return as_arrays(Controller(**{**GAINS, **kw}))


def test_pid_known_sequence_matches_docstring_recurrence():
    c = pid_controller(integrator_limit=1.0, current_limit=1.0)
    errors = [e * MM for e in (1.0, 1.0, 0.5, -0.2, 0.0, 0.0)]
    u, i, d = run_pid(c, errors, T)
    kp, ki, kd, tf = 5.0, 20.0, 0.01, 2e-3
    # By hand, first samples: D_0 = Kd e_0 / (Tf + T), u_0 = Kp e_0 + 0 + D_0, I_1 = Ki T e_0.
    d0 = kd * 1e-3 / (tf + T)
    assert u[0] == pytest.approx(kp * 1e-3 + d0, rel=1e-13)
    assert i[0] == pytest.approx(ki * T * 1e-3, rel=1e-13)
    d1 = tf * d0 / (tf + T)  # e_1 = e_0: the derivative only decays
    assert d[1] == pytest.approx(d1, rel=1e-13)
    assert u[1] == pytest.approx(kp * 1e-3 + ki * T * 1e-3 + d1, rel=1e-13)
    # Whole sequence: I_{k+1} = Ki T sum(e_0..e_k) (no clamp reached), D from the filter recurrence.
    np.testing.assert_allclose(i, ki * T * np.cumsum(errors), rtol=1e-12, atol=1e-18)
    d_want, dk, ep = [], 0.0, 0.0
    for e in errors:
        dk = (tf * dk + kd * (e - ep)) / (tf + T)
        ep = e
        d_want.append(dk)
    np.testing.assert_allclose(d, d_want, rtol=1e-12, atol=1e-18)
    i_before = np.concatenate([[0.0], i[:-1]])
    np.testing.assert_allclose(u, kp * np.array(errors) + i_before + np.array(d_want), rtol=1e-12, atol=1e-18)
    ur, ir, dr = pid_ref(kp, ki, kd, tf, T, 1.0, 1.0, errors)
    np.testing.assert_allclose(u, ur, rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(i, ir, rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(d, dr, rtol=1e-12, atol=1e-18)
    # D is negative where the error falls, rises where it rises, and decays by Tf/(Tf+T) at constant error.
    assert d[2] < 0 and d[3] < d[2] and d[3] < d[4] < 0
    assert d[5] == pytest.approx(d[4] * tf / (tf + T), rel=1e-13)


def test_pid_integrator_clamped_at_limit():
    c = pid_controller(kp=0.0, kd=0.0, ki=100.0, integrator_limit=0.0035, current_limit=1.0)
    errors = [10 * MM] * 6 + [-10 * MM] * 9
    u, i, _ = run_pid(c, errors, T)
    # +1 mA per sample up to the 3.5 mA clamp, held there, then down by 1 mA per sample to -3.5 mA.
    np.testing.assert_allclose(i[:6], [1e-3, 2e-3, 3e-3, 3.5e-3, 3.5e-3, 3.5e-3], rtol=1e-12)
    np.testing.assert_allclose(i[6:], [2.5e-3, 1.5e-3, 0.5e-3, -0.5e-3, -1.5e-3, -2.5e-3, -3.5e-3, -3.5e-3, -3.5e-3],
                               rtol=1e-10, atol=1e-15)
    # u_k uses I_k (the value before the update).
    np.testing.assert_allclose(u, np.concatenate([[0.0], i[:-1]]), rtol=1e-12, atol=1e-15)
    ur, ir, _ = pid_ref(0.0, 100.0, 0.0, 2e-3, T, 0.0035, 1.0, errors)
    np.testing.assert_allclose(i, ir, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_pid_current_saturation(sign):
    c = pid_controller(kd=0.0, ki=0.0, current_limit=0.01)
    for e_mm, want in ((1.0, 0.005), (1.99, 0.00995), (2.0, 0.01), (3.0, 0.01), (100.0, 0.01)):
        u, s = fcc.pid_step(c, pid_state(), jnp.asarray(sign * e_mm * MM), T)
        assert float(u) == pytest.approx(sign * want, rel=1e-12)


def test_pid_anti_windup_holds_integrator_while_saturated_then_integrates_on_reversal():
    c = pid_controller(kd=0.0, integrator_limit=0.005, current_limit=0.01)
    errors = [10 * MM] * 20 + [-1 * MM] * 3
    u, i, _ = run_pid(c, errors, T, pid_state(i=0.001))
    # kp e = 50 mA >> 10 mA: saturated in the direction of the error, the integrator does not grow.
    np.testing.assert_array_equal(u[:20], 0.01)
    np.testing.assert_array_equal(i[:20], 0.001)
    # Error reverses: u_free = -5 mA + 1 mA, unsaturated, and it integrates at once.
    np.testing.assert_allclose(i[20:], 0.001 - 20.0 * T * 1e-3 * np.arange(1, 4), rtol=1e-12)
    np.testing.assert_allclose(u[20], -0.005 + 0.001, rtol=1e-12)
    ur, ir, _ = pid_ref(5.0, 20.0, 0.0, 2e-3, T, 0.005, 0.01, errors, i0=0.001)
    np.testing.assert_allclose(u, ur, rtol=1e-12)
    np.testing.assert_allclose(i, ir, rtol=1e-12)
    # Same with negative saturation.
    u, i, _ = run_pid(c, [-e for e in errors], T, pid_state(i=-0.001))
    np.testing.assert_array_equal(u[:20], -0.01)
    np.testing.assert_array_equal(i[:20], -0.001)
    np.testing.assert_allclose(i[20:], -0.001 + 20.0 * T * 1e-3 * np.arange(1, 4), rtol=1e-12)


def test_pid_saturated_by_integrator_unwinds_when_error_opposes():
    # Integrator (15 mA) beyond the current limit: output saturated positive while the error is
    # negative -- the error pushes out of saturation, so the integrator must integrate (unwind).
    c = pid_controller(kd=0.0, integrator_limit=0.02, current_limit=0.01)
    errors = [-0.5 * MM] * 5
    u, i, _ = run_pid(c, errors, T, pid_state(i=0.015))
    np.testing.assert_array_equal(u, 0.01)  # u_free = -2.5 mA + ~15 mA
    np.testing.assert_allclose(i, 0.015 - 20.0 * T * 0.5 * MM * np.arange(1, 6), rtol=1e-12)


# --------------------------------------------------------------------------------------------------
# lane_step
# --------------------------------------------------------------------------------------------------


def test_lane_step_one_sample_by_hand():
    c = as_arrays(Controller(kp=5.0, ki=20.0, kd=0.002, derivative_filter=2e-3, integrator_limit=0.005))  # pinned
    prev = 0.1
    pid = (0.001, 0.0002, 0.0005)  # I, D, e_{k-1}
    theta_cmd, lvdt, noise = 0.10031, 0.1 * math.sin(0.1) - 0.37 * MM, 1.3e-6
    s1, sig = fcc.lane_step(c, lane_state(prev, *pid, current=0.004), jnp.asarray(theta_cmd), jnp.asarray(lvdt),
                            jnp.asarray(noise), T)
    want = lane_ref(c, prev, pid, theta_cmd, lvdt, noise, T)
    assert_signals(sig, s1, want)
    # Spelled out: the command is on the 16-bit ADC grid, within half an lsb of the input, and
    # inside the 0.698 mrad per sample of the rate limiter so it passes unchanged.
    lsb_cmd, lsb_lvdt, lsb_dac = 2 * 40 * DEG / 2**16, 0.12 / 2**16, 0.024 / 2**12
    cmd = float(sig.command)
    assert abs(cmd - theta_cmd) <= lsb_cmd / 2 and cmd / lsb_cmd == pytest.approx(round(cmd / lsb_cmd), abs=1e-9)
    assert float(sig.reference) == cmd
    assert float(sig.ram_command) == pytest.approx(0.1 * math.sin(cmd), rel=1e-14)
    m = float(sig.measured)
    assert abs(m - (lvdt + noise)) <= lsb_lvdt / 2 and m / lsb_lvdt == pytest.approx(round(m / lsb_lvdt), abs=1e-9)
    e = 0.1 * math.sin(cmd) - m
    d = (2e-3 * 0.0002 + 0.002 * (e - 0.0005)) / (2e-3 + T)
    u = 5.0 * e + 0.001 + d
    assert float(sig.error) == pytest.approx(e, rel=1e-12)
    assert abs(float(sig.current) - u) <= lsb_dac / 2
    assert float(s1.pid.integrator) == pytest.approx(0.001 + 20.0 * T * e, rel=1e-12)


def test_lane_step_rate_limits_from_previous_reference():
    c = as_arrays(Controller())
    s, sig = fcc.lane_step(c, lane_state(0.05), jnp.asarray(0.3), jnp.asarray(0.0), jnp.asarray(0.0), T)
    assert float(sig.command) == pytest.approx(0.3, abs=2.2e-5)  # only the ADC
    assert float(sig.reference) == pytest.approx(0.05 + 40 * DEG * T, rel=1e-14)
    s, sig = fcc.lane_step(c, lane_state(0.05), jnp.asarray(-0.3), jnp.asarray(0.0), jnp.asarray(0.0), T)
    assert float(sig.reference) == pytest.approx(0.05 - 40 * DEG * T, rel=1e-14)


def test_lane_step_default_rate_limit_is_0p04_deg_per_sample():
    c = as_arrays(Controller())
    step = jax.jit(fcc.lane_step, static_argnums=5)
    s = lane_state(0.0)
    refs = []
    for _ in range(60):
        s, sig = step(c, s, jnp.asarray(10 * DEG), jnp.asarray(0.0), jnp.asarray(0.0), T)
        refs.append(float(sig.reference))
    refs = np.array(refs) / DEG
    np.testing.assert_allclose(refs, 0.04 * np.arange(1, 61), rtol=1e-12)
    np.testing.assert_allclose(np.diff(refs), 0.04, rtol=1e-9)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_lane_step_stop_limit(sign):
    c = as_arrays(Controller())
    lim = 28 * DEG
    s = lane_state(sign * (lim - 0.01 * DEG))
    out = []
    for _ in range(4):
        s, sig = fcc.lane_step(c, s, jnp.asarray(sign * 35 * DEG), jnp.asarray(0.0), jnp.asarray(0.0), T)
        out.append(float(sig.reference))
        assert float(sig.ram_command) == pytest.approx(sign * 0.1 * math.sin(lim), rel=1e-14)
    # 35 deg is commanded (and passes the +-40 deg ADC), the reference stops at +-28 deg.
    assert float(sig.command) == pytest.approx(sign * 35 * DEG, abs=2.2e-5)
    assert out == [sign * lim] * 4
    # A lane already at the stop comes off it at the rate limit.
    s, sig = fcc.lane_step(c, s, jnp.asarray(0.0), jnp.asarray(0.0), jnp.asarray(0.0), T)
    assert float(sig.reference) == pytest.approx(sign * (lim - 0.04 * DEG), rel=1e-13)


def test_lane_step_dac_quantises_and_saturates_current():
    c = as_arrays(Controller(ki=0.0))
    lsb_dac = 0.024 / 2**12
    # 10 mm of error: kp e = 50 mA -> saturated at 10 mA, then on the DAC grid (10 mA is not a code).
    s, sig = fcc.lane_step(c, lane_state(0.0), jnp.asarray(0.0), jnp.asarray(-10 * MM), jnp.asarray(0.0), T)
    assert float(sig.current) == pytest.approx(q_ref(0.01, 0.012, 12), rel=1e-14)
    assert float(sig.current) / lsb_dac == pytest.approx(round(0.01 / lsb_dac), abs=1e-9)
    assert float(sig.current) != 0.01


# --------------------------------------------------------------------------------------------------
# lane_trim
# --------------------------------------------------------------------------------------------------


# Gains pinned (not the calibrated defaults), with an integrator clamp above the trimmed currents.
TRIM_LANE = dict(kp=5.0, integrator_limit=0.005)


def test_lane_trim_on_grid_returns_the_held_current_exactly():
    c = as_arrays(Controller(**TRIM_LANE))
    lsb_cmd, lsb_lvdt, lsb_dac = 2 * 40 * DEG / 2**16, 0.12 / 2**16, 0.024 / 2**12
    theta = 4096 * lsb_cmd  # 5 deg, a command ADC code
    lvdt = round(0.1 * math.sin(theta) / lsb_lvdt) * lsb_lvdt  # an LVDT ADC code
    u0 = 512 * lsb_dac  # 3 mA, a DAC code
    error = 0.1 * math.sin(theta) - lvdt  # the steady error the lane will see (< half an LVDT lsb)
    trim = fcc.lane_trim(c, jnp.asarray(theta), jnp.asarray(u0), jnp.asarray(error))
    assert float(trim.pid.integrator) == pytest.approx(u0 - 5.0 * error, rel=1e-14)
    assert float(trim.pid.derivative) == 0.0 and float(trim.reference) == theta and float(trim.current) == u0
    s = trim
    for _ in range(3):
        s, sig = fcc.lane_step(c, s, jnp.asarray(theta), jnp.asarray(lvdt), jnp.asarray(0.0), T)
        assert float(sig.current) == u0
        assert float(sig.reference) == theta
        assert float(sig.error) == pytest.approx(error, abs=1e-18)


@pytest.mark.parametrize("theta_deg, u0, error_mm", [(5.0, 0.003, 0.0), (-12.3, -0.0021, 0.0), (7.77, 0.004, 0.2),
                                                     (0.0, 0.0, 0.0)])
def test_lane_trim_off_grid_first_step_within_one_dac_lsb(theta_deg, u0, error_mm):
    c = as_arrays(Controller(**TRIM_LANE))
    lsb_dac = 0.024 / 2**12
    theta = theta_deg * DEG
    error = error_mm * MM
    lvdt = 0.1 * math.sin(theta) - error
    trim = fcc.lane_trim(c, jnp.asarray(theta), jnp.asarray(u0), jnp.asarray(error))
    assert float(trim.pid.integrator) == pytest.approx(u0 - 5.0 * error, rel=1e-13, abs=1e-18)
    s, sig = fcc.lane_step(c, trim, jnp.asarray(theta), jnp.asarray(lvdt), jnp.asarray(0.0), T)
    assert abs(float(sig.current) - u0) <= lsb_dac
    want = lane_ref(c, theta, (u0 - 5.0 * error, 0.0, error), theta, lvdt, 0.0, T)
    assert_signals(sig, s, want, rtol=1e-10)


def test_lane_trim_clips_reference_to_stops():
    c = as_arrays(Controller())
    trim = fcc.lane_trim(c, jnp.asarray(33 * DEG), jnp.asarray(0.001), jnp.asarray(0.0))
    assert float(trim.reference) == pytest.approx(28 * DEG, rel=1e-15)


# --------------------------------------------------------------------------------------------------
# vmap over two lanes, jit
# --------------------------------------------------------------------------------------------------


def test_two_lanes_vmap_with_different_gains_and_jit():
    c1 = Controller(kp=5.0, ki=20.0, kd=0.0)
    c2 = Controller(kp=8.0, ki=0.0, kd=0.004, derivative_filter=1e-3, current_limit=0.008)
    lanes = stack([c1, c2])
    assert lanes.kp.shape == (2,)
    s0 = stack([lane_state(0.02, 0.001, 0.0, 0.0002), lane_state(0.021, 0.0, 0.0001, -0.0003)])
    theta = 0.0205
    lvdt = jnp.asarray([0.1 * math.sin(0.02) - 0.1 * MM, 0.1 * math.sin(0.02) + 1.5 * MM])
    noise = jnp.asarray([2e-6, -1e-6])
    vstep = jax.vmap(fcc.lane_step, (0, 0, None, 0, 0, None))
    jstep = jax.jit(vstep, static_argnums=5)
    s, sig = vstep(lanes, s0, jnp.asarray(theta), lvdt, noise, T)
    sj, sigj = jstep(lanes, s0, jnp.asarray(theta), lvdt, noise, T)
    for a, b in zip(jax.tree.leaves((s, sig)), jax.tree.leaves((sj, sigj))):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-14, atol=1e-18)
    prevs, pids = [0.02, 0.021], [(0.001, 0.0, 0.0002), (0.0, 0.0001, -0.0003)]
    for k, ck in enumerate((c1, c2)):
        want = lane_ref(ck, prevs[k], pids[k], theta, float(lvdt[k]), float(noise[k]), T)
        one = jax.tree.map(lambda x: x[k], (s, sig))
        assert_signals(one[1], one[0], want)
    # Lane 2 is saturated at its own 8 mA limit (a DAC code away), lane 1 is not.
    assert abs(float(sig.current[1])) == pytest.approx(q_ref(0.008, 0.012, 12), rel=1e-14)
    assert abs(float(sig.current[0])) < 0.008
    # Run a few samples under jit and compare with the hand recurrence per lane.
    states = [(0.02, (0.001, 0.0, 0.0002)), (0.021, (0.0, 0.0001, -0.0003))]
    s = s0
    for _ in range(5):
        s, sig = jstep(lanes, s, jnp.asarray(0.03), lvdt, noise, T)
        for k, ck in enumerate((c1, c2)):
            prev, pid = states[k]
            want = lane_ref(ck, prev, pid, 0.03, float(lvdt[k]), float(noise[k]), T)
            states[k] = (want["reference"], (want["integrator"], want["derivative"], want["error"]))
            np.testing.assert_allclose(float(sig.current[k]), want["current"], rtol=1e-10, atol=1e-15)
            np.testing.assert_allclose(float(s.pid.integrator[k]), want["integrator"], rtol=1e-10, atol=1e-15)
            np.testing.assert_allclose(float(s.reference[k]), want["reference"], rtol=1e-12)


def test_pid_and_quantise_under_vmap_and_jit():
    lanes = stack([pid_controller(integrator_limit=1.0, current_limit=1.0),
                   pid_controller(kp=2.0, ki=50.0, kd=0.0, integrator_limit=1.0, current_limit=1.0)])
    step = jax.jit(jax.vmap(fcc.pid_step, (0, 0, 0, None)), static_argnums=3)
    s = stack([pid_state(), pid_state()])
    errors = np.array([[1.0, 1.0, 0.5, -0.2, 0.0, 0.0], [0.3, -0.1, 0.2, 0.2, 0.0, 1.0]]) * MM
    us = []
    for k in range(errors.shape[1]):
        u, s = step(lanes, s, jnp.asarray(errors[:, k]), T)
        us.append(np.asarray(u))
    us = np.array(us).T
    for lane, (kp, ki, kd) in enumerate(((5.0, 20.0, 0.01), (2.0, 50.0, 0.0))):
        ur, ir, _ = pid_ref(kp, ki, kd, 2e-3, T, 1.0, 1.0, list(errors[lane]))
        np.testing.assert_allclose(us[lane], ur, rtol=1e-12, atol=1e-18)
        np.testing.assert_allclose(float(s.integrator[lane]), ir[-1], rtol=1e-12, atol=1e-18)
    q = jax.jit(jax.vmap(fcc.quantise, (0, 0, 0)))(jnp.asarray([0.51 * LSB, 0.51 * LSB]), jnp.asarray([FS, 2 * FS]),
                                                    jnp.asarray([8.0, 8.0]))
    np.testing.assert_array_equal(np.asarray(q), [LSB, 0.0])  # 0.51 of one lsb is 0.255 of the other
