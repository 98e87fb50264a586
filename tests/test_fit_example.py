"""The shipped identification example (identification/example): its files agree with each other,
its records are what its scenarios make (slow), and `fcsjax fit` recovers the truth from them."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fcsjax.cli import main
from fcsjax.files import records as io
from fcsjax.physics.params import get
from fcsjax.scenario import load_scenario
from identification.experiment import load_experiments

EXAMPLE = Path(__file__).resolve().parent.parent / "identification" / "example"
RECORDS = ("step_3000psi", "sweep_3000psi", "sweep_2000psi")
FITTED = ("actuator.fluid.bulk_modulus", "actuator.cylinder.internal_leak_area", "actuator.ehsv.area_gradient")


def test_the_example_files_agree():
    """One truth in all three scenarios; the experiment starts 30 % off it; the experiments' fixed
    overrides are the scenarios' rig settings; every fitted channel carries 1 % noise."""
    setup = load_experiments(EXAMPLE / "experiment.toml")
    assert [e.name for e in setup.experiments] == list(RECORDS)
    assert [fp.name for fp in setup.shared] == list(FITTED)
    scenarios = {n: load_scenario(EXAMPLE / f"{n}.toml") for n in RECORDS}
    truth = {p: float(get(scenarios["step_3000psi"].params, p)) for p in FITTED}
    for sc in scenarios.values():
        for p in FITTED:
            assert float(get(sc.params, p)) == truth[p]
    for fp in setup.shared:
        assert abs(fp.initial / truth[fp.name] - 1) == pytest.approx(0.3, abs=1e-9), fp.name
        assert fp.lower < truth[fp.name] < fp.upper
    for e in setup.experiments:
        sc = scenarios[e.name]
        for p in ("actuator.supply.pressure", "load.stiffness", "actuator.supply.line_length",
                  "actuator.supply.return_line_length"):
            assert float(get(e.params, p)) == pytest.approx(float(get(sc.params, p)), rel=1e-12), (e.name, p)
        assert e.system == sc.system  # the same lines' modes
        assert sc.noise.channels == {c: (0.01, True) for c in e.channels()}
        assert e.ts.shape == (1001,) and float(e.ts[-1]) == pytest.approx(1.0)


@pytest.mark.slow
@pytest.mark.parametrize("name", RECORDS)
def test_records_are_what_the_scenarios_make(name, tmp_path, capsys):
    assert main(["simulate", str(EXAMPLE / f"{name}.toml"), "--csv", str(tmp_path / "r.csv")]) == 0
    ts, made = io.read_csv(tmp_path / "r.csv")
    ts0, shipped = io.read_csv(EXAMPLE / f"{name}.csv")
    np.testing.assert_array_equal(ts, ts0)
    assert set(made) == set(shipped)
    for c in made:  # the same noise draws; the motion to the solver's reproducibility
        np.testing.assert_allclose(made[c], shipped[c], rtol=1e-7, atol=1e-9 * np.ptp(shipped[c]) + 1e-300, err_msg=c)


def test_fit_of_the_example_recovers_the_truth(tmp_path, capsys):
    """The issue's acceptance: from 30 % off, within 3 % of the truth, and the truth within three
    standard errors."""
    out = tmp_path / "fit"
    assert main(["fit", str(EXAMPLE / "experiment.toml"), "--out", str(out)]) == 0, capsys.readouterr().err
    rep = json.loads((out / "fit.json").read_text())
    truth = load_scenario(EXAMPLE / "step_3000psi.toml").params
    assert rep["converged"] and rep["status"] == "converged", rep["reason"]
    assert rep["noise_test"]["consistent"] and rep["global_search"] is None  # its first minimum passes: no search
    for p in FITTED:
        entry, tv = rep["parameters"][p], float(get(truth, p))
        assert abs(entry["estimate"] - tv) <= 0.03 * tv, (p, entry, tv)
        assert abs(entry["estimate"] - tv) <= 3 * entry["std_error"], (p, entry, tv)
    assert 0.8 < rep["cost_final"] / (0.5 * 9009) < 1.2  # residuals at the noise level
