"""``fcsjax fit`` and its experiment files (identification.experiment).

The fast tests load experiment files and refuse bad ones before any compile (one line on stderr,
exit 2, no output left); the write path is checked with the fit and the simulation replaced by
stand-ins. One slow test fits a synthetic rig record end to end through the solver.
"""

from __future__ import annotations

import json
import math
import sys

import jax.numpy as jnp
import numpy as np
import pytest
from standins import stand_in

from fcsjax.cli import main
from fcsjax.files import records as io
from fcsjax.physics.signals import Constant, Sampled
from fcsjax.physics.system import ActiveActive, Rig, RigParams
from identification.experiment import ExperimentError, load_experiments, load_rig_params

PSI = 6894.757293168361


def _record(n=101, dt=1e-3):
    """A small single-actuator-looking record (SI), flat nowhere."""
    ts = np.arange(n) * dt
    return ts, {
        "current_1": 1e-3 * np.sin(2 * np.pi * 20 * ts),
        "xp_1": 2e-3 * (1 - np.cos(2 * np.pi * 10 * ts)),
        "p_a_1": 1e7 + 2e6 * np.sin(2 * np.pi * 15 * ts),
        "p_b_1": 1e7 - 2e6 * np.sin(2 * np.pi * 15 * ts),
        "external_force": 100.0 * ts,
        "current_2": -1e-3 * np.sin(2 * np.pi * 20 * ts),
        "hinge_moment": 50.0 + 0 * ts,
        "mode_1": 1.0 + 0 * ts,
    }


GOOD = """\
[fit]
method = "lm"
max_iterations = 7
rtol = 1e-6

[parameters."actuator.fluid.bulk_modulus"]
initial = "1.0 GPa"
lower = "0.3 GPa"
upper = "5 GPa"

[[experiment]]
name = "step"
csv = "rec.csv"
rig = "single-actuator"
window = ["10 ms", "60 ms"]
inputs = { current_1 = "current_1" }
fit = { xp_1 = "0.01 mm", p_a_1 = "1 %" }
[experiment.parameters]
actuator.supply.pressure = "2000 psi"
load.stiffness = "2e6 N/m"
[experiment.local."actuator.lvdt.offset"]
initial = "0 mm"
lower = "-1 mm"
upper = "1 mm"
"""


@pytest.fixture
def folder(tmp_path):
    ts, out = _record()
    io.write_csv(tmp_path / "rec.csv", ts, out)
    return tmp_path


def _write(folder, text, name="exp.toml"):
    p = folder / name
    p.write_text(text)
    return p


# --------------------------------------------------------------------------------------------------
# Loading a good file
# --------------------------------------------------------------------------------------------------


def test_good_file_loads_into_si_experiments(folder):
    setup = load_experiments(_write(folder, GOOD))
    assert setup.rig == "single-actuator" and setup.source.endswith("exp.toml")
    assert (setup.options.method, setup.options.max_iterations, setup.options.rtol) == ("lm", 7, 1e-6)
    (fp,) = setup.shared
    assert fp.paths == ("actuator.fluid.bulk_modulus",)
    assert (fp.initial, fp.lower, fp.upper) == pytest.approx((1e9, 3e8, 5e9))
    assert setup.names() == ["actuator.fluid.bulk_modulus", "actuator.lvdt.offset@step"]
    assert setup.units() == ["Pa", "m"]
    (e,) = setup.experiments
    assert isinstance(e.system, Rig) and e.name == "step"
    # window applied: 10 ms .. 60 ms of a 1 ms record, both ends included
    ts = np.asarray(e.ts)
    assert ts.size == 51 and ts[0] == pytest.approx(0.010) and ts[-1] == pytest.approx(0.060)
    ts_all, rec = io.read_csv(folder / "rec.csv")
    mask = (ts_all >= 0.010 - 1e-12) & (ts_all <= 0.060 + 1e-12)
    np.testing.assert_allclose(np.asarray(e.data["xp_1"]), rec["xp_1"][mask], rtol=1e-12)
    assert sorted(e.data) == ["p_a_1", "xp_1"]
    assert e.sigma["xp_1"] == pytest.approx(1e-5)
    assert e.sigma["p_a_1"] == pytest.approx(0.01 * np.ptp(rec["p_a_1"][mask]))  # % of peak-to-peak in the window
    # inputs: the current column in A over the whole record, the unnamed force zero
    assert isinstance(e.inputs.current, Sampled)
    np.testing.assert_allclose(np.asarray(e.inputs.current.values), rec["current_1"], rtol=1e-12)
    assert np.asarray(e.inputs.current.times).size == 101
    assert isinstance(e.inputs.force, Constant) and float(e.inputs.force.value) == 0.0
    # overrides in SI, the rest defaults
    assert float(e.params.actuator.supply.pressure) == pytest.approx(2000 * PSI)
    assert float(e.params.load.stiffness) == 2e6
    assert float(e.params.actuator.fluid.bulk_modulus) == RigParams().actuator.fluid.bulk_modulus
    (lp,) = e.local
    assert lp.paths == ("actuator.lvdt.offset",) and (lp.lower, lp.upper) == pytest.approx((-1e-3, 1e-3))


def test_line_modes_per_experiment(folder):
    """An experiment's ``line_modes`` sets its rig's lines (a short bench hose needs fewer modes than
    the aircraft's 6 m line); out of range it is refused naming the experiment's key."""
    setup = load_experiments(_write(folder, GOOD.replace('rig = "single-actuator"\n',
                                                         'rig = "single-actuator"\nline_modes = 1\n')))
    assert setup.experiments[0].system == Rig(line_modes=1)
    assert load_experiments(_write(folder, GOOD)).experiments[0].system == Rig()
    with pytest.raises(ExperimentError, match=r"experiment\.step\.line_modes: .*at most 32"):
        load_experiments(_write(folder, GOOD.replace('rig = "single-actuator"\n',
                                                     'rig = "single-actuator"\nline_modes = 40\n')))


def test_the_plant_options_per_experiment(folder):
    """An experiment gives its rig's structural settings as a scenario does (``line_band`` choosing
    the modes, ``line_friction``, ``line_modulus``, ``accumulator``); a wrong one is refused naming
    the experiment's key."""
    opts = 'line_band = "100 Hz"\nline_friction = "blended"\nline_modulus = "local"\naccumulator = true\n'
    setup = load_experiments(_write(folder, GOOD.replace('rig = "single-actuator"\n', 'rig = "single-actuator"\n' + opts)))
    assert setup.experiments[0].system == Rig(line_modes=1, line_friction="blended", line_modulus="local",
                                              accumulator=True)
    with pytest.raises(ExperimentError, match=r"experiment\.step\.accumulator: expected true or false"):
        load_experiments(_write(folder, GOOD.replace('rig = "single-actuator"\n',
                                                     'rig = "single-actuator"\naccumulator = 1\n')))


