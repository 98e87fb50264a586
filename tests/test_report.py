"""fcsjax.paper.report: figures and Markdown report from a synthetic results dict (no simulation)."""

import math

import numpy as np
import pytest

from fcsjax import analysis
from fcsjax.paper import figures, report
from fcsjax.paper.format import FIGURE_NAMES, fmt

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _step(command, title, hinge_moment=0.0, overshoot=0.02, paper=None):
    """A rate-limited (40 deg/s) reference followed by a delayed second-order-ish response."""
    t = np.linspace(-0.1, 1.5, 1601)
    reference = np.clip(40.0 * np.maximum(t, 0.0), 0.0, abs(command)) * math.copysign(1.0, command)
    dt = t[1] - t[0]
    theta = np.zeros_like(t)
    delayed = np.interp(t - 0.02, t, reference)
    for k in range(1, t.size):  # first-order lag, tau 30 ms
        theta[k] = theta[k - 1] + dt / 0.03 * (delayed[k - 1] - theta[k - 1])
    arrival = abs(command) / 40.0 + 0.08
    theta += overshoot * command * np.exp(-(((t - arrival) / 0.06) ** 2))
    metrics = analysis.step_metrics(t, theta, t_step=0.0, command=command).to_dict()
    return {
        "title": title,
        "t": t,
        "theta_deg": theta,
        "reference_deg": reference,
        "command_deg": float(command),
        "hinge_moment": hinge_moment,
        "metrics": metrics,
        "paper": paper or {k: None for k in ("td_s", "tr1_s", "tr2_s", "tp_s", "ts_s", "mp_percent", "ess_deg")},
    }


def _results():
    paper_15 = dict(td_s=0.208, tr1_s=0.061, tr2_s=0.358, tp_s=0.434, ts_s=0.437, mp_percent=2.1, ess_deg=None)
    steps = {
        "step_+15": _step(15.0, "step 0 -> +15 deg, no load (paper Fig. 4-2)", paper=paper_15),
        "step_-25": _step(-25.0, "step 0 -> -25 deg, no load (paper Fig. 4-3)", overshoot=0.013),
        "step_+15_opposing": _step(15.0, "step 0 -> +15 deg, opposing load (paper Fig. 4-4)", 9000.0, 0.0),
        "step_+15_aiding": _step(15.0, "step 0 -> +15 deg, aiding load (paper Fig. 4-5)", -9000.0, 0.04),
    }

    f = np.logspace(-1, 2, 301)
    s = 2j * np.pi * f
    loop = 2 * np.pi * 3.0 * np.exp(-0.01 * s) / s  # K e^{-sd}/s: crossover 3 Hz, phase crossover 25 Hz
    closed = loop / (1 + loop)
    m = analysis.margins(f, loop)
    sine_f = np.array([0.2, 0.5, 1.0, 2.0, 5.0, 8.0, 12.0, 20.0])
    ss = 2j * np.pi * sine_f
    sine_loop = 2 * np.pi * 3.0 * np.exp(-0.01 * ss) / ss
    frequency = {
        "f_hz": f,
        "closed_loop": closed,
        "loop": loop,
        "gain_margin_db": m.gain_margin_db,
        "phase_crossover_hz": m.phase_crossover_hz,
        "phase_margin_deg": m.phase_margin_deg,
        "gain_crossover_hz": m.gain_crossover_hz,
        "bandwidth_hz": analysis.bandwidth(f, closed),
        "sine_f_hz": sine_f,
        "sine_closed_loop": sine_loop / (1 + sine_loop) * (1 + 0.02 * np.cos(sine_f)),
    }

    fe = np.logspace(0, 3, 301)
    se = 2j * np.pi * fe
    wn = 2 * np.pi * 79.8
    response = wn**2 / (se**2 + 2 * 0.25 * wn * se + wn**2) / (1 + se / (2 * np.pi * 300.0))
    peak_hz, peak_db = analysis.resonance(fe, response)
    ehsv = {"f_hz": fe, "response": response, "pilot_hz": 79.8, "peak_hz": peak_hz, "peak_db": peak_db}

    ff_f = np.logspace(-1, 2, 200)
    force_fight = {
        "f_hz": ff_f,
        "linear_n_per_deg": 40.0 * np.sqrt(1 + (ff_f / 5.0) ** 2),
        "sine_f_hz": np.array([0.5, 2.0, 10.0, 50.0]),
        "sine_n_per_deg": 40.0 * np.sqrt(1 + (np.array([0.5, 2.0, 10.0, 50.0]) / 5.0) ** 2) * 1.05,
        "static_n": 812.5,
        "mismatch": {"actuator_1.lvdt.offset": "0.1 mm", "actuator_2.ehsv.null_bias": "1 % of rated current"},
    }

    tf = np.linspace(0.0, 2.0, 2001)
    after = tf >= 1.0
    failure = {
        "t": tf,
        "reference_deg": 5.0 * np.sin(2 * np.pi * 0.5 * tf),
        "theta_deg": 5.0 * np.sin(2 * np.pi * 0.5 * (tf - 0.03)),
        "force_1": np.where(after, 200.0, 8000.0 * np.sin(2 * np.pi * 0.5 * tf)),
        "force_2": np.where(after, 16000.0, 8000.0) * np.sin(2 * np.pi * 0.5 * tf),
        "p_a_1": np.where(after, 100.0, 1800.0),
        "p_b_1": np.where(after, 100.0, 1500.0),
        "p_a_2": np.full_like(tf, 1700.0),
        "p_b_2": np.full_like(tf, 1400.0),
        "mode_1": after.astype(int),
        "failure_time": 1.0,
        "description": "loss of hydraulic system 1 at t = 1 s during a 0.5 Hz, 5 deg sine command",
        "summary": {"max_surface_error_deg": 0.42, "transient_s": 0.12, "max_force_2_n": 16000.0},
    }

    fields = ("figure", "paper", "model", "difference", "tolerance", "unit", "ok")
    checks = [
        dict(zip(fields, ("Fig. 4-2 Td", 0.208, 0.210, 0.002, 0.02, "s", True))),
        dict(zip(fields, ("Fig. 4-6 gain margin", 14.37, 18.4, 4.03, 2.0, "dB", False))),
        dict(zip(fields, ("Fig. 4-7 bandwidth", 8.28, 8.0, -0.28, 1.0, "Hz", True))),
    ]
    notes = ["PID gains calibrated on the +15 deg step.", "Ts of Fig. 4-5 is missed: see the step section."]
    return {
        "steps": steps,
        "frequency": frequency,
        "ehsv": ehsv,
        "force_fight": force_fight,
        "failure": failure,
        "checks": checks,
        "notes": notes,
    }


