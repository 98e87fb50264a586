"""The servovalve's frequency response (ARP490's dynamic test) and the fit of its pilot stage.

The linearised response of :mod:`fcsjax.analysis.valve_dynamic` against two independent results: the
analytic transfer function of eq. 7-9 about null, written out here from the paper's block diagram,
and the amplitude and phase of a small-amplitude sine run of the valve's nonlinear rates through
scipy's ``solve_ivp``. Then ``fcsjax fit-valve --frequency-response`` on a response made by the model
with the pilot at 150 Hz and damping 0.7 (the default's 79.8 Hz and 0.5 changed), with noise.
"""

from __future__ import annotations

import dataclasses
import json
import math

import jax
import numpy as np
import pytest

from fcsjax import cli
from fcsjax.analysis import valve_dynamic as vd
from fcsjax.files import parameters as params
from fcsjax.physics import units
from fcsjax.physics.components import ehsv as ehsv_mod
from fcsjax.physics.params import Ehsv, Fluid
from identification import valve as vf
from identification.valve.dynamic import ehsv_with_dynamics

DP = 3000 * units.PSI
E, FL = Ehsv(), Fluid()


def _analytic(e: Ehsv, f_hz, dp):
    """x_v / i of eq. 7-9 about null, as the block diagram gives it: the armature
    Ja s^2 + Ba s + (r+b)^2 Kf driven by Kt i - (r+b) Kf x_v, the pilot x_v = G(s) theta with
    G = (Kqp(dp) r / Av) / (s (s^2 / w^2 + 2 d s / w + 1)), Kqp(dp) = Kqp sqrt(dp / dp_ref)."""
    s = 2j * np.pi * np.asarray(f_hz)
    rb = float(e.flapper_length + e.feedback_length)
    w = float(e.pilot_natural_frequency)
    d = w * float(e.pilot_flow_pressure * e.spool_mass) / (2 * float(e.spool_area) ** 2)
    kqp = float(e.pilot_flow_gain) * math.sqrt(dp / float(e.pilot_reference_dp))
    g = kqp * float(e.flapper_length) / float(e.spool_area) / (s * (s**2 / w**2 + 2 * d * s / w + 1))
    kf = float(e.feedback_spring)
    return float(e.torque_constant) * g / (float(e.armature_inertia) * s**2 + float(e.armature_damping) * s
                                            + rb**2 * kf + rb * kf * g)


@pytest.mark.parametrize("e", [E, ehsv_with_dynamics(E, 2 * math.pi * 150.0, 0.7, 2.0 * float(E.pilot_flow_gain))],
                         ids=["default", "150Hz"])
def test_linearised_response_is_the_analytic_transfer_function(e):
    f = np.geomspace(1.0, 1000.0, 60)
    re, im = (np.asarray(v) for v in vd.normalised_response(e, FL, f, DP))
    h = _analytic(e, f, DP)
    h0 = _analytic(e, np.array([1e-9]), DP)[0]
    assert np.abs(h0.real - float(vd.static_gain(e, FL, DP))) <= 1e-6 * abs(h0)
    # 2e-5: the model's regularised sqrt of the pilot drop makes its Kqp 7e-7 (relative) below sqrt(dp)
    assert np.max(np.abs((re + 1j * im) - h / h0)) <= 2e-5


def _sine_amplitude_phase(e: Ehsv, f_hz: float, amp: float = 1e-5):
    """Amplitude ratio (over the static gain) and phase (deg) of x_v under i = amp sin(2 pi f t),
    from the valve's nonlinear rates (the plant's own functions) integrated by scipy."""
    from scipy.integrate import solve_ivp

    scale = np.asarray(vd.state_scale(e))

    @jax.jit
    def rates(t, zs):
        theta, omega, x_v, v_v, p_lp = zs * scale
        i = amp * jax.numpy.sin(2 * np.pi * f_hz * t)
        dth, dom = ehsv_mod.first_stage_rates(e, theta, omega, x_v, i)
        dx, dv, dp = ehsv_mod.pilot_rates(e, FL, theta, x_v, v_v, p_lp, DP, 0.0)
        return jax.numpy.stack([dth, dom, dx, dv, dp]) / scale

    periods = max(6, int(math.ceil(0.1 * f_hz)))  # 0.1 s settles the slowest pole (356 rad/s) by e^-35
    t_end = (periods + 4) / f_hz
    t = np.linspace(periods / f_hz, t_end, 400 * 4 + 1)
    sol = solve_ivp(lambda t, y: np.asarray(rates(t, y)), (0.0, t_end), np.zeros(5), method="DOP853",
                    t_eval=t, rtol=1e-10, atol=1e-12)
    assert sol.success
    x = sol.y[2] * scale[2]
    basis = np.stack([np.sin(2 * np.pi * f_hz * t), np.cos(2 * np.pi * f_hz * t), np.ones_like(t)], axis=1)
    a, b, _ = np.linalg.lstsq(basis, x, rcond=None)[0]
    ks = float(e.torque_constant) / (float(e.flapper_length + e.feedback_length) * float(e.feedback_spring))
    return math.hypot(a, b) / (amp * ks), math.degrees(math.atan2(b, a))