def test_active_active_ties_both_actuators(folder):
    text = GOOD.replace('rig = "single-actuator"', 'rig = "active-active"').replace(
        'inputs = { current_1 = "current_1" }',
        'inputs = { current_1 = "current_1", current_2 = "current_2", hinge_moment = "hinge_moment" }').replace(
        'load.stiffness = "2e6 N/m"', 'surface.inertia = "3 kg m^2"')
    text += '[parameters."surface.damping"]\ninitial = "60 N m s/rad"\nlower = "1 N m s/rad"\nupper = "500 N m s/rad"\n'
    setup = load_experiments(_write(folder, text))
    assert setup.rig == "active-active"
    bulk, damping = setup.shared
    assert bulk.paths == ("actuator_1.fluid.bulk_modulus", "actuator_2.fluid.bulk_modulus")
    assert damping.paths == ("surface.damping",) and damping.initial == pytest.approx(60.0)
    (e,) = setup.experiments
    assert isinstance(e.system, ActiveActive)
    assert e.local[0].paths == ("actuator_1.lvdt.offset", "actuator_2.lvdt.offset")
    assert float(e.params.actuator_1.supply.pressure) == pytest.approx(2000 * PSI)
    assert float(e.params.actuator_2.supply.pressure) == pytest.approx(2000 * PSI)
    assert float(e.params.surface.inertia) == 3.0
    assert all(isinstance(s, Sampled) for s in (*e.inputs.current, e.inputs.hinge_moment))
    assert float(np.asarray(e.inputs.hinge_moment.values)[0]) == pytest.approx(50.0)
    assert setup.with_estimates([2e9, 70.0]).actuator_2.fluid.bulk_modulus == 2e9


def test_closed_loop_record_drives_the_loop_from_its_command(folder):
    ts, out = _record()
    out["theta_cmd"] = 0.05 * np.sin(2 * np.pi * 3 * ts)
    out["lvdt_1"] = out["xp_1"]
    io.write_csv(folder / "loop.csv", ts, out)
    text = GOOD.replace('rig = "single-actuator"', 'rig = "closed-loop"').replace('csv = "rec.csv"', 'csv = "loop.csv"').replace(
        'inputs = { current_1 = "current_1" }', 'inputs = { theta_cmd = "theta_cmd", hinge_moment = "hinge_moment" }').replace(
        'fit = { xp_1 = "0.01 mm", p_a_1 = "1 %" }', 'fit = { lvdt_1 = "0.01 mm", current_2 = "1 %" }').replace(
        'load.stiffness = "2e6 N/m"', 'surface.inertia = "3 kg m^2"')
    setup = load_experiments(_write(folder, text))
    (e,) = setup.experiments
    from fcsjax.solve.closed_loop import ClosedLoop, ClosedLoopInputs

    assert setup.rig == "closed-loop" and isinstance(e.system, ClosedLoop) and isinstance(e.inputs, ClosedLoopInputs)
    assert setup.shared[0].paths == ("actuator_1.fluid.bulk_modulus", "actuator_2.fluid.bulk_modulus")
    np.testing.assert_allclose(np.asarray(e.inputs.theta_cmd.values), out["theta_cmd"], rtol=1e-12)
    assert sorted(e.data) == ["current_2", "lvdt_1"]
    # a record not at the loop's 1 kHz samples is refused, naming the file
    io.write_csv(folder / "loop.csv", ts * 2, out)
    with pytest.raises(ExperimentError, match=r"loop.csv.*must step by 1 ms"):
        load_experiments(_write(folder, text))


def test_defaults_without_fit_table_or_window(folder):
    text = GOOD.split("[parameters.")[0].replace("[fit]\nmethod = \"lm\"\nmax_iterations = 7\nrtol = 1e-6\n", "")
    text += '[parameters."load.damping"]\ninitial = "900 N s/m"\nlower = "10 N s/m"\nupper = "1e5 N s/m"\n'
    text += '[[experiment]]\ncsv = "rec.csv"\nrig = "single-actuator"\nfit = { x_load = "1 mm" }\n'
    with pytest.raises(ExperimentError, match="has no column 'x_load'"):
        load_experiments(_write(folder, text))
    setup = load_experiments(_write(folder, text.replace("x_load", "xp_1")))
    (e,) = setup.experiments
    assert e.name == "experiment1" and np.asarray(e.ts).size == 101 and not e.local
    assert setup.options.method == "lm" and setup.options.max_iterations == 50
    assert setup.options.coarse_factor is None  # the fit's own default (identification.fit.COARSE_FACTOR)
    assert isinstance(e.inputs.current, Constant)
    with_factor = text.replace("[parameters.", "[fit]\ncoarse_factor = 1\n\n[parameters.", 1).replace("x_load", "xp_1")
    assert load_experiments(_write(folder, with_factor)).options.coarse_factor == 1.0


# --------------------------------------------------------------------------------------------------
# Bad files: one line on stderr, exit 2, nothing written
# --------------------------------------------------------------------------------------------------