@pytest.fixture(scope="module")
def results():
    return _results()


def test_figures_and_report(results, tmp_path):
    names = figures.write_figures(results, tmp_path)
    assert names == list(FIGURE_NAMES)
    assert names == [
        "fig4-2_step_+15.png",
        "fig4-3_step_-25.png",
        "fig4-4_step_+15_opposing.png",
        "fig4-5_step_+15_aiding.png",
        "fig4-6_loop_bode.png",
        "fig4-7_closed_loop_bode.png",
        "fig4-8_ehsv_bode.png",
        "force_fight.png",
        "failure_hydraulic_loss_1.png",
    ]
    for name in names:
        data = (tmp_path / name).read_bytes()
        assert data[:8] == PNG_SIGNATURE, name
        assert len(data) > 20_000, name
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(names)  # nothing else written

    text = report.render_report(results, names)
    for check in results["checks"]:
        assert check["figure"] in text
    assert "NO" in text
    assert "2 of 3 checks pass" in text
    for name in names:
        assert f"]({name})" in text
        assert text.count(f"]({name})") == 1
    for note in results["notes"]:
        assert f"- {note}" in text
    assert "0.1 mm" in text and "actuator_1.lvdt.offset" in text
    assert "max_surface_error_deg" in text

    report.write_report(results, tmp_path, names)
    assert (tmp_path / "report.md").read_text(encoding="utf-8") == text


def test_format():
    assert fmt(0.20812, "s") == "0.208"
    assert fmt(14.3712, "dB") == "14.37"
    assert fmt(2.1, "%") == "2.10"
    assert fmt(None, "s") == "-"
    assert fmt(float("nan"), "s") == "nan"
    assert fmt(-0.0001, "%") == "0.00"


def test_missing_values_do_not_break_the_plots(results, tmp_path):
    step = dict(results["steps"]["step_+15"])
    step["metrics"] = {k: (None if k in ("ts_s", "tp_s") else v) for k, v in step["metrics"].items()}
    step["metrics"]["mp_percent"] = math.nan
    step.pop("reference_deg")
    figures.plot_step(step, tmp_path / "step.png")
    freq = dict(results["frequency"], gain_margin_db=math.nan, phase_crossover_hz=math.nan, bandwidth_hz=None)
    freq["sine_f_hz"], freq["sine_closed_loop"] = np.zeros(0), np.zeros(0, complex)
    partial = {"frequency": freq, "checks": [], "notes": []}
    assert figures.write_figures(partial, tmp_path) == ["fig4-6_loop_bode.png", "fig4-7_closed_loop_bode.png"]
    text = report.render_report(partial, ["fig4-6_loop_bode.png", "extra.png"])
    assert "](fig4-6_loop_bode.png)" in text and "](extra.png)" in text
    for name in ("step.png", "fig4-6_loop_bode.png", "fig4-7_closed_loop_bode.png"):
        assert (tmp_path / name).read_bytes()[:8] == PNG_SIGNATURE
