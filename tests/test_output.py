"""The one output-folder helper (fcsjax.files.output) and every command that writes a folder through it.

For the helper, and for each of the four folder-writing commands (paper, fit, fit-valve, montecarlo)
with their computation replaced by stand-ins (no compile): a new folder appears with every file at
once; an existing, non-empty folder gets its files replaced and keeps the others; an interruption
(Ctrl-C) while writing leaves the folder as it was and no temporary behind; an existing file or an
unwritable place is refused by the command line before anything is computed.
"""

from __future__ import annotations

import json
import math
import types
from pathlib import Path

import numpy as np
import pytest
from standins import stand_in

from fcsjax.cli import main
from fcsjax.files import output

ROOT = Path(__file__).resolve().parents[1]


def leftovers(parent: Path) -> list[str]:
    return sorted(p.name for p in parent.iterdir() if p.name.startswith("."))


# --------------------------------------------------------------------------------------------------
# The helper
# --------------------------------------------------------------------------------------------------


def test_new_folder_appears_whole_with_the_usual_permissions(tmp_path):
    out = tmp_path / "out"
    with output.output_folder(out) as tmp:
        (tmp / "a.txt").write_text("a")
        assert not out.exists()  # nothing visible before the end
    assert sorted(p.name for p in out.iterdir()) == ["a.txt"]
    assert out.stat().st_mode & 0o777 == 0o777 & ~output.umask()
    assert leftovers(tmp_path) == []


def test_existing_folder_gets_its_files_replaced_and_keeps_the_rest(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "a.txt").write_text("old")
    (out / "keep.txt").write_text("keep")
    with output.output_folder(out) as tmp:
        (tmp / "a.txt").write_text("new")
    assert (out / "a.txt").read_text() == "new" and (out / "keep.txt").read_text() == "keep"
    assert leftovers(tmp_path) == []


@pytest.mark.parametrize("error", [KeyboardInterrupt, OSError("disk full")])
@pytest.mark.parametrize("existing", [False, True])
def test_an_interruption_leaves_nothing(tmp_path, error, existing):
    out = tmp_path / "out"
    if existing:
        out.mkdir()
        (out / "a.txt").write_text("old")
    with pytest.raises(type(error) if isinstance(error, BaseException) else error):
        with output.output_folder(out) as tmp:
            (tmp / "a.txt").write_text("half")
            raise error
    if existing:
        assert [p.name for p in out.iterdir()] == ["a.txt"] and (out / "a.txt").read_text() == "old"
    else:
        assert not out.exists()
    assert leftovers(tmp_path) == []


def test_refusals_are_one_line_naming_the_folder(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    for target, message in ((f, "exists and is not a folder"), (tmp_path / "no" / "out", "does not exist"),
                            (Path("/proc/fcsjax-out"), "cannot write /proc/fcsjax-out")):
        with pytest.raises(OSError) as e:
            output.check_output_folder(target)
        assert str(target) in str(e.value) and message in str(e.value) and "\n" not in str(e.value)
    assert leftovers(tmp_path) == []


def test_atomic_file_writers_leave_nothing_on_failure(tmp_path):
    path = tmp_path / "a.json"
    output.write_json(path, {"x": float("nan"), "y": np.arange(2)})
    assert json.loads(path.read_text()) == {"x": None, "y": [0, 1]}
    with pytest.raises(KeyboardInterrupt):
        with output.atomic_paths(tmp_path / "b.txt", tmp_path / "c.txt") as (b, c):
            b.write_text("b")
            raise KeyboardInterrupt
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]
    output.save_npz(tmp_path / "d.npz", x=np.ones(3))
    with np.load(tmp_path / "d.npz") as z:
        assert z["x"].tolist() == [1.0, 1.0, 1.0]


# --------------------------------------------------------------------------------------------------
# Each command's writer, with stand-ins for what it computes
# --------------------------------------------------------------------------------------------------


def _paper(monkeypatch):
    from test_report import _results

    from fcsjax.paper import job

    results = dict(_results(), metrics={"gain_margin_db": 15.5})
    stand_in(monkeypatch, job, "compute", lambda params, quick, progress, physics: results)
    return lambda out: job.run(out), "fcsjax.paper.report.write_report"


def _montecarlo(monkeypatch):
    from fcsjax import montecarlo

    res = dict(summary={"n": 2, "failed": 0}, table={"sample": np.arange(2), "force_fight_peak_N": np.ones(2)})
    stand_in(monkeypatch, "fcsjax.montecarlo.output.plot_results", lambda res, folder: [])
    return lambda out: montecarlo.write_results(res, out), "fcsjax.montecarlo.output.write_table"


def _fit(monkeypatch):
    from identification.experiment import load_experiments
    from identification.fit import FitResult
    from identification.report import write_fit_outputs

    setup = load_experiments(ROOT / "identification" / "example" / "experiment.toml")
    n = len(setup.names())
    res = FitResult(names=setup.names(), estimates=np.array([fp.initial for fp in setup.fitted()]),
                    initial=np.array([fp.initial for fp in setup.fitted()]), std_errors=np.full(n, math.inf),
                    correlation=np.eye(n), cost_initial=2.0, cost_final=1.0, iterations=1, converged=True,
                    wall_s=0.1, history=[2.0, 1.0], rms_residual={}, residual_variance=1.0, n_residuals=10,
                    stopped="test", identifiability=[])
    fitted = [{c: np.zeros(len(e.ts)) for c in e.channels()} for e in setup.experiments]
    stand_in(monkeypatch, "identification.report.plot_experiment", lambda path, e, fo, title, **kw: path.write_bytes(b"png"))
    stand_in(monkeypatch, "identification.report.plot_residuals", lambda path, e, fo, title: path.write_bytes(b"png"))
    return lambda out: write_fit_outputs(out, setup, res, fitted), "identification.report.plot_cost"