BAD = {
    "malformed TOML": (lambda t: t.replace('method = "lm"', "method = lm"), "malformed TOML"),
    "unknown top key": (lambda t: "colour = 1\n" + t, "colour: unknown key"),
    "unknown experiment key": (lambda t: t.replace('name = "step"', 'name = "step"\nwindoww = 1'),
                               "experiment.step.windoww: unknown key"),
    "unknown fit key": (lambda t: t.replace("rtol = 1e-6", "tolerance = 1e-6"), "fit.tolerance: unknown key"),
    "unknown method": (lambda t: t.replace('method = "lm"', 'method = "newton"'), "fit.method: 'newton' is not one"),
    "coarse factor below 1": (lambda t: t.replace("rtol = 1e-6", "rtol = 1e-6\ncoarse_factor = 0.5"),
                              "fit.coarse_factor: 0.5 must be at least 1"),
    "coarse factor not a number": (lambda t: t.replace("rtol = 1e-6", "rtol = 1e-6\ncoarse_factor = \"10x\""),
                                   "fit.coarse_factor: expected a number"),
    "bad max_iterations": (lambda t: t.replace("max_iterations = 7", "max_iterations = 0"), "fit.max_iterations"),
    "unknown parameter key": (lambda t: t.replace('initial = "1.0 GPa"', 'initial = "1.0 GPa"\nstart = "1 GPa"'),
                              'parameters."actuator.fluid.bulk_modulus".start: unknown key'),
    "missing bound": (lambda t: t.replace('upper = "5 GPa"\n', ""),
                      'parameters."actuator.fluid.bulk_modulus".upper: missing'),
    "unknown parameter path": (lambda t: t.replace('"actuator.fluid.bulk_modulus"', '"actuator.fluid.bulk_modulous"'),
                               "unknown parameter 'actuator.fluid.bulk_modulous': no 'bulk_modulous'"),
    "unquoted dotted path": (lambda t: t.replace('[parameters."actuator.fluid.bulk_modulus"]',
                                                 "[parameters.actuator.fluid.bulk_modulus]"), "quote a dotted path"),
    "group, not parameter": (lambda t: t.replace('"actuator.fluid.bulk_modulus"', '"actuator.fluid"'),
                             "is a group, not a parameter"),
    "unknown override": (lambda t: t.replace("actuator.supply.pressure", "actuator.supply.presure"),
                         "unknown parameter 'actuator.supply.presure'"),
    "override without unit": (lambda t: t.replace('"2000 psi"', "2000"), "has no unit"),
    "override bad group": (lambda t: t.replace('load.stiffness = "2e6 N/m"', 'surface.inertia = "1 kg m^2"'),
                           "surface: not a parameter group of the single-actuator rig"),
    "bounds inverted": (lambda t: t.replace('lower = "0.3 GPa"', 'lower = "6 GPa"'),
                        "lower '6 GPa' must be below upper '5 GPa'"),
    "initial outside": (lambda t: t.replace('initial = "1.0 GPa"', 'initial = "7 GPa"'),
                        "initial: '7 GPa' is not strictly between"),
    "initial on a bound": (lambda t: t.replace('initial = "1.0 GPa"', 'initial = "0.3 GPa"'), "not strictly between"),
    "below physical bound": (lambda t: t.replace('lower = "0.3 GPa"', 'lower = "-1 GPa"'),
                             "lower: '-1 GPa' is below the physical bound"),
    "local bounds inverted": (lambda t: t.replace('lower = "-1 mm"', 'lower = "2 mm"'),
                              'experiment.step.local."actuator.lvdt.offset": lower'),
    "missing unit": (lambda t: t.replace('initial = "1.0 GPa"', "initial = 1.0e9"),
                     "initial: 1000000000.0 has no unit"),
    "missing unit in string": (lambda t: t.replace('initial = "1.0 GPa"', 'initial = "1e9"'), "'1e9' has no unit"),
    "unknown unit": (lambda t: t.replace('initial = "1.0 GPa"', 'initial = "1.0 GPascal"'), "unknown unit 'GPascal'"),
    "wrong dimension": (lambda t: t.replace('initial = "1.0 GPa"', 'initial = "1.0 mm"'),
                        "initial: '1.0 mm': unit 'mm' is a length, expected a pressure"),
    "fitted channel not in CSV": (lambda t: t.replace('p_a_1 = "1 %"', 'p_b_2 = "1 %"'),
                                  "experiment.step.fit.p_b_2: unknown key"),
    "fitted channel CSV lacks": (lambda t: t.replace('p_a_1 = "1 %"', 'force_1 = "1 %"'),
                                 "experiment.step.fit.force_1:.*has no column 'force_1'"),
    "no fitted channel": (lambda t: t.replace('fit = { xp_1 = "0.01 mm", p_a_1 = "1 %" }', "fit = {}"),
                          "no fitted channels"),
    "input column CSV lacks": (lambda t: t.replace('{ current_1 = "current_1" }', '{ current_1 = "i_valve" }'),
                               "experiment.step.inputs.current_1:.*has no column 'i_valve'"),
    "input of another rig": (lambda t: t.replace('{ current_1 = "current_1" }', '{ hinge_moment = "hinge_moment" }'),
                             "experiment.step.inputs.hinge_moment: unknown key"),
    "input of wrong dimension": (lambda t: t.replace('{ current_1 = "current_1" }', '{ current_1 = "xp_1" }'),
                                 "column 'xp_1' is a length, input current_1 needs a current"),
    "sigma zero": (lambda t: t.replace('xp_1 = "0.01 mm"', 'xp_1 = "0 mm"'), "experiment.step.fit.xp_1: sigma"),
    "sigma negative": (lambda t: t.replace('xp_1 = "0.01 mm"', 'xp_1 = "-0.01 mm"'), "experiment.step.fit.xp_1: '-0.01 mm': a standard deviation must not be negative"),
    "sigma % of a flat channel": (lambda t: t.replace('p_a_1 = "1 %"', 'mode_1 = "1 %"'),
                                  "fit.mode_1: sigma '1 %' of the channel's peak-to-peak"),
    "sigma without unit": (lambda t: t.replace('xp_1 = "0.01 mm"', "xp_1 = 0.01"), "0.01 has no unit"),
    "sigma wrong dimension": (lambda t: t.replace('xp_1 = "0.01 mm"', 'xp_1 = "1 psi"'),
                              "is a pressure, expected a length"),
    "window too short": (lambda t: t.replace('["10 ms", "60 ms"]', '["10 ms", "18 ms"]'),
                         "experiment.step.window: 9 samples .* at least 10"),
    "window inverted": (lambda t: t.replace('["10 ms", "60 ms"]', '["60 ms", "10 ms"]'), "must be before end"),
    "window without unit": (lambda t: t.replace('["10 ms", "60 ms"]', "[0.01, 0.06]"), "window: 0.01 has no unit"),
    "window not a pair": (lambda t: t.replace('["10 ms", "60 ms"]', '["10 ms"]'), "expected \\[start, end\\]"),
    "unknown rig": (lambda t: t.replace('rig = "single-actuator"', 'rig = "tri-actuator"'),
                    "experiment.step.rig: 'tri-actuator' is not one of"),
    "missing rig": (lambda t: t.replace('rig = "single-actuator"\n', ""), "experiment.step.rig: missing"),
    "bad name": (lambda t: t.replace('name = "step"', 'name = "a/b"'), "experiment\\[1\\].name"),
    "no experiments": (lambda t: t.split("[[experiment]]")[0], "experiment: no experiments"),
    "missing CSV": (lambda t: t.replace('csv = "rec.csv"', 'csv = "nothere.csv"'),
                    "experiment.step.csv: no such file .*nothere.csv"),
}


def _assert_refused(capsys, folder, argv, pattern, out):
    import re

    before = sorted(p.name for p in folder.iterdir())
    assert main(argv) == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("fcsjax: error: "), err
    assert re.search(pattern, lines[0]), (pattern, lines[0])
    assert not out.exists()
    assert sorted(p.name for p in folder.iterdir()) == before  # nothing left, not even a temporary folder
    return lines[0]


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_experiment_file_is_one_line_and_writes_nothing(capsys, folder, case):
    edit, pattern = BAD[case]
    toml = _write(folder, edit(GOOD))
    out = folder / "out"
    line = _assert_refused(capsys, folder, ["fit", str(toml), "--out", str(out)], pattern, out)
    if case != "missing CSV":
        assert str(toml) in line  # names the file