@pytest.mark.parametrize("f_hz", [10.0, 55.0, 150.0])
def test_linearised_response_matches_a_small_sine_run_of_the_nonlinear_rates(f_hz):
    ratio, phase = _sine_amplitude_phase(E, f_hz)
    amp, ph = (float(v[0]) for v in vd.bode(E, FL, np.array([f_hz]), DP))
    assert 20 * math.log10(ratio) == pytest.approx(amp, abs=0.01)
    assert (phase - ph + 180) % 360 - 180 == pytest.approx(0.0, abs=0.1)


def test_response_figures_on_a_known_curve():
    """A first-order lag 1 / (1 + s / wc): -3.01 dB at wc, -45 deg there, -90 deg never, no peak."""
    f = np.geomspace(1.0, 1000.0, 20001)
    h = 1.0 / (1.0 + 1j * f / 100.0)
    fig = vd.response_figures(f, 20 * np.log10(np.abs(h)), np.degrees(np.angle(h)))
    assert fig["bandwidth_3db_hz"] == pytest.approx(100.0 * math.sqrt(10 ** 0.3 - 1), rel=1e-4)
    assert fig["phase_90_hz"] is None and fig["peak_hz"] is None and fig["peak_db"] == 0.0


# --------------------------------------------------------------------------------------------------
# The fit
# --------------------------------------------------------------------------------------------------

W_TRUE, D_TRUE = 2 * math.pi * 150.0, 0.7
TRUE = ehsv_with_dynamics(E, W_TRUE, D_TRUE, float(E.pilot_flow_gain))
COND = vf.Conditions(supply=3000 * units.PSI, rated_current=0.01)
ARGS = ["--supply-psi", "3000", "--rated-current-ma", "10"]


