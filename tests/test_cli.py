"""The command line, scenario files and the bench-schema CSV/PNG writers.

Every simulation compiles once per input *structure* and output length (~15-45 s), so all the
simulations here share one: sine, sine, step on the active-active system with 1501 output samples
(the default scenario: 1.5 s at 1 ms; the others: 0.15 s at 0.1 ms). Error paths fail before
simulating. The cross-process cache and the rig are checked in slow tests (``-m slow``).
"""

from __future__ import annotations

import os
import subprocess
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fcsjax
from fcsjax import scenario
from fcsjax.cli import main
from fcsjax.files import records as io
from fcsjax.files.cache import cacheable_error_checks
from fcsjax.physics.components import line

EXPECTED_HEADER = (
    ["time [s]", "theta_s [deg]", "omega_s [deg/s]", "hinge_moment [N m]", "force_fight [N]"]
    + [
        f"{n}_{k} [{u}]"
        for k in (1, 2)
        for n, u in [("current", "mA"), ("xp", "mm"), ("vp", "mm/s"), ("xv", "mm"), ("p_a", "psi"), ("p_b", "psi"),
                     ("p_supply", "psi"), ("p_inlet", "psi"), ("p_return", "psi"), ("q_supply", "gpm"),
                     ("q_return", "gpm"), ("force", "N"), ("mode", "1")]
    ]
)

# Same structure and output length (1501) as the default scenario: no new compile.
SCENARIO = """\
[simulation]
duration = "0.15 s"
sample_time = "0.1 ms"
rig = "active-active"

[inputs.current_1]
type = "sine"
amplitude = "2 mA"
frequency = "5 Hz"
start = "0.01 s"
{c1}
[inputs.current_2]
type = "sine"
amplitude = "2 mA"
frequency = "5 Hz"
start = "0.01 s"
offset = "0.005 mA"

[inputs.hinge_moment]
type = "step"
time = "0.1 s"
after = "1000 N m"
{hm}
{extra}
"""


def scenario_text(c1="", hm="", extra="", replace=None) -> str:
    """SCENARIO with lines added to [inputs.current_1] / [inputs.hinge_moment] / the end, and replacements."""
    text = SCENARIO.format(c1=c1, hm=hm, extra=extra)
    for old, new in (replace or {}).items():
        assert old in text
        text = text.replace(old, new)
    return text


@pytest.fixture(scope="module", autouse=True)
def cache_dir(tmp_path_factory):
    """A private persistent cache for the CLI runs here; JAX's cache settings restored afterwards."""
    from jax.experimental.compilation_cache import compilation_cache

    names = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
             "jax_persistent_cache_min_entry_size_bytes")
    saved = {n: getattr(jax.config, n) for n in names}
    d = tmp_path_factory.mktemp("jax-cache")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("FCSJAX_CACHE_DIR", str(d))
        yield d
    for n, v in saved.items():
        jax.config.update(n, v)
    compilation_cache.reset_cache()


@pytest.fixture(scope="module")
def default_run(tmp_path_factory):
    """The default scenario through the CLI, once for the module (this is the one compile)."""
    d = tmp_path_factory.mktemp("default")
    csv, png = d / "out.csv", d / "out.png"
    rc = main(["simulate", "--csv", str(csv), "--plot", str(png)])
    return rc, csv, png


def run(argv, capsys):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


# --------------------------------------------------------------------------------------------------
# Channel table
# --------------------------------------------------------------------------------------------------


def _output_names(system, p, inputs):
    return set(jax.eval_shape(lambda: system.outputs(0.0, system.guess(0.0, p, inputs), p, inputs)))


def test_channel_table_covers_every_output():
    aa = _output_names(fcsjax.ActiveActive(), fcsjax.Params(), fcsjax.PlantInputs())
    rig = _output_names(fcsjax.Rig(), fcsjax.RigParams(), fcsjax.RigInputs())
    loop = {"theta_cmd", "theta_ref"} | {f"{n}_{k}" for n in ("ram_cmd", "lvdt", "error") for k in (1, 2)}
    options = _output_names(fcsjax.ActiveActive(line_cavity="volume"), fcsjax.Params(), fcsjax.PlantInputs())
    assert options - aa == {f"cavity_{line}_{k}" for line in ("supply", "return") for k in (1, 2)}
    assert aa | rig | loop | options == set(io.CHANNELS)
    assert [c.column for c in io.columns(aa)] == EXPECTED_HEADER[1:]
    assert [c.column for c in io.columns(rig)][-2:] == ["x_load [mm]", "external_force [N]"]
    for c in io.CHANNELS.values():  # display and SI units of the same dimension
        fcsjax.physics.units.conversion_factor(c.unit, c.si_unit)