@pytest.mark.parametrize("content, pattern", [
    ("time [s],xp_1 [mm],current_1 [mA]\n0,0,0\n0.001,nan,0\n", r"rec\.csv:3: column 'xp_1': nan is not a finite"),
    ("time [s],xp_1 [mm],current_1 [mA]\n0,0,0\n0,1,0\n", r"rec\.csv:3: time 0.0 does not increase"),
    ("time [s],xp_1 [furlong],current_1 [mA]\n0,0,0\n", r"rec\.csv:1: column 'xp_1': unknown unit 'furlong'"),
    ("time [s],xp_1 [psi],current_1 [mA]\n0,0,0\n", r"rec\.csv:1: column 'xp_1': unit 'psi' is a pressure"),
    ("time [s],xp_1,current_1 [mA]\n0,0,0\n", r"rec\.csv:1: column 2 header 'xp_1' is not 'name \[unit\]'"),
])
def test_bad_csv_passes_read_csv_message_through(capsys, folder, content, pattern):
    (folder / "rec.csv").write_text(content)
    toml = _write(folder, GOOD)
    _assert_refused(capsys, folder, ["fit", str(toml), "--out", str(folder / "out")], pattern, folder / "out")


def test_more_experiments_must_share_the_parameter_tree_and_have_distinct_names(capsys, folder):
    second = GOOD[GOOD.index("[[experiment]]"):]
    toml = _write(folder, GOOD + second)
    _assert_refused(capsys, folder, ["fit", str(toml), "--out", str(folder / "o")], "'step' is used by another",
                    folder / "o")
    toml = _write(folder, GOOD + second.replace('"step"', '"two"').replace('"single-actuator"', '"active-active"')
                  .replace('load.stiffness = "2e6 N/m"', ""))
    _assert_refused(capsys, folder, ["fit", str(toml), "--out", str(folder / "o")],
                    "experiment.two.rig: 'active-active' differs from the first experiment's 'single-actuator' in its "
                    "parameters", folder / "o")


def test_open_and_closed_loop_records_of_one_actuator_in_one_file(folder):
    """A rig record and a record of the same actuator under its lane share the actuator's parameters;
    each experiment may set its own solver settings."""
    from fcsjax.solve.closed_loop import ClosedLoop

    second = GOOD[GOOD.index("[[experiment]]"):].replace('"step"', '"loop"').replace(
        'rig = "single-actuator"', 'rig = "single-actuator-closed-loop"\nsolver = { rtol = 1e-7, max_steps = 40000 }'
    ).replace('inputs = { current_1 = "current_1" }\n', "").replace('[experiment.local."actuator.lvdt.offset"]',
                                                                   '[experiment.local."actuator.lvdt.gain_error"]').replace(
        'initial = "0 mm"\nlower = "-1 mm"\nupper = "1 mm"', 'initial = 0.0\nlower = -0.1\nupper = 0.1')
    setup = load_experiments(_write(folder, GOOD + second))
    assert setup.rig == "single-actuator + single-actuator-closed-loop"
    assert setup.rigs == ("single-actuator", "single-actuator-closed-loop")
    step, loop = setup.experiments
    assert isinstance(step.system, Rig) and isinstance(loop.system, ClosedLoop)
    assert step.config is None and (loop.config.rtol, loop.config.max_steps) == (1e-7, 40000)
    assert setup.names() == ["actuator.fluid.bulk_modulus", "actuator.lvdt.offset@step", "actuator.lvdt.gain_error@loop"]
    with pytest.raises(ExperimentError, match=r"experiment\.loop\.solver\.method: unknown key \(allowed here: rtol"):
        load_experiments(_write(folder, GOOD + second.replace("rtol = 1e-7", 'method = "rodas3"')))


def test_an_input_written_as_a_signal(folder):
    """An experiment's input may be a signal written out as in a scenario (a bench's step programme
    that was not logged), instead of a CSV column; its errors name the experiment's key."""
    from fcsjax.physics.signals import Sequence

    text = GOOD.replace('inputs = { current_1 = "current_1" }',
                        'inputs = { current_1 = { type = "sequence", steps = [{ time = "20 ms", value = "1 mA" }, '
                        '{ time = "40 ms", value = "-0.5 mA", ramp = "5 ms" }] } }')
    (e,) = load_experiments(_write(folder, text)).experiments
    assert isinstance(e.inputs.current, Sequence)
    np.testing.assert_allclose([float(e.inputs.current(t)) for t in (0.01, 0.03, 0.0425, 0.05)],
                               [0.0, 1e-3, 0.25e-3, -0.5e-3], atol=1e-15)
    with pytest.raises(ExperimentError, match=r"experiment\.step\.inputs\.current_1\.steps\[2\]\.time: .*not after"):
        load_experiments(_write(folder, text.replace('"40 ms"', '"10 ms"')))


def test_a_parameter_fitted_twice_is_refused(capsys, folder):
    twice = GOOD.replace('[experiment.local."actuator.lvdt.offset"]', '[experiment.local."actuator.fluid.bulk_modulus"]'
                         ).replace('initial = "0 mm"\nlower = "-1 mm"\nupper = "1 mm"',
                                   'initial = "1 GPa"\nlower = "0.5 GPa"\nupper = "2 GPa"')
    _assert_refused(capsys, folder, ["fit", str(_write(folder, twice)), "--out", str(folder / "o")],
                    'experiment.step.local."actuator.fluid.bulk_modulus": fits actuator.fluid.bulk_modulus, which '
                    'parameters."actuator.fluid.bulk_modulus" fits for every experiment', folder / "o")
    plant = GOOD.replace('rig = "single-actuator"', 'rig = "active-active"').replace('load.stiffness = "2e6 N/m"', "")
    plant += '[parameters."actuator_2.fluid.bulk_modulus"]\ninitial = "1 GPa"\nlower = "0.5 GPa"\nupper = "2 GPa"\n'
    _assert_refused(capsys, folder, ["fit", str(_write(folder, plant)), "--out", str(folder / "o")],
                    'parameters."actuator_2.fluid.bulk_modulus": fits actuator_2.fluid.bulk_modulus a second time '
                    '\\(parameters."actuator.fluid.bulk_modulus" fits it already\\)', folder / "o")


