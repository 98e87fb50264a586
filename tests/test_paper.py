"""``fcsjax paper`` in its reduced form (``--quick``): the acceptance figures of the paper's Section 4.

One run of the command line (module fixture) writes metrics.json, report.md and the figures; the
tests read them. The quick form has fewer sine frequencies and shorter sine records; the steps, the
linearisation and the margins are those of the full run.
"""

from __future__ import annotations

import json

import pytest

from fcsjax.cli import main
from fcsjax.paper import job as paper
from fcsjax.paper.format import FIGURE_NAMES
from fcsjax.physics.params import Params

STEP_KEYS = ("td_s", "tr1_s", "tr2_s", "tp_s", "ts_s", "mp_percent", "ess_deg", "rate_deg_s")


@pytest.fixture(scope="module")
def job(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper") / "out"
    rc = main(["paper", "--quick", "--out", str(out)])
    assert rc == 0
    return out, json.loads((out / "metrics.json").read_text())


def test_metrics_json_has_the_documented_keys(job):
    _, m = job
    for case in paper.CASES:
        assert set(STEP_KEYS) <= set(m[case]), case
    for key in ("delay_s", "gain_margin_db", "phase_margin_deg", "bandwidth_hz", "ehsv_natural_frequency_hz"):
        assert isinstance(m[key], float), key
    assert m["physics"] == "paper"


@pytest.mark.parametrize("case", list(paper.CASES))
def test_step_figures_within_tolerance(job, case):
    _, m = job
    for key, value in paper.PAPER_STEPS[case].items():
        if value is None:
            continue
        assert abs(m[case][key] - value) <= paper.TOLERANCE[key], f"{case} {key}: {m[case][key]} vs {value}"
    if case in ("step_+15", "step_-25"):
        assert abs(m[case]["delay_s"] - paper.PAPER["delay_s"]) <= paper.TOLERANCE["delay_s"]


@pytest.mark.parametrize("key", ["gain_margin_db", "phase_margin_deg", "bandwidth_hz", "ehsv_natural_frequency_hz"])
def test_frequency_figures_within_tolerance(job, key):
    _, m = job
    assert abs(m[key] - paper.PAPER[key]) <= paper.TOLERANCE[key], f"{key}: {m[key]} vs {paper.PAPER[key]}"


def test_linear_and_sine_responses_agree_below_30_hz(job):
    _, m = job
    assert m["sine_vs_linear_max_db"] < 0.5
    assert m["sine_vs_linear_max_deg"] < 5.0


def test_failure_case_goes_damped_and_actuator_2_holds(job):
    _, m = job
    f = m["failure_hydraulic_loss_1"]
    assert f["mode_1_final"] < 0.05  # actuator 1 in damped mode
    assert f["time_to_damped_s"] < 0.5
    # the order of events: the inlet check valve shuts, then the mode valve moves, then it is damped;
    # the pressure line's port stays above vacuum but for its cavity's 0.1 % (docs/model.md)
    assert 0 < f["inlet_check_shut_s"] < f["mode_1_moving_s"] < f["time_to_damped_s"]
    assert -16.5 < f["p_supply_1_min_psi"] < 3000
    # The surface still follows the 5 deg sine on actuator 2 alone, dragging actuator 1's damping.
    assert f["surface_error_settled_deg"] < 1.0
    assert f["force_2_max_after_n"] > 2 * f["force_2_max_before_n"]


def test_force_fight_of_the_mismatched_pair(job):
    _, m = job
    # 0.1 mm of LVDT offset held by two integrators (their integral action is an infinitely stiff servo
    # at DC; the null bias and the flow gain mismatch do not matter there): the lugs carry K_lug d / 2,
    # 8.9 kN (measured 4e-8 off: the trim's Newton solve stops at its own tolerance).
    k_lug = float(Params().actuator_1.attachment.lug_stiffness)
    d = paper.MISMATCH["actuator_1.lvdt.offset"][0]
    assert abs(m["force_fight_static_n"]) == pytest.approx(0.5 * k_lug * d, rel=1e-6)
    assert all(v > 0 for v in m["force_fight_n_per_deg"].values())


def test_report_and_figures_written(job):
    out, m = job
    text = (out / "report.md").read_text()
    for name in FIGURE_NAMES:
        assert (out / name).stat().st_size > 10_000, name
        assert name in text
    assert f"{m['acceptance_passed']} of {m['acceptance_total']}" in text
    assert sorted(p.name for p in out.iterdir()) == sorted([*FIGURE_NAMES, "metrics.json", "report.md"])


def test_paper_bad_output_folder(tmp_path, capsys):
    rc = main(["paper", "--quick", "--out", str(tmp_path / "missing" / "out")])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "does not exist" in err
    assert not (tmp_path / "missing").exists()


def test_paper_bad_parameter_file(tmp_path, capsys):
    bad = tmp_path / "p.toml"
    bad.write_text('[actuator.controller]\nkp = "-3 A/m"\n')
    rc = main(["paper", "--quick", "--parameters", str(bad), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "kp" in err
    assert not (tmp_path / "out").exists()


def test_the_bench_model_switches_every_bench_block_on():
    """``--physics bench`` runs the job on :func:`fcsjax.paper.job.bench_model`: both pistons' leaks
    laminar (at the clearance that leaks as the default orifice does at 1000 psi), and the plant with
    the accumulator supply, the blended line friction, the local line modulus and the cavity volumes;
    the rest of the parameters as given."""
    from fcsjax.physics.components import cylinder
    from fcsjax.physics.params import Fluid, get, replace

    base = replace(Params(), "surface.inertia", 3.0)
    params, loop = paper.bench_model(base)
    plant = loop.held.plant
    assert (plant.accumulator, plant.line_friction, plant.line_modulus, plant.line_cavity) == (True, "blended", "local",
                                                                                               "volume")
    assert get(params, "surface.inertia") == 3.0
    for k in (1, 2):
        c = getattr(params, f"actuator_{k}").cylinder
        assert c.laminar_leak == 1.0
        orifice = getattr(Params(), f"actuator_{k}").cylinder
        dp = 1000 * 6894.757293168361
        # both the documented 0.19 L/min (the clearance's 14.9 um leaks 0.1900, the orifice 0.1865)
        assert float(cylinder.internal_leak(c, Fluid(), dp, 0.0)) == pytest.approx(
            float(cylinder.internal_leak(orifice, Fluid(), dp, 0.0)), rel=0.025)
    with pytest.raises(ValueError, match="physics must be one of"):
        paper.compute(physics="real")
    with pytest.raises(ValueError, match="builds its own loop"):
        paper.compute(physics="bench", loop=loop)


@pytest.mark.slow
def test_the_paper_job_on_the_bench_model_says_so(tmp_path):
    """``fcsjax paper --quick --physics bench`` runs every analysis on the bench model and its report and
    metrics say which model they are of (docs/paper.md has what it moves)."""
    out = tmp_path / "out"
    assert main(["paper", "--quick", "--physics", "bench", "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["physics"] == "bench" and m["acceptance_total"] >= 30
    text = (out / "report.md").read_text()
    assert "**The bench model**" in text and "The bench model, not the paper's" in text
    fail = m["failure_hydraulic_loss_1"]  # the accumulator holds actuator 1 active through the 2 s record
    assert fail["mode_1_final"] > 0.9 and fail["time_to_damped_s"] is None


@pytest.mark.slow  # 63 s: two closed-loop batch programs compiled (the quick paper's 4 frequencies are one group)
def test_the_sine_sweep_in_groups_gives_what_one_batch_gives(monkeypatch):
    """Five frequencies out of order in groups of at most two (three batches of two, the last filled
    up with a copy) against one batch of five: the same samples to the bit, each row its frequency's."""
    import numpy as np

    from fcsjax.paper import job
    from fcsjax.physics.params import Params

    freqs = np.array([20.0, 2.0, 50.0, 8.0, 4.0])
    monkeypatch.setattr(job, "SWEEP_GROUP", 2)
    ts, grouped, cmd, ok = job.sine_sweep(Params(), freqs, 0.05, 0.03, outputs=("theta_s",))
    monkeypatch.setattr(job, "SWEEP_GROUP", 5)
    _, whole, cmd_whole, ok_whole = job.sine_sweep(Params(), freqs, 0.05, 0.03, outputs=("theta_s",))
    assert ok.all() and ok_whole.all() and grouped["theta_s"].shape == (5, ts.size)
    np.testing.assert_array_equal(grouped["theta_s"], whole["theta_s"])
    np.testing.assert_array_equal(cmd, cmd_whole)
    np.testing.assert_allclose(cmd[:, 5], 0.05 * np.pi / 180 * np.sin(2 * np.pi * freqs * ts[5]), rtol=1e-12)