# --------------------------------------------------------------------------------------------------
# simulate: default scenario, round trip, overrides
# --------------------------------------------------------------------------------------------------


def test_default_scenario_writes_csv_and_png(default_run):
    rc, csv, png = default_run
    assert rc == 0
    header = csv.read_text().splitlines()[0].split(",")
    assert header == EXPECTED_HEADER
    data = np.loadtxt(csv, delimiter=",", skiprows=1)
    assert data.shape == (1501, len(EXPECTED_HEADER))
    assert np.all(np.isfinite(data))
    assert data[-1, 0] == pytest.approx(1.5)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in csv.parent.iterdir()) == ["out.csv", "out.png"]  # no temporary files left


def test_csv_round_trip_matches_simulation(default_run):
    _, csv, _ = default_run
    ts, outputs = io.read_csv(csv)
    tr = scenario.default_scenario().simulate()  # same structure: compiled already
    np.testing.assert_allclose(ts, np.asarray(tr.ts), rtol=1e-14, atol=0)
    assert set(outputs) == set(tr.outputs)
    for name, v in tr.outputs.items():
        np.testing.assert_allclose(outputs[name], np.asarray(v), rtol=1e-12, atol=1e-300, err_msg=name)
    # a visible force fight from the 0.005 mA mismatch
    assert np.max(np.abs(outputs["force_fight"])) > 100.0


def test_parameter_override_changes_result(tmp_path, capsys, default_run):
    base, changed = tmp_path / "base.toml", tmp_path / "changed.toml"
    base.write_text(scenario_text())
    changed.write_text(scenario_text(extra='[parameters.actuator.fluid]\nbulk_modulus = "1.2 GPa"\n'
                                           '[parameters.actuator_2.ehsv]\nnull_bias = "0.2 mA"\n'))
    rc, out, err = run(["simulate", base, "--csv", tmp_path / "base.csv"], capsys)
    assert rc == 0, err
    assert "peak force fight" in out and "equilibrium converged" in out
    rc, out, err = run(["simulate", changed, "--csv", tmp_path / "changed.csv"], capsys)
    assert rc == 0, err
    ts0, a = io.read_csv(tmp_path / "base.csv")
    ts1, b = io.read_csv(tmp_path / "changed.csv")
    np.testing.assert_array_equal(ts0, ts1)
    assert ts0.shape == (1501,) and ts0[-1] == pytest.approx(0.15)
    # 0.2 mA more null bias on actuator 2: a much larger force fight
    assert np.max(np.abs(b["force_fight"] - a["force_fight"])) > 500.0


def test_noise_is_added_to_the_written_record(tmp_path, capsys, default_run):
    """[noise] perturbs the written channels by the stated sigma, reproducibly per seed, and nothing else."""
    def simulate(name, noise):
        path = tmp_path / f"{name}.toml"
        path.write_text(scenario_text(extra=noise))
        rc, out, err = run(["simulate", path, "--csv", tmp_path / f"{name}.csv"], capsys)
        assert rc == 0, err
        return out, io.read_csv(tmp_path / f"{name}.csv")[1]

    _, clean = simulate("clean", "")
    noise = '[noise]\nseed = 3\nxp_1 = "0.01 mm"\np_a_1 = "1 %"\n'
    out, noisy = simulate("noisy", noise)
    assert "measurement noise (seed 3) on p_a_1, xp_1" in out
    _, again = simulate("again", noise)
    _, other = simulate("other", noise.replace("seed = 3", "seed = 4"))
    d_xp, d_pa = noisy["xp_1"] - clean["xp_1"], noisy["p_a_1"] - clean["p_a_1"]
    assert np.std(d_xp) == pytest.approx(1e-5, rel=0.1)  # 1501 samples: the std to ~2 %
    assert np.std(d_pa) == pytest.approx(0.01 * np.ptp(clean["p_a_1"]), rel=0.1)
    assert abs(np.corrcoef(d_xp, d_pa)[0, 1]) < 0.1  # independent channels
    for c in clean:
        if c not in ("xp_1", "p_a_1"):
            np.testing.assert_array_equal(noisy[c], clean[c], err_msg=c)
        np.testing.assert_array_equal(again[c], noisy[c], err_msg=c)
    assert not np.array_equal(other["xp_1"], noisy["xp_1"])