def test_a_tied_parameter_takes_the_same_fitted_value(capsys, folder):
    """``tied`` gives other paths of the same unit the fitted value (a seal's Coulomb level: Fs = Fc);
    an unknown path, another unit or a path tied twice is refused in one line."""
    coulomb = ('[parameters."actuator.cylinder.coulomb_friction"]\ninitial = "300 N"\nlower = "1 N"\n'
               'upper = "20 kN"\ntied = ["actuator.cylinder.static_friction"]\n')
    text = GOOD.replace("[[experiment]]", coulomb + "\n[[experiment]]", 1)
    setup = load_experiments(_write(folder, text))
    fp = setup.shared[1]
    assert fp.paths == ("actuator.cylinder.coulomb_friction", "actuator.cylinder.static_friction")
    assert (fp.initial, fp.lower, fp.upper) == (300.0, 1.0, 2e4)
    fitted = setup.with_estimates(np.array([1.2e9, 950.0]))
    assert float(fitted.actuator.cylinder.coulomb_friction) == float(fitted.actuator.cylinder.static_friction) == 950.0
    for tied, pattern in ((r'["actuator.cylinder.stiction"]', r"tied: unknown parameter 'actuator\.cylinder\.stiction'"),
                          (r'["actuator.cylinder.friction"]', r"tied: actuator\.cylinder\.friction is in N s/m, "
                                                              r"actuator\.cylinder\.coulomb_friction in N"),
                          (r'["actuator.cylinder.static_friction", "actuator.cylinder.static_friction"]',
                           "is tied twice"),
                          ('"actuator.cylinder.static_friction"', "tied: expected a list of parameter paths")):
        bad = text.replace('["actuator.cylinder.static_friction"]', tied)
        _assert_refused(capsys, folder, ["fit", str(_write(folder, bad)), "--out", str(folder / "o")], pattern,
                        folder / "o")


def test_a_csv_with_a_byte_order_mark_is_read(folder):
    """A spreadsheet's UTF-8 byte-order mark before the header is not part of the first column's name."""
    raw = (folder / "rec.csv").read_bytes()
    (folder / "rec.csv").write_bytes(b"\xef\xbb\xbf" + raw)
    setup = load_experiments(_write(folder, GOOD))
    assert sorted(setup.experiments[0].data) == ["p_a_1", "xp_1"]


def test_nothing_to_fit(capsys, folder):
    text = GOOD.replace('[parameters."actuator.fluid.bulk_modulus"]\ninitial = "1.0 GPa"\nlower = "0.3 GPa"\n'
                        'upper = "5 GPa"\n', "")
    text = text.split("[experiment.local")[0]
    toml = _write(folder, text)
    _assert_refused(capsys, folder, ["fit", str(toml), "--out", str(folder / "o")], "nothing to fit", folder / "o")


def test_bad_paths(capsys, folder, tmp_path):
    toml = _write(folder, GOOD)
    _assert_refused(capsys, folder, ["fit", str(folder / "none.toml"), "--out", str(folder / "o")],
                    "none.toml: no such file", folder / "o")
    _assert_refused(capsys, folder, ["fit", str(toml), "--out", str(folder / "no" / "o")], "does not exist",
                    folder / "no" / "o")
    (folder / "afile").write_text("x")
    assert main(["fit", str(toml), "--out", str(folder / "afile")]) == 2
    assert "exists and is not a folder" in capsys.readouterr().err
    assert (folder / "afile").read_text() == "x"


def test_traceback_flag_raises(folder):
    toml = _write(folder, GOOD.replace('"1.0 GPa"', '"1.0 mm"'))
    with pytest.raises(ExperimentError, match="expected a pressure"):
        main(["fit", str(toml), "--out", str(folder / "o"), "--traceback"])


# --------------------------------------------------------------------------------------------------
# The write path, with the fit and the simulation replaced by stand-ins (no compile)
# --------------------------------------------------------------------------------------------------


def _fake_outputs(experiments, level):
    return [{c: np.asarray(e.data[c]) + level for c in e.channels()} for e in experiments]


def _fake_fit(experiments, shared, **kw):
    from identification.fit import FitResult

    everything = list(shared) + [fp for e in experiments for fp in e.local]
    n = len(everything)
    for it, c in enumerate([100.0, 10.0, 1.0]):
        kw["progress"](it, c)
    return FitResult(
        names=[fp.name for fp in everything], estimates=np.array([1.4e9, 1e-4][:n]), initial=np.array(
            [fp.initial for fp in everything]), std_errors=np.array([1e7, math.inf][:n]),
        correlation=np.full((n, n), np.nan), cost_initial=100.0, cost_final=1.0, iterations=3, converged=True,
        wall_s=0.1, history=[100.0, 10.0, 1.0], rms_residual={"step/xp_1": 1e-5, "step/p_a_1": 1e3},
        residual_variance=1.01, n_residuals=102, stopped="cost changed less than rtol",
        identifiability=["actuator.lvdt.offset@step is poorly determined (standard error inf against 0.0001)"],
        fitted_outputs=_fake_outputs(experiments, 1e-6), initial_outputs=_fake_outputs(experiments, 1e-5),
        diagnostics=dict(consistency=dict(applicable=False, why="one experiment: nothing to compare"), whiteness={}))


@pytest.fixture
def stand_ins(monkeypatch):

    import identification.fit

    stand_in(monkeypatch, identification.fit, "fit", _fake_fit)
    # nothing is simulated after the fit (its outputs are the residuals' own): a simulation would fail here
    monkeypatch.setattr(sys.modules["fcsjax.solve.simulate"], "simulate_arrays", None)
    monkeypatch.setenv("FCSJAX_CACHE_DIR", "")