@pytest.fixture(scope="module")
def fr_fit(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fr")
    path = tmp / "fr.csv"
    vf.write_frequency_response_csv(path, vf.synthetic_frequency_response(TRUE, FL, COND, noise_db=0.05, noise_deg=0.5,
                                                                          seed=1))
    out = tmp / "out"
    assert cli.main(["fit-valve", "--frequency-response", str(path), *ARGS, "--out", str(out)]) == 0
    return out, json.loads((out / "valve_fit.json").read_text())


def test_fit_recovers_the_pilot_frequency_and_damping(fr_fit):
    _, r = fr_fit
    d = r["frequency_response"]
    p = d["parameters"]
    for name, true in (("pilot_natural_frequency", W_TRUE), ("pilot_damping", D_TRUE),
                       ("pilot_flow_gain", float(E.pilot_flow_gain))):
        est, se = p[name]["estimate"], p[name]["std_error"]
        assert 0 < se < 0.02 * true, name
        assert abs(est - true) <= 2 * se, (name, est, true, se)
    assert d["figures"]["pilot_natural_frequency_hz"] == pytest.approx(150.0, rel=0.005)
    assert d["converged"] and d["rms_db"] < 0.1 and d["rms_deg"] < 1.0
    assert r["flow_gain_lpm_per_ma"] is None and "no flow-gain curve" in r["not_determined"]["flow_gain_lpm_per_ma"]


def test_fit_writes_its_plot_csv_and_a_parameter_file_with_the_dynamics(fr_fit):
    out, r = fr_fit
    assert (out / "frequency_response.png").stat().st_size > 10_000
    lines = (out / "frequency_response_model.csv").read_text().splitlines()
    assert lines[0].startswith("frequency [Hz],amplitude_measured [dB],amplitude_model [dB]") and len(lines) == 41
    e = params.load(out / "valve_parameters.toml").actuator_1.ehsv
    p = r["frequency_response"]["parameters"]
    assert float(e.pilot_natural_frequency) == pytest.approx(p["pilot_natural_frequency"]["estimate"], rel=1e-12)
    assert float(ehsv_mod.damping_ratio_pilot(e)) == pytest.approx(p["pilot_damping"]["estimate"], rel=1e-9)
    # the fitted model's response in the file is the linearised model's of the written parameters
    model = np.loadtxt(out / "frequency_response_model.csv", delimiter=",", skiprows=1)
    amp, _ = vd.bode(e, FL, model[:, 0], 3000 * units.PSI)
    assert np.max(np.abs(np.asarray(amp) - model[:, 2])) < 1e-9


def test_fit_with_a_static_curve_fits_both(tmp_path):
    """A flow-gain curve and the frequency response in one run: the area gradient from the one, the
    pilot from the other; neither disturbs the other."""
    true = dataclasses.replace(TRUE, area_gradient=0.012)
    fr = tmp_path / "fr.csv"
    vf.write_frequency_response_csv(fr, vf.synthetic_frequency_response(true, FL, COND, seed=2))
    flow = tmp_path / "flow.csv"
    vf.write_curve_csv(flow, vf.synthetic_curves(true, FL, COND, n=120, noise=0.003, seed=2, kinds=(vf.FLOW_GAIN,))[
        vf.FLOW_GAIN])
    out = tmp_path / "out"
    assert cli.main(["fit-valve", "--flow-gain", str(flow), "--frequency-response", str(fr), *ARGS,
                     "--no-hysteresis", "--out", str(out)]) == 0
    r = json.loads((out / "valve_fit.json").read_text())
    assert r["parameters"]["area_gradient"]["estimate"] == pytest.approx(0.012, rel=0.01)
    assert r["frequency_response"]["parameters"]["pilot_damping"]["estimate"] == pytest.approx(D_TRUE, rel=0.02)
    e = params.load(out / "valve_parameters.toml").actuator_1.ehsv
    assert float(e.area_gradient) == pytest.approx(0.012, rel=0.01)
    assert float(e.pilot_natural_frequency) == pytest.approx(W_TRUE, rel=0.01)
    assert {"flow_gain.png", "frequency_response.png"} <= {p.name for p in out.iterdir()}


@pytest.mark.parametrize("case, text, message", [
    ("no phase", "frequency [Hz],amplitude [dB]\n" + "".join(f"{f},0\n" for f in range(1, 9)), "no phase column"),
    ("no unit", "frequency,amplitude [dB],phase [deg]\n" + "".join(f"{f},0,0\n" for f in range(1, 9)), "has no unit"),
    ("not dB", "frequency [Hz],amplitude [1],phase [deg]\n" + "".join(f"{f},1,0\n" for f in range(1, 9)), "in dB"),
    ("rad/s", "frequency [rad/s],amplitude [dB],phase [deg]\n" + "".join(f"{f},0,0\n" for f in range(1, 9)), "frequency"),
    ("non-monotone", "frequency [Hz],amplitude [dB],phase [deg]\n" + "".join(f"{f},0,0\n" for f in (1, 2, 3, 3, 5, 6)),
     "must increase strictly"),
    ("zero", "frequency [Hz],amplitude [dB],phase [deg]\n" + "".join(f"{f},0,0\n" for f in range(0, 8)),
     "must be positive"),
    ("nan", "frequency [Hz],amplitude [dB],phase [deg]\n" + "".join(f"{f},nan,0\n" for f in range(1, 9)),
     "not a finite number"),
    ("inf", "frequency [Hz],amplitude [dB],phase [deg]\n" + "".join(f"{f},0,-inf\n" for f in range(1, 9)),
     "not a finite number"),
    ("few", "frequency [Hz],amplitude [dB],phase [deg]\n1,0,0\n2,0,-1\n", "at least 5"),
])
def test_a_bad_frequency_response_gets_one_line(tmp_path, capsys, case, text, message):
    path = tmp_path / "fr.csv"
    path.write_text(text)
    out = tmp_path / "out"
    rc = cli.main(["fit-valve", "--frequency-response", str(path), *ARGS, "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("fcsjax: error: ") and "fr.csv" in err[0], err
    assert message in err[0], err
    assert not out.exists()


def test_fit_static_gain_needs_a_static_curve(tmp_path, capsys):
    path = tmp_path / "fr.csv"
    vf.write_frequency_response_csv(path, vf.synthetic_frequency_response(TRUE, FL, COND, noise_db=0.0, noise_deg=0.0))
    rc = cli.main(["fit-valve", "--frequency-response", str(path), *ARGS, "--fit-static-gain", "--out",
                   str(tmp_path / "out")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "needs a static curve" in err[0], err