def _fit_valve(monkeypatch):
    from identification.valve import output as valve_output

    res = types.SimpleNamespace(curves={"flow_gain": None}, dynamic=None)
    stand_in(monkeypatch, valve_output, "result_json", lambda res: {"n_points": 0})
    stand_in(monkeypatch, valve_output, "parameter_file_text", lambda res, base: "# parameters\n")
    stand_in(monkeypatch, valve_output, "plot_curve", lambda path, res, kind: path.write_bytes(b"png"))
    stand_in(monkeypatch, valve_output, "write_model_csv", lambda path, res, kind: path.write_text("x [1]\n"))
    return lambda out: valve_output.write_outputs(out, res), "identification.valve.output.plot_curve"


def _design(monkeypatch):
    from identification.design import output as design_output

    def figures(res, folder):
        (folder / "input.png").write_bytes(b"png")
        return ["input.png"]

    stand_in(monkeypatch, design_output, "design_json", lambda res: {"criterion": "D"})
    stand_in(monkeypatch, design_output, "scenario_toml", lambda res: "# the designed test\n")
    stand_in(monkeypatch, design_output, "plot_design", figures)
    return lambda out: design_output.write_design_outputs(out, None), "identification.design.output.plot_design"


def _allocate(monkeypatch):
    from fcsjax.montecarlo.allocation import files as allocation_files

    def figures(a, folder, verified=None, verified_common=None):
        (folder / "allocation.png").write_bytes(b"png")
        return ["allocation.png"]

    stand_in(monkeypatch, allocation_files, "allocation_json", lambda a, v=None, c=None: {"limit": {}})
    stand_in(monkeypatch, allocation_files, "allocated_text", lambda a, v=None: "# allocated\n")
    stand_in(monkeypatch, allocation_files, "plot_allocation", figures)
    return lambda out: allocation_files.write_allocation(out, None), "fcsjax.montecarlo.allocation.files.plot_allocation"


WRITERS = {"paper": _paper, "montecarlo": _montecarlo, "fit": _fit, "fit-valve": _fit_valve, "design-test": _design,
           "allocate": _allocate}


def _interrupt(*args, **kwargs):
    raise KeyboardInterrupt


@pytest.mark.parametrize("command", WRITERS)
def test_each_command_writes_through_the_helper(tmp_path, monkeypatch, command):
    write, _ = WRITERS[command](monkeypatch)
    out = tmp_path / "out"
    write(out)  # a new folder
    names = sorted(p.name for p in out.iterdir())
    assert names and leftovers(tmp_path) == []
    (out / "keep.txt").write_text("keep")
    stale = out / names[0]
    stale.write_bytes(b"stale")
    write(out)  # an existing, non-empty folder: its files replaced, the rest kept
    assert sorted(p.name for p in out.iterdir()) == sorted(names + ["keep.txt"])
    assert stale.read_bytes() != b"stale" and (out / "keep.txt").read_text() == "keep"
    assert leftovers(tmp_path) == []


@pytest.mark.parametrize("command", WRITERS)
def test_each_command_interrupted_while_writing_leaves_its_folder_as_it_was(tmp_path, monkeypatch, command):
    write, step = WRITERS[command](monkeypatch)
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("keep")
    monkeypatch.setattr(step, _interrupt)
    with pytest.raises(KeyboardInterrupt):
        write(out)
    assert [p.name for p in out.iterdir()] == ["keep.txt"]
    assert leftovers(tmp_path) == []
    with pytest.raises(KeyboardInterrupt):
        write(tmp_path / "new")
    assert not (tmp_path / "new").exists() and leftovers(tmp_path) == []


ARGS = {
    "paper": ["paper", "--quick"],
    "montecarlo": ["montecarlo", "--n", "4"],
    "fit": ["fit", "identification/example/experiment.toml"],
    "fit-valve": ["fit-valve", "--supply-psi", "3000", "--rated-current-ma", "10"],
    "design-test": ["design-test", "identification/example/design_space.toml"],
    "allocate": ["allocate", "--limit", "force_fight_peak_N p99 <= 15 kN"],
}


@pytest.mark.parametrize("command", ARGS)
def test_each_command_refuses_a_file_or_an_unwritable_place_before_computing(tmp_path, capsys, monkeypatch,
                                                                            command):
    monkeypatch.chdir(ROOT)
    f = tmp_path / "file"
    f.write_text("x")
    for target, message in ((f, "exists and is not a folder"), (tmp_path / "no" / "out", "does not exist"),
                            ("/proc/fcsjax-out", "cannot write /proc/fcsjax-out")):
        assert main([*ARGS[command], "--out", str(target)]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("fcsjax: error: cannot write") and message in err and "\n" not in err
    assert f.read_text() == "x" and sorted(p.name for p in tmp_path.iterdir()) == ["file"]