def test_compilation_cache_and_error_checks(default_run, cache_dir):
    # the CLI pointed JAX's persistent cache at $FCSJAX_CACHE_DIR before compiling
    assert jax.config.jax_compilation_cache_dir == str(cache_dir)
    assert jax.config.jax_persistent_cache_min_compile_time_secs == 0

    # and traced equinox's runtime checks without host callbacks (JAX does not persist those),
    # while checks traced elsewhere (after it) keep raising
    def check(x):
        return eqx.error_if(x, x < 0, "negative")

    with cacheable_error_checks():
        assert "callback" not in str(jax.make_jaxpr(lambda x: check(x))(jnp.asarray(1.0)))
        assert np.isnan(jax.jit(lambda x: check(x))(jnp.asarray(-1.0)))
    if "EQX_ON_ERROR" not in os.environ:
        assert "callback" in str(jax.make_jaxpr(lambda x: check(x))(jnp.asarray(1.0)))


def test_a_second_run_loads_its_traced_programs_instead_of_tracing(default_run, cache_dir, tmp_path):
    """The command kept its top-level programs' traces in the cache folder; a second run of the same
    structure (this process's programs dropped, as a new process has none) loads them, traces none,
    and writes the same file."""
    from fcsjax.files import cache

    rc, csv, _ = default_run
    assert rc == 0 and list((cache_dir / "traced").glob("*.pkl"))
    cache.clear_kept_programs()
    jax.clear_caches()
    before = dict(cache.TRACED_STATS)
    assert main(["simulate", "--csv", str(tmp_path / "again.csv")]) == 0
    assert cache.TRACED_STATS["loaded"] > before["loaded"] and cache.TRACED_STATS["exported"] == before["exported"]
    assert (tmp_path / "again.csv").read_text() == csv.read_text()


# --------------------------------------------------------------------------------------------------
# Errors: exit 2, one line naming the file and the key, no output file
# --------------------------------------------------------------------------------------------------

STEP = 'type = "step"\ntime = "0.1 s"\nafter = "1000 N m"'  # the hinge moment of SCENARIO
ERROR_CASES = {
    "unknown key in an input": ({"c1": 'amplitud = "2 mA"'}, ["inputs.current_1.amplitud", "unknown key"]),
    "unknown parameter": ({"extra": '[parameters.actuator.fluid]\nbulk_modulu = "1.2 GPa"'},
                          ["actuator.fluid.bulk_modulu", "unknown parameter"]),
    "negative bulk modulus": ({"extra": '[parameters.actuator.fluid]\nbulk_modulus = "-1.2 GPa"'},
                              ["actuator.fluid.bulk_modulus", "unphysical"]),
    "wrong unit for a pressure": ({"extra": '[parameters.actuator.supply]\npressure = "3000 m"'},
                                  ["actuator.supply.pressure", "length", "pressure"]),
    "missing unit": ({"hm": "before = 500"}, ["inputs.hinge_moment.before", "no unit"]),
    "missing parameter unit": ({"extra": "[parameters.surface]\ninertia = 2.0"}, ["surface.inertia", "has no unit"]),
    "malformed TOML": ({"extra": '[simulation\nduration = "1 s'}, ["malformed TOML", "line"]),
    "negative duration": ({"replace": {'duration = "0.15 s"': 'duration = "-0.15 s"'}},
                          ["simulation.duration", "positive"]),
    "unknown signal type": ({"replace": {'type = "step"': 'type = "ramp"'}}, ["inputs.hinge_moment.type", "ramp"]),
    "current in N m": ({"replace": {'offset = "0.005 mA"': 'offset = "0.05 N m"'}},
                       ["inputs.current_2.offset", "current"]),
    "wrong type": ({"replace": {'sample_time = "0.1 ms"': "sample_time = true"}}, ["simulation.sample_time", "True"]),
    "missing required": ({"replace": {'sample_time = "0.1 ms"': ""}}, ["simulation.sample_time", "missing"]),
    "unknown table": ({"extra": "[controller]\ngain = 1"}, ["controller", "unknown key"]),
    "unknown input": ({"extra": '[inputs.current_3]\ntype = "constant"\nvalue = "1 mA"'},
                      ["inputs.current_3", "not an input"]),
    "hinge moment on the rig": ({"replace": {'rig = "active-active"': 'rig = "single-actuator"'}},
                                ["inputs.current_2", "single-actuator"]),
    "unknown failure": ({"extra": '[failures]\nhydraulic_loss_3 = "0.1 s"'}, ["failures.hydraulic_loss_3"]),
    "noise on an unknown output": ({"extra": '[noise]\nx_load = "1 mm"'}, ["noise.x_load", "not an output"]),
    "negative noise": ({"extra": '[noise]\nxp_1 = "-1 mm"'}, ["noise.xp_1", "negative"]),
    "noise in the wrong unit": ({"extra": '[noise]\np_a_1 = "1 mm"'}, ["noise.p_a_1", "pressure"]),
    "noise seed not an integer": ({"extra": '[noise]\nseed = 1.5'}, ["noise.seed", "integer"]),
    "multisine without f1": ({"replace": {STEP: 'type = "multisine"\namplitude = "1 N m"\nf0 = "1 Hz"'}},
                             ["inputs.hinge_moment.f1", "missing"]),
    "multisine with f0 = 0": ({"replace": {STEP: 'type = "multisine"\namplitude = "1 N m"\nf0 = "0 Hz"\nf1 = "5 Hz"'}},
                              ["inputs.hinge_moment", "0 < f0 <= f1"]),
    "multisine components": ({"replace": {STEP: 'type = "multisine"\namplitude = "1 N m"\nf0 = "1 Hz"\nf1 = "5 Hz"\n'
                                                'components = 0'}},
                             ["inputs.hinge_moment.components", "integer from 1"]),
}