def test_writes_results_together(capsys, folder, stand_ins):
    toml = _write(folder, GOOD)
    out = folder / "results"
    assert main(["fit", str(toml), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "fcsjax: fit: iteration 1 cost 1.000e+01" in printed
    assert "actuator.fluid.bulk_modulus = 1.4e+09 +- 1e+07 Pa" in printed and "converged" in printed
    assert "identifiability: actuator.lvdt.offset@step is poorly determined" in printed
    assert sorted(p.name for p in out.iterdir()) == ["cost.png", "fit.json", "fit_step.png", "fitted_parameters.toml",
                                                     "residuals_step.png"]
    assert sorted(p.name for p in folder.iterdir()) == ["exp.toml", "rec.csv", "results"]  # no temporary left
    rep = json.loads((out / "fit.json").read_text())
    for key in ("parameters", "correlation", "cost_initial", "cost_final", "iterations", "coarse_iterations", "converged",
                "stopped", "wall_s", "rms_residual", "residual_variance", "identifiability", "units", "consistency",
                "whiteness"):
        assert key in rep
    assert rep["units"] == {"cost_initial": "1", "cost_final": "1", "history": "1", "residual_variance": "1",
                            "wall_s": "s"}
    bm = rep["parameters"]["actuator.fluid.bulk_modulus"]
    assert bm == {**bm, "estimate": 1.4e9, "unit": "Pa", "std_error": 1e7, "initial": 1e9}
    assert rep["parameters"]["actuator.lvdt.offset@step"]["std_error"] is None  # inf -> null
    assert rep["correlation"]["names"] == ["actuator.fluid.bulk_modulus", "actuator.lvdt.offset@step"]
    assert rep["correlation"]["matrix"] == [[None, None], [None, None]]
    assert rep["rms_residual"]["step/xp_1"] == {"value": 1e-5, "unit": "m"}
    assert rep["rms_residual"]["step/p_a_1"] == {"value": 1e3, "unit": "Pa"}
    assert (out / "fit_step.png").read_bytes()[:4] == b"\x89PNG"
    assert (out / "residuals_step.png").read_bytes()[:4] == b"\x89PNG"
    fitted = load_rig_params(out / "fitted_parameters.toml")
    assert float(fitted.actuator.fluid.bulk_modulus) == 1.4e9
    assert float(fitted.load.stiffness) == 2e6  # the overrides all experiments agree on
    assert float(fitted.actuator.supply.pressure) == pytest.approx(2000 * PSI)
    assert float(fitted.actuator.lvdt.offset) == 0.0  # a local estimate is the experiment's own
    # again into the existing folder: files replaced
    assert main(["fit", str(toml), "--out", str(out)]) == 0
    assert sorted(p.name for p in folder.iterdir()) == ["exp.toml", "rec.csv", "results"]


def test_failure_while_writing_leaves_nothing(capsys, folder, stand_ins, monkeypatch):
    import identification.report

    def broken(path, history):
        raise OSError("disk full")

    monkeypatch.setattr(identification.report, "plot_cost", broken)
    toml = _write(folder, GOOD)
    assert main(["fit", str(toml), "--out", str(folder / "results")]) == 2
    assert capsys.readouterr().err.strip() == "fcsjax: error: disk full"
    assert sorted(p.name for p in folder.iterdir()) == ["exp.toml", "rec.csv"]


def test_ctrl_c_writes_the_best_point_and_exits_130_at_once(capsys, folder, monkeypatch):
    """Ctrl-C while the fit is busy (here: a stand-in that has reached one point and then waits, as
    a fit inside a long solve does): the command returns 130 within a second or so, with fit.json and
    fitted_parameters.toml of the best point reached, marked interrupted."""
    import _thread
    import threading
    import time

    import identification.fit
    from identification.fit import fit as real_fit  # noqa: F401 - the stand-in replaces it

    reached = threading.Event()

    def busy_fit(experiments, shared, **kw):
        state, stop = kw["state"], kw["stop"]
        everything = list(shared) + [fp for e in experiments for fp in e.local]
        n = sum(int(e.data[c].shape[0]) for e in experiments for c in e.channels())
        u = jnp.asarray([fp.to_u(fp.initial) for fp in everything])
        rng = np.random.default_rng(0)
        state.history.append(12.0)
        kw["progress"](0, 12.0)
        state.reached(u, rng.normal(size=n), True, rng.normal(size=(n, len(everything))))
        reached.set()
        t0 = time.monotonic()
        while not stop.is_set() and time.monotonic() - t0 < 30:  # a solve that ends only when told
            time.sleep(0.01)
        raise KeyboardInterrupt

    stand_in(monkeypatch, identification.fit, "fit", busy_fit)
    monkeypatch.setenv("FCSJAX_CACHE_DIR", "")
    threading.Thread(target=lambda: (reached.wait(30), _thread.interrupt_main()), daemon=True).start()
    toml = _write(folder, GOOD)
    out = folder / "results"
    t0 = time.monotonic()
    assert main(["fit", str(toml), "--out", str(out)]) == 130
    assert time.monotonic() - t0 < 20
    err = capsys.readouterr().err
    assert "interrupted after 1 iteration(s): writing the best parameters so far" in err and err.endswith("interrupted\n")
    rep = json.loads((out / "fit.json").read_text())
    assert rep["stopped"].startswith("interrupted") and rep["converged"] is False
    assert rep["parameters"]["actuator.fluid.bulk_modulus"]["estimate"] == pytest.approx(1e9)
    assert (out / "fitted_parameters.toml").exists()


def test_ctrl_c_before_the_first_evaluation_writes_nothing(capsys, folder, monkeypatch):
    import identification.fit

    def interrupted_fit(experiments, shared, **kw):
        raise KeyboardInterrupt

    stand_in(monkeypatch, identification.fit, "fit", interrupted_fit)
    toml = _write(folder, GOOD)
    assert main(["fit", str(toml), "--out", str(folder / "results")]) == 130
    assert "nothing written" in capsys.readouterr().err
    assert not (folder / "results").exists()


def test_help_lists_fit(capsys):
    assert main(["fit", "--help"]) == 0
    assert "EXPERIMENT.toml" in capsys.readouterr().out


# --------------------------------------------------------------------------------------------------
# End to end (slow: compiles the forward-mode Jacobian of the rig simulation)
# --------------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_fit_recovers_a_synthetic_rig_record(tmp_path, capsys):
    from fcsjax.files import parameters as fparams
    from fcsjax.physics.params import get, replace
    from fcsjax.physics.signals import Chirp, Step, Sum
    from fcsjax.physics.system import RigInputs
    from fcsjax.solve.simulate import SolverConfig
    from identification.fit import Experiment, simulate_experiment

    truth = replace(RigParams(), "load.stiffness", 2e6)
    ts = jnp.linspace(0.0, 0.15, 601)  # 0.25 ms
    inputs = RigInputs(current=Sum((Step(0.01, 1e-3), Chirp(amplitude=1.5e-3, f0=10.0, f1=300.0, duration=0.1,
                                                            start=0.04))))
    tr = simulate_experiment(Experiment(Rig(), truth, inputs, ts, {}, {}), truth, SolverConfig(adjoint="forward"))
    assert bool(tr.ok)
    rng = np.random.default_rng(7)
    record = {c: np.asarray(v) for c, v in tr.outputs.items()}
    for c in ("xp_1", "p_a_1", "p_b_1"):
        record[c] = record[c] + 0.01 * np.ptp(record[c]) * rng.normal(size=record[c].shape)
    io.write_csv(tmp_path / "chirp.csv", np.asarray(ts), record)

    paths = ["actuator.fluid.bulk_modulus", "actuator.ehsv.area_gradient"]
    si = {"actuator.fluid.bulk_modulus": "Pa", "actuator.ehsv.area_gradient": "m"}
    text = "[fit]\nmax_iterations = 40\n\n"
    for p in paths:
        v = get(truth, p)
        text += (f'[parameters."{p}"]\ninitial = "{1.3 * v!r} {si[p]}"\nlower = "{0.2 * v!r} {si[p]}"\n'
                 f'upper = "{5 * v!r} {si[p]}"\n\n')
    text += ('[[experiment]]\nname = "chirp"\ncsv = "chirp.csv"\nrig = "single-actuator"\n'
             'inputs = { current_1 = "current_1" }\nfit = { xp_1 = "1 %", p_a_1 = "1 %", p_b_1 = "1 %" }\n'
             '[experiment.parameters]\nload.stiffness = "2e6 N/m"\n')
    toml = tmp_path / "exp.toml"
    toml.write_text(text)
    out = tmp_path / "fit"
    assert main(["fit", str(toml), "--out", str(out)]) == 0, capsys.readouterr().err
    printed = capsys.readouterr().out
    assert "fcsjax: fit: iteration 0 cost" in printed
    rep = json.loads((out / "fit.json").read_text())
    assert rep["converged"] and rep["cost_final"] < 0.2 * rep["cost_initial"]
    for p in paths:
        entry, tv = rep["parameters"][p], get(truth, p)
        assert abs(entry["estimate"] - tv) <= 0.03 * tv, (p, entry, tv)
        assert entry["unit"] == si[p] and entry["std_error"] > 0
    assert set(rep["rms_residual"]) == {"chirp/xp_1", "chirp/p_a_1", "chirp/p_b_1"}
    assert all(rep["whiteness"][k]["white"] for k in rep["rms_residual"]), rep["whiteness"]  # noise, nothing else
    assert rep["consistency"]["applicable"] is False
    assert sorted(p.name for p in out.iterdir()) == ["cost.png", "fit.json", "fit_chirp.png", "fitted_parameters.toml",
                                                     "residuals_chirp.png"]
    fitted = load_rig_params(out / "fitted_parameters.toml")
    for p in paths:
        assert float(get(fitted, p)) == pytest.approx(rep["parameters"][p]["estimate"], rel=1e-12)
    assert float(fitted.load.stiffness) == 2e6
    back = fparams.load(out / "fitted_parameters.toml", RigParams())
    for p in paths:
        assert float(get(back, p)) == pytest.approx(rep["parameters"][p]["estimate"], rel=1e-12)


@pytest.mark.slow
def test_fit_of_a_closed_loop_record(tmp_path, capsys):
    """A record of the closed surface (what a flight control computer logs, at its 1 kHz samples) made
    by `fcsjax simulate`, then `fcsjax fit` of the valves' area gradient (both actuators tied) from
    30 % off: through the trim, the lanes and the held currents."""
    scen = tmp_path / "loop.toml"
    scen.write_text("""
[simulation]
rig = "closed-loop"
duration = "0.3 s"
sample_time = "1 ms"
[inputs.theta_cmd]
type = "step"
time = "0.05 s"
after = "1.5 deg"
[inputs]
hinge_moment = "2000 N m"
[parameters.actuator_1.ehsv]
area_gradient = "12 mm"
[parameters.actuator_2.ehsv]
area_gradient = "12 mm"
[noise]
seed = 4
theta_s = "1 %"
current_1 = "1 %"
current_2 = "1 %"
""")
    assert main(["simulate", str(scen), "--csv", str(tmp_path / "loop.csv")]) == 0, capsys.readouterr().err
    _, rec = io.read_csv(tmp_path / "loop.csv")
    assert {"theta_cmd", "lvdt_1", "error_2", "ram_cmd_1"} <= set(rec)
    exp = tmp_path / "exp.toml"
    exp.write_text("""
[fit]
max_iterations = 20
[parameters."actuator.ehsv.area_gradient"]
initial = "15.6 mm"
lower = "3 mm"
upper = "50 mm"
[[experiment]]
name = "step"
csv = "loop.csv"
rig = "closed-loop"
interpolation = "linear"
inputs = { theta_cmd = "theta_cmd", hinge_moment = "hinge_moment" }
fit = { theta_s = "1 %", current_1 = "1 %", current_2 = "1 %" }
""")
    out = tmp_path / "fit"
    assert main(["fit", str(exp), "--out", str(out)]) == 0, capsys.readouterr().err
    rep = json.loads((out / "fit.json").read_text())
    entry = rep["parameters"]["actuator.ehsv.area_gradient"]
    assert rep["converged"]
    assert abs(entry["estimate"] - 0.012) <= 0.03 * 0.012, entry
    assert abs(entry["estimate"] - 0.012) <= 3 * entry["std_error"], entry


def test_rig_closed_loop_record_loads(folder):
    ts, out = _record()
    out["theta_cmd"] = 0.05 * np.sin(2 * np.pi * 3 * ts)
    out["lvdt_1"] = out["xp_1"]
    io.write_csv(folder / "rigloop.csv", ts, out)
    text = GOOD.replace('rig = "single-actuator"', 'rig = "single-actuator-closed-loop"').replace(
        'csv = "rec.csv"', 'csv = "rigloop.csv"').replace(
        'inputs = { current_1 = "current_1" }', 'inputs = { theta_cmd = "theta_cmd", external_force = "external_force" }'
    ).replace('fit = { xp_1 = "0.01 mm", p_a_1 = "1 %" }', 'fit = { lvdt_1 = "0.01 mm", current_1 = "1 %" }')
    setup = load_experiments(_write(folder, text))
    (e,) = setup.experiments
    from fcsjax.solve.closed_loop import ClosedLoop, RigClosedLoopInputs

    assert isinstance(e.system, ClosedLoop) and e.system.n_lanes == 1 and isinstance(e.inputs, RigClosedLoopInputs)
    assert setup.shared[0].paths == ("actuator.fluid.bulk_modulus",)
    assert float(e.params.load.stiffness) == 2e6
    bad = text.replace('lvdt_1 = "0.01 mm"', 'lvdt_2 = "0.01 mm"')
    with pytest.raises(ExperimentError, match="fit.lvdt_2: unknown key"):
        load_experiments(_write(folder, bad))


@pytest.mark.slow
def test_fit_of_a_rig_closed_loop_record(tmp_path, capsys):
    """The same for one actuator on the rig under its own lane: the bulk modulus from 30 % off, seen in
    the loop's response to a command step against the rig's spring."""
    scen = tmp_path / "rigloop.toml"
    scen.write_text("""
[simulation]
rig = "single-actuator-closed-loop"
duration = "0.3 s"
sample_time = "1 ms"
[inputs.theta_cmd]
type = "step"
time = "0.05 s"
after = "1 deg"
[inputs]
external_force = "-1 kN"
[parameters.actuator.fluid]
bulk_modulus = "1.1 GPa"
[parameters.load]
stiffness = "2e6 N/m"
mass = "20 kg"
[noise]
seed = 5
xp_1 = "1 %"
p_a_1 = "1 %"
p_b_1 = "1 %"
""")
    assert main(["simulate", str(scen), "--csv", str(tmp_path / "rigloop.csv")]) == 0, capsys.readouterr().err
    exp = tmp_path / "exp.toml"
    exp.write_text("""
[fit]
max_iterations = 20
[parameters."actuator.fluid.bulk_modulus"]
initial = "1.43 GPa"
lower = "0.3 GPa"
upper = "5 GPa"
[[experiment]]
name = "step"
csv = "rigloop.csv"
rig = "single-actuator-closed-loop"
interpolation = "linear"
inputs = { theta_cmd = "theta_cmd", external_force = "external_force" }
fit = { xp_1 = "1 %", p_a_1 = "1 %", p_b_1 = "1 %" }
[experiment.parameters]
load.stiffness = "2e6 N/m"
load.mass = "20 kg"
""")
    out = tmp_path / "fit"
    assert main(["fit", str(exp), "--out", str(out)]) == 0, capsys.readouterr().err
    rep = json.loads((out / "fit.json").read_text())
    entry = rep["parameters"]["actuator.fluid.bulk_modulus"]
    assert rep["converged"]
    assert abs(entry["estimate"] - 1.1e9) <= 0.03 * 1.1e9, entry
    assert abs(entry["estimate"] - 1.1e9) <= 3 * entry["std_error"], entry


def _air_records(tmp_path, air: float, capsys) -> None:
    """Two records of one actuator made by `fcsjax simulate` with noise: on the rig open loop at 2000 psi
    (a multisine current), and under its lane at 3000 psi (a command sine), with ``air`` entrained."""

    def scenario(rig, inputs, pressure):
        return (f'[simulation]\nrig = "{rig}"\nduration = "0.2 s"\nsample_time = "1 ms"\nline_modes = 1\n{inputs}\n'
                f'[parameters]\nactuator.fluid.air_fraction = {air!r}\nactuator.supply.pressure = "{pressure}"\n'
                f'load.stiffness = "2e6 N/m"\n[noise]\nseed = {int(air * 1000) + 3}\nxp_1 = "0.5 %"\n'
                'p_a_1 = "0.5 %"\np_b_1 = "0.5 %"\n')
    (tmp_path / "open.toml").write_text(scenario(
        "single-actuator", '[inputs.current_1]\ntype = "multisine"\namplitude = "0.6 mA"\nf0 = "5 Hz"\nf1 = "60 Hz"\n'
                           'components = 6\n', "2000 psi"))
    (tmp_path / "loop.toml").write_text(scenario(
        "single-actuator-closed-loop", '[inputs.theta_cmd]\ntype = "sine"\namplitude = "3 deg"\nfrequency = "8 Hz"\n',
        "3000 psi"))
    for name in ("open", "loop"):
        assert main(["simulate", str(tmp_path / f"{name}.toml"), "--csv", str(tmp_path / f"{name}.csv")]) == 0, \
            capsys.readouterr().err


@pytest.mark.slow
def test_mixed_records_fit_and_the_consistency_test_flags_entrained_air(tmp_path, capsys, monkeypatch):
    """An open-loop rig record and a closed-loop record of the same actuator fitted together (one bulk
    modulus shared, the air left out of the fitted model). Without air the experiments agree; with 5 %
    entrained air their own effective moduli differ (the air is softer at the lower pressure) by far
    more than their standard errors, and fit.json and the console say so."""
    monkeypatch.setenv("FCSJAX_CACHE_DIR", "")
    experiment = """
[fit]
max_iterations = 15
[parameters."actuator.fluid.bulk_modulus"]
initial = "1.1 GPa"
lower = "0.3 GPa"
upper = "3 GPa"
[[experiment]]
name = "open"
csv = "open.csv"
rig = "single-actuator"
line_modes = 1
inputs = { current_1 = "current_1" }
fit = { xp_1 = "0.5 %", p_a_1 = "0.5 %", p_b_1 = "0.5 %" }
[experiment.parameters]
actuator.supply.pressure = "2000 psi"
load.stiffness = "2e6 N/m"
[[experiment]]
name = "loop"
csv = "loop.csv"
rig = "single-actuator-closed-loop"
line_modes = 1
inputs = { theta_cmd = "theta_cmd" }
fit = { xp_1 = "0.5 %", p_a_1 = "0.5 %", p_b_1 = "0.5 %" }
[experiment.parameters]
actuator.supply.pressure = "3000 psi"
load.stiffness = "2e6 N/m"
"""
    reports = {}
    for air in (0.0, 0.05):
        folder = tmp_path / f"air{air}"
        folder.mkdir()
        _air_records(folder, air, capsys)
        (folder / "exp.toml").write_text(experiment)
        assert main(["fit", str(folder / "exp.toml"), "--out", str(folder / "fit")]) == 0, capsys.readouterr().err
        reports[air] = (json.loads((folder / "fit" / "fit.json").read_text()), capsys.readouterr().out)
    clean, printed = reports[0.0]
    assert clean["rig"] == "single-actuator + single-actuator-closed-loop" and clean["converged"]
    bm = clean["parameters"]["actuator.fluid.bulk_modulus"]
    assert abs(bm["estimate"] - 1.4e9) < 3 * bm["std_error"] + 1e-4 * 1.4e9
    assert clean["consistency"]["applicable"] and clean["consistency"]["consistent"], clean["consistency"]
    assert "the experiments disagree" not in printed
    aerated, printed = reports[0.05]
    # no start removes the disagreement: the verdict blames the model only after the global step
    assert aerated["status"] == "model_error_suspected" and not aerated["converged"], aerated["reason"]
    assert aerated["global_search"] is not None and "model_error_suspected" in printed
    cons = aerated["consistency"]
    assert not cons["consistent"] and cons["p_value"] < 1e-6, cons
    own = {k: v["actuator.fluid.bulk_modulus"] for k, v in cons["experiments"].items()}
    assert own["open"]["estimate"] < own["loop"]["estimate"]  # softer at 2000 psi than at 3000
    assert "identifiability: the experiments disagree" in printed


def _signalled(folder, sig, when, out):
    """``fcsjax fit`` of the folder's experiment in a subprocess (test_interrupts.signalled_when)."""
    from test_interrupts import signalled_when

    return signalled_when(["fit", str(folder / "exp.toml"), "--out", str(out)], sig, when)


def test_a_signal_at_any_moment_ends_the_fit_with_130_at_once(folder):
    """SIGINT during the compile and SIGTERM after the first iteration, to a real `fcsjax fit` in its
    own process: the signal acknowledged within 5 s each time (the worker's grace is 2 s) and exit 130,
    nothing written before the first evaluation, the best point (status interrupted) after it, the exit
    within 30 s (the plots' writing takes seconds on a loaded 2-core machine: 5.7 s from the signal to
    the exit on CI once). (A Ctrl-C during a compile once ended in SIGABRT: the worker thread inside
    XLA was taken for finished, and the interpreter shut down under it.)"""
    import signal

    _write(folder, GOOD)
    rc, ack, waited, text = _signalled(folder, signal.SIGINT, 4.0, folder / "early")
    assert rc == 130 and ack < 5 and waited < 5, (rc, ack, waited, text)
    assert "interrupted" in text and not (folder / "early").exists()
    rc, ack, waited, text = _signalled(folder, signal.SIGTERM,
                                       lambda lines: any("iteration 0 cost" in ln for ln in lines), folder / "late")
    assert rc == 130 and ack < 5 and waited < 30, (rc, ack, waited, text)
    rep = json.loads((folder / "late" / "fit.json").read_text())
    assert rep["status"] == "interrupted" and not rep["converged"]
    assert (folder / "late" / "fitted_parameters.toml").exists()