@pytest.mark.parametrize("case", list(ERROR_CASES))
def test_bad_scenario_exit_2_one_line_no_output(case, tmp_path, capsys):
    edits, expected = ERROR_CASES[case]
    path = tmp_path / "bad.toml"
    path.write_text(scenario_text(**edits))
    csv, png = tmp_path / "out.csv", tmp_path / "out.png"
    rc, _out, err = run(["simulate", path, "--csv", csv, "--plot", png], capsys)
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("fcsjax: error: ") and str(path) in lines[0]
    for s in expected:
        assert s in lines[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.toml"]


def test_missing_file_and_unwritable_output(tmp_path, capsys):
    rc, _, err = run(["simulate", tmp_path / "nope.toml", "--csv", tmp_path / "out.csv"], capsys)
    assert rc == 2 and err.strip() == f"fcsjax: error: {tmp_path / 'nope.toml'}: no such file"
    # an output folder that does not exist fails before anything is simulated
    rc, _, err = run(["simulate", "--csv", tmp_path / "missing" / "out.csv"], capsys)
    assert rc == 2 and "does not exist" in err and len(err.strip().splitlines()) == 1
    assert list(tmp_path.iterdir()) == []
    assert main(["simulate"]) == 2  # --csv is required (argparse usage error)


def test_subprocess_exit_code_and_no_traceback(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(scenario_text(extra='[parameters.actuator.fluid]\nbulk_modulus = "-1 GPa"'))
    p = subprocess.run([sys.executable, "-m", "fcsjax", "simulate", str(path), "--csv", str(tmp_path / "o.csv")],
                       capture_output=True, text=True, timeout=120, check=False)
    assert p.returncode == 2
    assert "Traceback" not in p.stderr
    assert p.stderr.strip().splitlines() == [p.stderr.strip()]
    assert p.stderr.startswith("fcsjax: error: ") and "bulk_modulus" in p.stderr
    assert not (tmp_path / "o.csv").exists()


# --------------------------------------------------------------------------------------------------
# Scenario loader
# --------------------------------------------------------------------------------------------------


def test_default_scenario_contents(capsys):
    sc = scenario.default_scenario()
    system, p, inputs, ts = sc
    assert isinstance(system, fcsjax.ActiveActive) and isinstance(p, fcsjax.Params)
    assert ts.shape == (1501,) and ts[-1] == pytest.approx(1.5) and ts[1] == pytest.approx(1e-3)
    c1, c2 = inputs.current
    assert isinstance(c1, fcsjax.Sine) and isinstance(c2, fcsjax.Sine)
    assert (c1.amplitude, c1.frequency, c1.start, c1.offset) == pytest.approx((2e-3, 1.0, 0.1, 0.0))
    assert (c2.amplitude, c2.frequency, c2.start, c2.offset) == pytest.approx((2e-3, 1.0, 0.1, 5e-6))
    hm = inputs.hinge_moment
    assert isinstance(hm, fcsjax.Step) and (hm.time, hm.after, hm.before) == pytest.approx((0.8, 2000.0, 0.0))
    assert inputs.failures.hydraulic_loss == (fcsjax.NEVER, fcsjax.NEVER)
    # `fcsjax scenario` prints it as a template
    assert main(["scenario"]) == 0
    text = capsys.readouterr().out
    assert scenario.loads(text).inputs == inputs


def test_single_actuator_rig_and_failures(tmp_path):
    path = tmp_path / "rig.toml"
    path.write_text("""
[simulation]
duration = "0.2 s"
sample_time = "1 ms"
rig = "single-actuator"
[inputs.current_1]
type = "chirp"
amplitude = "1 mA"
f0 = "1 Hz"
f1 = "20 Hz"
duration = "0.2 s"
[inputs]
external_force = "-2 kN"
[failures]
hydraulic_loss_1 = "150 ms"
spool_jam_1 = "never"
[parameters.actuator.cylinder]
piston_area = "20 cm^2"
[parameters.load]
mass = "100 kg"
""")
    sc = scenario.load_scenario(path)
    assert isinstance(sc.system, fcsjax.Rig) and isinstance(sc.params, fcsjax.RigParams)
    assert isinstance(sc.inputs, fcsjax.RigInputs)
    assert isinstance(sc.inputs.current, fcsjax.Chirp) and sc.inputs.current.f1 == 20.0
    assert float(sc.inputs.force.value) == -2000.0
    assert sc.inputs.failures.hydraulic_loss == (pytest.approx(0.15), fcsjax.NEVER)
    assert sc.params.actuator.cylinder.piston_area == pytest.approx(2e-3)
    assert sc.params.load.mass == 100.0
    bad = path.read_text().replace('mass = "100 kg"', 'mass = "-1 kg"')
    with pytest.raises(fcsjax.ParameterError, match=r"load\.mass.*unphysical"):
        scenario.loads(bad, "rig.toml")
    bad = path.read_text().replace("[parameters.load]", '[parameters.surface]\ninertia = "1 kg m^2"\n[parameters.load]')
    with pytest.raises(scenario.ScenarioError, match=r"^rig\.toml: parameters\.surface: not a parameter group"):
        scenario.loads(bad, "rig.toml")


def test_parameter_file_and_solver_table(tmp_path):
    fcsjax.files.parameters.save(fcsjax.physics.params.replace(fcsjax.Params(), "surface.inertia", 3.0), tmp_path / "p.toml")
    path = tmp_path / "s.toml"
    path.write_text(scenario_text(extra='[solver]\nmax_steps = 5000\ndtmax = "1 ms"\n[parameters.surface]\n'
                                        'damping = "60 N m s/rad"',
                                  replace={'rig = "active-active"': 'rig = "active-active"\nparameters = "p.toml"'}))
    sc = scenario.load_scenario(path)
    assert sc.params.surface.inertia == 3.0 and sc.params.surface.damping == 60.0
    assert sc.config.max_steps == 5000 and sc.config.dtmax == pytest.approx(1e-3)
    with pytest.raises(scenario.ScenarioError, match="solver.method"):
        scenario.loads(scenario_text(extra='[solver]\nmethod = "euler"'), "s.toml")


@pytest.mark.parametrize("rig", scenario.RIGS)
def test_line_modes_from_the_simulation_table(rig):
    """``[simulation] line_modes`` sets the modes of every line of the rig's system (the line's states
    follow); a count out of 1-32 is refused naming the key."""
    text = scenario_text(replace={'rig = "active-active"': f'rig = "{rig}"\nline_modes = 2',
                                  'sample_time = "0.1 ms"': 'sample_time = "1 ms"'})
    text = text.split("[inputs")[0]  # the rig kinds have different inputs: none here
    sc = scenario.loads(text, "s.toml")
    plant = sc.system.held.plant if rig in scenario.LOOPS else sc.system
    assert plant.line_modes == 2
    assert scenario.loads(text.replace("line_modes = 2\n", ""), "s.toml").system == scenario.system_for(rig)
    for bad, match in (("0", "positive"), ("33", "at most 32"), ('"three"', "a number of modes"), ("2.5", "integer")):
        with pytest.raises(scenario.ScenarioError, match=rf"^s\.toml: simulation\.line_modes: .*{match}"):
            scenario.loads(text.replace("line_modes = 2", f"line_modes = {bad}"), "s.toml")


@pytest.mark.parametrize("rig", scenario.RIGS)
def test_the_plant_options_from_the_simulation_table(rig):
    """``[simulation]`` gives the plant's structural settings as the Python systems take them
    (``line_friction``, ``line_modulus``, ``accumulator``); a wrong value is refused naming the key."""
    text = scenario_text(replace={'rig = "active-active"': f'rig = "{rig}"\nline_friction = "blended"\n'
                                                            'line_modulus = "local"\nline_cavity = "volume"\naccumulator = true',
                                  'sample_time = "0.1 ms"': 'sample_time = "1 ms"'})
    text = text.split("[inputs")[0]
    plant = scenario.loads(text, "s.toml").system
    plant = plant.held.plant if rig in scenario.LOOPS else plant
    assert (plant.line_friction, plant.line_modulus, plant.line_cavity, plant.accumulator) == ("blended", "local", "volume",
                                                                                               True)
    assert type(plant).__name__ == ("Rig" if rig in scenario.RIG_TREES else "ActiveActive")
    for old, bad, key, match in (('"blended"', '"turbulent"', "line_friction", "'turbulent' is not one of laminar, blended"),
                                 ('"local"', "1", "line_modulus", "expected a string"),
                                 ('"volume"', '"state"', "line_cavity", "'state' is not one of flow, volume"),
                                 ("true", '"yes"', "accumulator", "expected true or false")):
        with pytest.raises(scenario.ScenarioError, match=rf"^s\.toml: simulation\.{key}: {match}"):
            scenario.loads(text.replace(f"{key} = {old}", f"{key} = {bad}"), "s.toml")


@pytest.mark.parametrize("rig", scenario.RIGS)
def test_every_output_of_every_plant_option_has_a_csv_channel(rig):
    """A system built with every structural option writes all its outputs to a CSV (the cavity
    volumes of ``line_cavity = "volume"`` among them): each has a channel with its unit."""
    options = dict(line_cavity="volume", accumulator=True, line_friction="blended", line_modulus="local")
    system = scenario.system_for(rig, 1, **options)
    plant = system.held.plant if rig in scenario.LOOPS else system
    params = fcsjax.RigParams() if rig in scenario.RIG_TREES else fcsjax.Params()
    inputs = fcsjax.RigInputs() if rig in scenario.RIG_TREES else fcsjax.PlantInputs()
    plant = plant.prepare(params)
    names = jax.eval_shape(lambda: plant.outputs(0.0, plant.guess(0.0, params, inputs), params, inputs)).keys()
    assert {"cavity_supply_1", "cavity_return_1"} <= set(names)
    assert [c.name for c in io.columns(names)] == [n for n in io.CHANNELS if n in names]


def test_the_line_modes_are_chosen_from_the_oil_and_the_band():
    """Without ``line_modes`` a scenario's lines get the fewest modes within 1.5 dB / 15 deg of the
    exact line up to ``line_band`` (300 Hz by default): the paper's 3 for its 6 m lines at 1.4 GPa,
    1 up to 100 Hz, more for soft oil (0.2 GPa: 8 quarter-wave frequencies below 300 Hz, and 8
    modes), each the count :func:`fcsjax.physics.components.line.modes_for` gives the stiffer of
    the lines; ``line_band`` beside a count, or a band no count reaches, is refused naming the key."""
    text = scenario_text().split("[inputs")[0]

    def modes(extra="", band=None, params=""):
        t = text.replace('rig = "active-active"', 'rig = "active-active"' + (f'\nline_band = "{band}"' if band else "") + extra)
        return scenario.loads(t + params, "s.toml").system.line_modes

    assert modes() == line.N_MODES == 3
    assert modes(band="100 Hz") == 1
    soft = '\n[parameters.actuator_1.fluid]\nbulk_modulus = "0.2 GPa"\n'
    assert modes(params=soft) == 8 == line.modes_for(6.0, 7.9e-3, 850.0, 0.012, 0.2e9)
    with pytest.raises(scenario.ScenarioError, match=r"^s\.toml: simulation\.line_band: chooses the number of modes"):
        modes(extra="\nline_modes = 2", band="100 Hz")
    with pytest.raises(scenario.ScenarioError, match=r"^s\.toml: simulation\.line_band: .*up to 2000 Hz"):
        modes(band="5 kHz")
    with pytest.raises(scenario.ScenarioError, match=r"^s\.toml: simulation\.line_band: no line of 1 to 32 modes"):
        modes(band="2000 Hz", params=soft)


# --------------------------------------------------------------------------------------------------
# CSV reader and atomic writers
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "text, match",
    [
        ("time [s],theta_s\n0,1\n", r"x\.csv:1: column 2 header 'theta_s' is not 'name \[unit\]'"),
        ("time [s],theta_s [furlong]\n0,1\n", r"x\.csv:1: column 'theta_s': unknown unit 'furlong'"),
        ("time [s],xp_1 [psi]\n0,1\n", r"x\.csv:1: column 'xp_1': .*pressure.*length"),
        ("theta_s [deg],time [s]\n0,1\n", r"x\.csv:1: the first column must be 'time \[s\]'"),
        ("time [s],theta_s [deg]\n0,1\n0.1,nan\n", r"x\.csv:3: column 'theta_s': nan is not a finite number"),
        ("time [s],theta_s [deg]\n0,1\n0.1,abc\n", r"x\.csv:3: column 'theta_s': 'abc' is not a number"),
        ("time [s],theta_s [deg]\n0,1\n0,2\n", r"x\.csv:3: time 0.0 does not increase"),
        ("time [s],theta_s [deg]\n0,1\n0.1\n", r"x\.csv:3: 1 values, expected 2"),
        ("", r"x\.csv:1: empty file"),
    ],
)
def test_read_csv_errors(tmp_path, text, match):
    path = tmp_path / "x.csv"
    path.write_text(text)
    with pytest.raises(io.CsvError, match=match):
        io.read_csv(path)


def test_read_csv_converts_any_unit_to_si(tmp_path):
    path = tmp_path / "x.csv"
    path.write_text("time [ms],theta_s [rad],p_a_1 [bar],xp_1 [in],custom [kN]\n0,0.5,2,1,3\n10,0.25,4,2,1\n")
    ts, out = io.read_csv(path)
    np.testing.assert_allclose(ts, [0.0, 0.01])
    np.testing.assert_allclose(out["theta_s"], [0.5, 0.25])
    np.testing.assert_allclose(out["p_a_1"], [2e5, 4e5])
    np.testing.assert_allclose(out["xp_1"], [0.0254, 0.0508])
    np.testing.assert_allclose(out["custom"], [3000.0, 1000.0])


def test_writers_are_atomic(tmp_path):
    ts = np.linspace(0.0, 1.0, 5)
    good = {"theta_s": np.sin(ts), "xp_1": 0.01 * ts, "p_a_1": 1e7 + 0 * ts, "force_1": 100 * ts}
    io.write_csv(tmp_path / "a.csv", ts, good)
    _t2, back = io.read_csv(tmp_path / "a.csv")
    np.testing.assert_allclose(back["xp_1"], good["xp_1"], rtol=1e-15)
    before = (tmp_path / "a.csv").read_bytes()
    with pytest.raises(ValueError, match="no CSV channel"):
        io.write_csv(tmp_path / "a.csv", ts, {**good, "bogus": ts})
    with pytest.raises(ValueError, match="shape"):
        io.write_outputs(ts, {**good, "xp_1": ts[:3]}, csv=tmp_path / "a.csv", png=tmp_path / "b.png")
    assert (tmp_path / "a.csv").read_bytes() == before  # untouched
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.csv"]  # no temporary or half-written files
    io.plot(tmp_path / "b.png", ts, good, title="rig")
    assert (tmp_path / "b.png").read_bytes()[:4] == b"\x89PNG"
    assert oct((tmp_path / "b.png").stat().st_mode & 0o777) == oct(0o666 & ~_umask())


def _umask():
    m = os.umask(0)
    os.umask(m)
    return m


# --------------------------------------------------------------------------------------------------
# Slow: the rig end to end, and the persistent cache across processes
# --------------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_rig_simulates(tmp_path, capsys):
    path = tmp_path / "rig.toml"
    path.write_text("""
[simulation]
duration = "0.2 s"
sample_time = "1 ms"
rig = "single-actuator"
[inputs.current_1]
type = "step"
time = "0.02 s"
after = "2 mA"
[inputs.external_force]
type = "step"
time = "0.1 s"
after = "-5 kN"
""")
    rc, _out, err = run(["simulate", path, "--csv", tmp_path / "r.csv", "--plot", tmp_path / "r.png"], capsys)
    assert rc == 0, err
    _ts, o = io.read_csv(tmp_path / "r.csv")
    assert set(o) == {c for c in io.CHANNELS if c.endswith("_1")} | {"x_load", "external_force"}
    assert o["xp_1"][-1] > o["xp_1"][0]


@pytest.mark.slow
def test_second_process_reuses_compiled_code(tmp_path):
    env = {**os.environ, "FCSJAX_CACHE_DIR": str(tmp_path / "cache")}
    path = tmp_path / "s.toml"
    path.write_text(scenario_text())
    cmd = [sys.executable, "-m", "fcsjax", "simulate", str(path), "--csv", str(tmp_path / "o.csv")]

    def entries():
        return sorted(p.name for p in (tmp_path / "cache").iterdir() if p.name.startswith("jit__simulate"))

    assert subprocess.run(cmd, env=env, capture_output=True, timeout=600, check=False).returncode == 0
    first = entries()
    assert first, "the simulation was not written to the persistent cache"
    assert subprocess.run(cmd, env=env, capture_output=True, timeout=600, check=False).returncode == 0
    assert entries() == first


@pytest.mark.slow
def test_solver_failure_exit_2_no_output(tmp_path, capsys):
    path = tmp_path / "s.toml"
    path.write_text(scenario_text(extra="[solver]\nmax_steps = 10"))
    rc, _, err = run(["simulate", path, "--csv", tmp_path / "o.csv", "--plot", tmp_path / "o.png"], capsys)
    assert rc == 2
    assert err.strip().splitlines() == ["fcsjax: error: " + err.strip().split("fcsjax: error: ", 1)[1]]
    assert "the solver failed after 10 steps" in err and "max_steps" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.toml"]


def test_a_worker_still_busy_after_ctrl_c_is_known_as_abandoned():
    """Ctrl-C while the worker ignores the stop (as one inside an XLA compile does): in_worker raises
    KeyboardInterrupt and says the worker is still busy, so that the command ends the process at once
    (exit_now) instead of returning into an interpreter shutdown under the running worker. On CPython
    3.11 Thread.is_alive() is False after an interrupted join() (bpo-45274): asking it said 'done'."""
    import _thread
    import threading
    import time

    from fcsjax.cli.common import in_worker

    release, started = threading.Event(), threading.Event()

    def busy():
        started.set()
        release.wait(30)  # deaf to the stop event, like a solve inside XLA
        return "late"

    threading.Thread(target=lambda: (started.wait(10), time.sleep(0.3), _thread.interrupt_main()), daemon=True).start()
    stop = threading.Event()
    try:
        with pytest.raises(KeyboardInterrupt):
            in_worker(busy, stop)
        assert stop.is_set() and in_worker.abandoned
    finally:
        release.set()
    assert in_worker(lambda: "quick", threading.Event()) == "quick" and not in_worker.abandoned


def test_a_signal_that_python_swallowed_still_stops_the_next_computation():
    """A Ctrl-C whose KeyboardInterrupt was dropped (one raised inside a garbage-collection callback is
    only printed) is still in fcsjax.interrupts.INTERRUPTED: in_worker raises it instead of starting
    the computation, and the command line ends with 130 even where the command ran to its end."""
    import threading

    from fcsjax.cli.common import in_worker
    from fcsjax.interrupts import INTERRUPTED, as_keyboard_interrupt, is_the_command

    ran = []
    try:
        INTERRUPTED.set()
        with pytest.raises(KeyboardInterrupt):
            in_worker(lambda: ran.append(1), threading.Event())
        assert not ran
    finally:
        INTERRUPTED.clear()
    with as_keyboard_interrupt():  # a fresh start clears what an earlier run left
        assert not INTERRUPTED.is_set()
    assert is_the_command("/venv/bin/fcsjax", []) and is_the_command("-m", ["python", "-m", "fcsjax", "fit"])
    assert not is_the_command("/usr/bin/pytest", ["python", "-m", "pytest"]) and not is_the_command("", [])
