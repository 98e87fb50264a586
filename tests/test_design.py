"""Optimal bench-test design (``identification.design``, ``fcsjax design-test``).

The small-signal basis against scipy's solve_ivp of the same linear ODE (responses and their
parameter sensitivities), the information it predicts against the solver's own forward-mode Jacobian
of the same multisine record, the criteria against numpy, the tone grid, and the design-space
file's refusals (one line naming the key, exit 2, nothing written). The command end to end on the
rig is the slow test.
"""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from fcsjax.physics.params import param
from fcsjax.physics.signals import Constant, Signal, Sine, Sum
from fcsjax.solve.simulate import SolverConfig, simulate_arrays
from identification import design


class OscParams(eqx.Module):
    mass: float = param(1.0, "kg", "oscillating mass", lo=0.0)
    stiffness: float = param((2 * np.pi * 20.0) ** 2, "N/m", "spring: 20 Hz with the mass", lo=0.0)
    damping: float = param(12.0, "N s/m", "about 5 % of critical", lo=0.0)
    offset: float = param(1e-3, "m", "spring's free position")


class OscState(eqx.Module):
    x: jax.Array
    v: jax.Array


class OscInputs(eqx.Module):
    force: Signal = Constant(0.0)

    def jump_times(self):
        return self.force.jump_times()


class Oscillator(eqx.Module):
    """A mass on a spring (free position ``offset``) and damper, driven by a force: linear, so its
    small-signal model is exact."""

    def rates(self, t, y, p, inputs):
        return OscState(y.v, (inputs.force(t) - p.damping * y.v - p.stiffness * (y.x - p.offset)) / p.mass)

    def scales(self, p):
        one = jnp.ones_like(p.mass)
        return OscState(1e-3 * one, 0.1 * one)

    def guess(self, t, p, inputs):
        return OscState(jnp.asarray(0.0), jnp.asarray(0.0))

    def outputs(self, t, y, p, inputs):
        return dict(x=y.x, v=y.v)

    def jump_times(self, inputs):
        return inputs.jump_times()


PATHS = ("stiffness", "damping", "offset")
P0 = OscParams()
NOMINAL = np.array([float(P0.stiffness), float(P0.damping), float(P0.offset)])
TS = np.arange(401) * 1e-3  # 0.4 s at 1 kHz
START = 0.05
FREQS = np.array([5.0, 20.0, 47.5])


def _scipy_response(k, c, freq, kind):
    """Deviation of x from its rest position for the force sin / cos(w (t - START)) from START on."""
    w = 2 * np.pi * freq

    def f(t, y):
        force = np.sin(w * (t - START)) if kind == "sin" else np.cos(w * (t - START))
        return [y[1], (force - c * y[1] - k * y[0]) / float(P0.mass)]

    out = np.zeros(TS.size)
    on = TS >= START
    sol = solve_ivp(f, (START, TS[-1]), [0.0, 0.0], t_eval=TS[on], rtol=1e-11, atol=1e-14, method="DOP853")
    out[on] = sol.y[0]
    return out


@pytest.fixture(scope="module")
def basis():
    return design.linear_basis(Oscillator(), P0, lambda s: OscInputs(force=s), PATHS, NOMINAL, ("x",), TS, START, FREQS)


def test_small_signal_tones_and_their_sensitivities_match_scipy(basis):
    y, dy, y0, dy0 = basis
    assert y.shape == (3, 2, TS.size, 1) and dy.shape == (3, 2, TS.size, 1, 3)
    assert y0[0] == pytest.approx(float(P0.offset), rel=1e-12)
    np.testing.assert_allclose(dy0[0], [0.0, 0.0, float(P0.offset)], atol=1e-15)  # only the offset moves the rest
    k, c = NOMINAL[:2]
    for i, f in enumerate(FREQS):
        for j, kind in enumerate(("sin", "cos")):
            ref = _scipy_response(k, c, f, kind)
            scale = np.max(np.abs(ref))
            np.testing.assert_allclose(y[i, j, :, 0], ref, rtol=0, atol=1e-7 * scale)
            h = 1e-5  # relative sensitivities by central differences of scipy's solutions
            dk = (_scipy_response(k * (1 + h), c, f, kind) - _scipy_response(k * (1 - h), c, f, kind)) / (2 * h)
            dc = (_scipy_response(k, c * (1 + h), f, kind) - _scipy_response(k, c * (1 - h), f, kind)) / (2 * h)
            for fd, col in ((dk, 0), (dc, 1)):
                np.testing.assert_allclose(dy[i, j, :, 0, col], fd, rtol=0, atol=1e-5 * np.max(np.abs(fd)))
            np.testing.assert_allclose(dy[i, j, :, 0, 2], 0.0, atol=1e-12 * scale)  # the offset: no dynamics


def test_small_signal_information_is_the_solvers_own_on_a_linear_system(basis):
    """For a multisine of the three tones with their own amplitudes and phases, the sensitivities the
    basis predicts equal jacfwd through the stiff solver of the same record."""
    y, dy, y0, dy0 = basis
    a, ph = np.array([3.0, 1.5, 4.0]), np.array([0.3, 2.0, 5.1])
    predicted = (np.einsum("k,knmp->nmp", a * np.cos(ph), dy[:, 0]) + np.einsum("k,knmp->nmp", a * np.sin(ph), dy[:, 1])
                 + dy0[None])[:, 0, :]
    signal = Sum(tuple(Sine(amplitude=a[i], frequency=FREQS[i], start=START, phase=ph[i]) for i in range(3)))
    config = SolverConfig(rtol=1e-9, atol=1e-9, adjoint="forward")

    def x_of(rel):
        p = OscParams(stiffness=NOMINAL[0] * rel[0], damping=NOMINAL[1] * rel[1], offset=NOMINAL[2] * rel[2])
        tr = simulate_arrays(Oscillator(), p, OscInputs(force=signal), jnp.asarray(TS), None, config)
        return tr.outputs["x"], tr.ok

    solver, ok = jax.jacfwd(x_of, has_aux=True)(jnp.ones(3))
    assert bool(ok)
    solver = np.asarray(solver)
    for j in range(3):
        np.testing.assert_allclose(predicted[:, j], solver[:, j], rtol=0, atol=1e-6 * np.max(np.abs(solver[:, j])))
    x = np.asarray(x_of(jnp.ones(3))[0])
    lin = y0[0] + np.einsum("k,kn->n", a * np.cos(ph), y[:, 0, :, 0]) + np.einsum("k,kn->n", a * np.sin(ph), y[:, 1, :, 0])
    np.testing.assert_allclose(lin, x, rtol=0, atol=1e-7 * np.ptp(x))


STEPS = np.array([0.05, 0.12, 0.25])  # s, on the record's samples


def _scipy_step_response(k, c, onset):
    """Deviation of x from its rest position for a unit force step at ``onset``."""

    def f(t, y):
        return [y[1], (1.0 - c * y[1] - k * y[0]) / float(P0.mass)]

    out = np.zeros(TS.size)
    on = TS >= onset - 1e-12
    sol = solve_ivp(f, (onset, TS[-1]), [0.0, 0.0], t_eval=TS[on], rtol=1e-11, atol=1e-14, method="DOP853")
    out[on] = sol.y[0]
    return out


def test_small_signal_steps_and_their_sensitivities_match_scipy_and_the_solver():
    """Each unit step's response and its relative sensitivities against scipy's solve_ivp and its
    differences; then a sequence of levels, whose sensitivities the pulse basis predicts, against
    jacfwd through the stiff solver of the same record."""
    from fcsjax.physics.signals import Sequence

    ys, dys = design.step_basis(Oscillator(), P0, lambda s: OscInputs(force=s), PATHS, NOMINAL, ("x",), TS, STEPS)
    assert ys.shape == (3, TS.size, 1) and dys.shape == (3, TS.size, 1, 3)
    k, c = NOMINAL[:2]
    h = 1e-5
    for i, onset in enumerate(STEPS):
        ref = _scipy_step_response(k, c, onset)
        np.testing.assert_allclose(ys[i, :, 0], ref, rtol=0, atol=1e-8 * np.max(np.abs(ref)))
        dk = (_scipy_step_response(k * (1 + h), c, onset) - _scipy_step_response(k * (1 - h), c, onset)) / (2 * h)
        dc = (_scipy_step_response(k, c * (1 + h), onset) - _scipy_step_response(k, c * (1 - h), onset)) / (2 * h)
        for fd, col in ((dk, 0), (dc, 1)):
            np.testing.assert_allclose(dys[i, :, 0, col], fd, rtol=0, atol=1e-5 * np.max(np.abs(fd)))
        np.testing.assert_allclose(dys[i, :, 0, 2], 0.0, atol=1e-12)
    with pytest.raises(ValueError, match="on a sample instant"):
        design.step_basis(Oscillator(), P0, lambda s: OscInputs(force=s), PATHS, NOMINAL, ("x",), TS, [0.0505])
    # a sequence of levels: the pulse basis against the solver
    levels = np.array([2.0, -3.0, 1.5])
    pulse = dys - np.concatenate([dys[1:], np.zeros_like(dys[:1])])
    predicted = np.einsum("i,inmp->nmp", levels, pulse)[:, 0, :]
    config = SolverConfig(rtol=1e-9, atol=1e-9, adjoint="forward")

    def x_of(rel):
        p = OscParams(stiffness=NOMINAL[0] * rel[0], damping=NOMINAL[1] * rel[1], offset=NOMINAL[2] * rel[2])
        tr = simulate_arrays(Oscillator(), p, OscInputs(force=Sequence(STEPS, levels)), jnp.asarray(TS), None, config)
        return tr.outputs["x"], tr.ok

    solver, ok = jax.jacfwd(x_of, has_aux=True)(jnp.ones(3))
    assert bool(ok)
    solver = np.asarray(solver)
    np.testing.assert_allclose(predicted[:, :2], solver[:, :2], rtol=0, atol=1e-6 * np.max(np.abs(solver[:, :2])))
    np.testing.assert_allclose(solver[:, 2], float(P0.offset), rtol=1e-6)  # the offset moves the rest only


def test_criteria_against_numpy():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(6, 3))
    m = a.T @ a
    assert float(design.criterion(jnp.asarray(m), "D")) == pytest.approx(np.log(np.linalg.det(m)), rel=1e-12)
    assert float(design.criterion(jnp.asarray(m), "A")) == pytest.approx(-np.trace(np.linalg.inv(m)), rel=1e-12)
    assert float(design.criterion(jnp.asarray(m), "E")) == pytest.approx(np.min(np.linalg.eigvalsh(m)), rel=1e-12)
    worst = np.max(np.sqrt(np.diag(np.linalg.inv(m))))
    assert float(design.criterion(jnp.asarray(m), "MV")) == pytest.approx(-worst, rel=1e-12)
    smooth = -float(design.criterion(jnp.asarray(m), "MV", smooth=True))  # an upper bound, within log(p) / 50
    assert worst <= smooth <= worst * 3 ** (1 / design.SHARPNESS)
    g = jax.grad(lambda x: design.criterion(x, "MV", smooth=True))(jnp.asarray(m))
    assert np.all(np.isfinite(np.asarray(g)))
    # more information is better by every criterion
    for name in design.CRITERIA:
        assert float(design.criterion(jnp.asarray(2 * m), name)) > float(design.criterion(jnp.asarray(m), name))
    with pytest.raises(ValueError, match="unknown criterion 'X'"):
        design.criterion(jnp.asarray(m), "X")


def test_tones_are_whole_periods_of_the_record():
    f = design.tone_grid(2.0, 250.0, 32, "log", 0.9)
    periods = f * 0.9
    np.testing.assert_allclose(periods, np.rint(periods), atol=1e-9)
    assert f[0] >= 2.0 - 1e-9 and f[-1] <= 250.0 + 1e-9 and np.all(np.diff(f) > 0)
    t = np.arange(0, 0.9, 1e-4)
    s = np.sin(2 * np.pi * np.outer(f[:5], t))
    gram = s @ s.T / t.size
    np.testing.assert_allclose(gram, 0.5 * np.eye(5), atol=2e-3)  # orthogonal over the record
    lin = design.tone_grid(10.0, 100.0, 10, "linear", 1.0)
    np.testing.assert_allclose(lin, [10, 20, 30, 40, 50, 60, 70, 80, 90, 100])


# --------------------------------------------------------------------------------------------------
# The design-space file
# --------------------------------------------------------------------------------------------------

SPACE = """\
[simulation]
rig = "single-actuator"
line_modes = 1
duration = "0.2 s"
sample_time = "1 ms"

[inputs.current_1]
type = "chirp"
amplitude = "1 mA"
f0 = "0 Hz"
f1 = "100 Hz"
start = "20 ms"
duration = "0.16 s"

[parameters.load]
stiffness = "2e6 N/m"

[noise]
xp_1 = "1 %"
p_a_1 = "0.1 bar"

[design]
{design}
[design.identify]
"actuator.fluid.bulk_modulus" = "1.2 GPa"
"actuator.ehsv.area_gradient" = "nominal"

[design.input]
f0 = "10 Hz"
f1 = "200 Hz"
tones = 12
start = "20 ms"

[design.limits]
current = "1.5 mA"
{limits}
"""


def _space(tmp_path, design_table="", limits='stroke = "5 mm"', text=None):
    path = tmp_path / "space.toml"
    path.write_text(text if text is not None else SPACE.format(design=design_table, limits=limits))
    return path


def test_a_space_file_is_read(tmp_path):
    sp = design.load_space(_space(tmp_path, 'criterion = "A"\nrelative_to = "baseline"',
                                  'stroke = "5 mm"\npressure_min = "10 bar"\npressure_max = "190 bar"'))
    assert sp.paths == ("actuator.fluid.bulk_modulus", "actuator.ehsv.area_gradient")
    assert sp.nominal[0] == pytest.approx(1.2e9) and sp.nominal[1] == pytest.approx(0.015)  # "nominal": the tree's
    assert float(sp.params().actuator.fluid.bulk_modulus) == pytest.approx(1.2e9)
    assert sp.units == ("Pa", "m") and sp.criterion == "A" and sp.relative_to == "baseline"
    assert sp.noise == {"xp_1": (0.01, True), "p_a_1": (1e4, False)} and sp.channels == ("p_a_1", "xp_1")
    assert sp.limits == design.Limits(current=1.5e-3, stroke=5e-3, pressure_min=1e6, pressure_max=19e6)
    np.testing.assert_allclose(sp.frequencies * 0.18, np.rint(sp.frequencies * 0.18), atol=1e-9)
    assert 10.0 - 1e-9 <= sp.frequencies[0] and sp.frequencies[-1] <= 200.0 + 1e-9 and sp.start == pytest.approx(0.02)


def test_a_step_sequence_space_and_its_scenario_file(tmp_path):
    """``type = "both"``: the levels' onsets on the record's samples, spread from the start; the
    scenario.toml written for a design (numpy scalars and all) reads back to the same current and names
    the solver the design evaluated the record with."""
    from fcsjax import scenario

    text = SPACE.format(design='criterion = "MV"\nrelative_to = "baseline"', limits="").replace(
        "tones = 12", 'tones = 12\ntype = "both"\nsteps = 7')
    sp = design.load_space(_space(tmp_path, text=text))
    assert sp.input_type == "both" and sp.criterion == "MV" and sp.step_times.size == 7
    np.testing.assert_allclose(sp.step_times * 1e3, np.rint(sp.step_times * 1e3), atol=1e-9)
    assert sp.step_times[0] == pytest.approx(0.02) and np.all(np.diff(sp.step_times) > 0) and sp.step_times[-1] < 0.2
    steps_only = design.load_space(_space(tmp_path, text=text.replace('type = "both"', 'type = "steps"')))
    assert steps_only.frequencies.size == 0 and steps_only.step_times.size == 7
    rng = np.random.default_rng(1)
    k = 3
    fake = SimpleNamespace(relative_std_errors=np.ones(2))
    res = design.DesignResult(space=sp, sigma={c: np.float64(1e-3) for c in sp.channels},
                              amplitudes=rng.uniform(1e-4, 3e-4, k), phases=rng.uniform(0, 6, k),
                              frequencies=sp.frequencies[:k], levels=rng.uniform(-5e-4, 5e-4, 7), designed=fake,
                              baseline=fake, small_signal_value=0.0, small_signal_values=[], refinement=[],
                              scaled_down=1.0, wall_s=0.0)
    path = tmp_path / "scenario.toml"
    path.write_text(design.scenario_toml(res))
    sc = scenario.load_scenario(path)
    assert sc.config.method == design.solver.solver_config(sp).method == "ros34pw2"  # the solver the design evaluated with
    t = jnp.asarray(sc.ts)
    np.testing.assert_allclose(np.asarray(jax.vmap(sc.inputs.current)(t)), np.asarray(jax.vmap(res.signal)(t)),
                               rtol=0, atol=1e-15)
    assert float(np.max(np.abs(np.asarray(jax.vmap(res.signal)(t))))) > 1e-4  # not trivially zero
    doc = design.design_json(SimpleNamespace(**{**res.__dict__, "designed": _report(), "baseline": _report()}))
    assert [s["time_s"] for s in doc["steps"]] == pytest.approx(list(sp.step_times)) and doc["input_type"] == "both"


def _report():
    return SimpleNamespace(std_errors=np.ones(2), relative_std_errors=np.ones(2), criterion_value=0.0,
                           correlation=np.eye(2), limits={})


BAD = [
    ("", 'stroke = "-5 mm"', r"design.limits.stroke: '-5 mm': must be positive"),
    ("", 'pressure_min = "100 bar"\npressure_max = "50 bar"', r"design.limits: pressure_min must be below pressure_max"),
    ("", 'stroke = "5 kg"', r"design.limits.stroke: "),
    ('criterion = "G"', "", r"design.criterion: 'G' is not one of D, A, E"),
    ('relative_to = "truth"', "", r"design.relative_to: 'truth' is not one of nominal, baseline"),
    ("starts = 0", "", r"design.starts: expected a positive integer"),
    ('budget = 3', "", r"design.budget: unknown key"),
    ("refine_iterations = -1", "", r"design.refine_iterations: expected a non-negative integer"),
    ('criterion = "MVV"', "", r"design.criterion: 'MVV' is not one of D, A, E, MV"),
    ("", 'pressure_min = "250 bar"', r"design.limits.pressure_min: '250 bar' is not below the supply's 20.68 MPa"),
    ("", 'pressure_max = "-1 bar"', r"design.limits.pressure_max: '-1 bar': must be above zero"),
]


@pytest.mark.parametrize("design_table, limits, match", BAD)
def test_bad_design_tables_are_one_line_errors(tmp_path, design_table, limits, match):
    with pytest.raises(design.DesignError, match=r"space.toml: " + match):
        design.load_space(_space(tmp_path, design_table, limits))


def _edit(old, new):
    assert old in SPACE
    return SPACE.replace(old, new).format(design="", limits="")


BAD_FILES = [
    (_edit('rig = "single-actuator"', 'rig = "closed-loop"'), r"simulation.rig: 'closed-loop': design-test designs"),
    (_edit('"actuator.fluid.bulk_modulus" = "1.2 GPa"', '"actuator.fluid.bulk_modulus" = "1.2 kg"'),
     r'design.identify."actuator.fluid.bulk_modulus": '),
    (_edit('"actuator.fluid.bulk_modulus"', '"actuator.fluid.bulk_modulos"'), r'design.identify."actuator.fluid.bulk_modulos"'),
    (_edit('f1 = "200 Hz"', 'f1 = "600 Hz"'), r"design.input.f1: 600 Hz is above the record's Nyquist frequency 500 Hz"),
    (_edit('f1 = "200 Hz"', 'f1 = "5 Hz"'), r"design.input: need 0 < f0 < f1"),
    # 0.18 s after the start: whole periods at multiples of 5.56 Hz, none between 6 and 10 Hz
    (_edit('f0 = "10 Hz"\nf1 = "200 Hz"', 'f0 = "6 Hz"\nf1 = "10 Hz"'), r"design.input: no whole number of periods"),
    (_edit('tones = 12', 'tones = 500'), r"design.input.tones: 500: at most 200"),
    (_edit('start = "20 ms"\n\n[design.limits]', 'start = "2 s"\n\n[design.limits]'), r"design.input.start: 2 s is outside"),
    (_edit('current = "1.5 mA"', ''), r"design.limits.current: missing"),
    (_edit('p_a_1 = "0.1 bar"', 'p_a_1 = "0 bar"'), r"noise.p_a_1: a sensor's noise must be positive"),
    (_edit('xp_1 = "1 %"\np_a_1 = "0.1 bar"', ''), r"noise: no sensors"),
    (_edit('type = "chirp"', 'type = "chirps"'), r"inputs.current_1.type: "),
    ("[simulation]\nduration = 1\n", r"design: missing"),
    (_edit('tones = 12', 'tones = 12\nsteps = 4'), r"design.input.steps: a multisine has no steps"),
    (_edit('tones = 12', 'type = "stairs"'), r"design.input.type: 'stairs' is not one of multisine, steps, both"),
    (_edit('tones = 12', 'type = "steps"\nsteps = 0'), r"design.input.steps: expected a positive integer"),
    (_edit('tones = 12', 'type = "steps"\nsteps = 190'), r"design.input.steps: 190: at most 180 levels fit"),
    ("[design\n", r"malformed TOML"),
]


@pytest.mark.parametrize("text, match", BAD_FILES)
def test_bad_space_files_are_one_line_errors(tmp_path, text, match):
    with pytest.raises(design.DesignError, match=r"space.toml: " + match):
        design.load_space(_space(tmp_path, text=text))


def test_the_command_refuses_a_bad_file_in_one_line_and_writes_nothing(tmp_path, capsys):
    from fcsjax.cli import main

    bad = _space(tmp_path, 'criterion = "G"')
    assert main(["design-test", str(bad), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("fcsjax: error: ") and "design.criterion" in err[0]
    assert not (tmp_path / "out").exists()
    good = _space(tmp_path)
    assert main(["design-test", str(good), "--out", str(tmp_path / "out"), "--verify", "1"]) == 2
    assert "--verify 1" in capsys.readouterr().err and not (tmp_path / "out").exists()
    assert main(["design-test", str(tmp_path / "none.toml"), "--out", str(tmp_path / "out")]) == 2
    assert "no such file" in capsys.readouterr().err


@pytest.mark.slow
def test_the_command_designs_a_test_within_its_limits(tmp_path, capsys):
    """End to end on a short rig record, tones and levels: design.json's figures, a scenario.toml that
    fcsjax simulate runs to the designed current, every limit kept on the simulated record, and a
    designed test that beats the baseline on the criterion it maximised."""
    from fcsjax import scenario
    from fcsjax.cli import main

    text = SPACE.format(design="starts = 2\nrefine_tones = 4\nrefine_iterations = 2",
                        limits='stroke = "5 mm"\npressure_min = "20 bar"\npressure_max = "190 bar"')
    space = _space(tmp_path, text=text.replace("tones = 12", 'tones = 12\ntype = "both"\nsteps = 4'))
    out = tmp_path / "out"
    assert main(["design-test", str(space), "--out", str(out)]) == 0
    doc = json.loads((out / "design.json").read_text())
    assert set(doc["designed"]["predicted_std_error"]) == {"actuator.fluid.bulk_modulus", "actuator.ehsv.area_gradient"}
    assert doc["designed"]["criterion_value"] > doc["baseline"]["criterion_value"]
    assert all(v["margin"] >= 0 for v in doc["limits"].values())
    for name in ("input.png", "record.png", "information.png"):
        assert (out / name).stat().st_size > 1000
    sc = scenario.load_scenario(out / "scenario.toml")
    tr = sc.simulate()
    current = np.asarray(tr.outputs["current_1"])
    assert np.max(np.abs(current)) <= 1.5e-3 * (1 + 1e-9)
    t = np.asarray(sc.ts)
    expected = sum(tone["amplitude_A"] * np.sin(2 * np.pi * tone["frequency_Hz"] * (t - doc["start_s"]) + tone["phase_rad"])
                   for tone in doc["tones"]) * (t >= doc["start_s"])
    assert len(doc["steps"]) == 4
    for i, step in enumerate(doc["steps"]):
        end = doc["steps"][i + 1]["time_s"] if i + 1 < len(doc["steps"]) else np.inf
        expected = expected + step["level_A"] * ((t >= step["time_s"] - 1e-12) & (t < end - 1e-12))
    np.testing.assert_allclose(current, expected, atol=1e-9)
    assert "designed" in capsys.readouterr().out


@pytest.mark.slow
def test_the_shipped_example_design_halves_the_baseline_errors_on_every_parameter(tmp_path):
    """The README's command on the shipped design space: the designed test's predicted standard errors
    each at most half the baseline sweep's (issue 15's target), within the bench's limits. (Measured
    2026-12-20: ratios 0.494, 0.477 and 0.286; 2026-12-24, the refinement's gradient wrong: 0.64, 0.34
    and 0.16; 2026-12-25, the gradient fixed: 0.494, 0.477 and 0.287, the command in 1394 s cold.)"""
    from pathlib import Path

    from fcsjax.cli import main

    space = Path(__file__).resolve().parents[1] / "identification" / "example" / "design_space.toml"
    assert main(["design-test", str(space), "--out", str(tmp_path / "out")]) == 0
    doc = json.loads((tmp_path / "out" / "design.json").read_text())
    assert all(v["margin"] >= 0 for v in doc["limits"].values())
    for path, ratio in doc["std_error_ratio"].items():
        assert ratio <= 0.5, (path, ratio)


# Both slow (the small-signal search's case 96 s in the 2026-12-25 full run): the default run has the
# design command's interrupt during its compile (tests/test_interrupts.py).
@pytest.mark.slow
@pytest.mark.parametrize("stage", ["small-signal search", "refinement through the solver"])
def test_a_signal_after_the_first_stage_writes_the_best_design_so_far(tmp_path, stage):
    """SIGINT to a real `fcsjax design-test` in its own process as the refinement through the solver
    begins (its compile), or once it has reported two evaluations: acknowledged within 5 s, exit 130,
    and DIR/design.json (status interrupted, the stage, the best criterion so far, the baseline's
    report) with DIR/scenario.toml, a scenario file that reads back with the same tones, the current's
    peak at the limit."""
    import re
    import signal

    from test_interrupts import signalled_when

    from fcsjax import scenario

    text = SPACE.format(design="starts = 2\nrefine_tones = 4\nrefine_iterations = 40", limits='stroke = "5 mm"')
    space, out = _space(tmp_path, text=text), tmp_path / "out"
    small = re.compile(r"the small-signal design: criterion (\S+);")
    evaluation = re.compile(r"refinement through the solver .* evaluation (\d+): criterion (\S+)")
    if stage == "small-signal search":
        def when(lines):
            return any(small.search(ln) for ln in lines)
    else:
        def when(lines):
            return sum(bool(evaluation.search(ln)) for ln in lines) >= 2
    rc, ack, waited, printed = signalled_when(["design-test", str(space), "--out", str(out)], signal.SIGINT, when)
    assert rc == 130 and ack < 5 and waited < 30, (rc, ack, waited, printed)
    assert f"interrupted: writing the best design so far, from the {stage}" in printed, printed
    assert sorted(p.name for p in out.iterdir()) == ["design.json", "scenario.toml"]
    doc = json.loads((out / "design.json").read_text())
    assert doc["status"] == "interrupted" and doc["stage"] == stage, doc
    best = doc["best_so_far"]["criterion_value"]
    criteria = [float(m.group(2)) for m in map(evaluation.search, printed.splitlines()) if m]
    if stage == "small-signal search":
        assert best == pytest.approx(float(small.search(printed).group(1)), rel=1e-5) and not criteria
        # every tone of the band (the refinement had not yet picked its 4)
        assert len(doc["tones"]) == int(re.search(r"small-signal search over (\d+) tones", printed).group(1)) > 4
    else:  # the best of the evaluations ended when the signal came (one more may end in the grace)
        assert max(criteria[:2]) <= best * (1 + 1e-6) and best <= max(criteria) * (1 + 2e-6)
        assert len(doc["tones"]) == 4
    assert set(doc["baseline"]["predicted_std_error"]) == set(doc["parameters"]) and "not_done" in doc
    assert (out / "scenario.toml").read_text().startswith("# INTERRUPTED: the best design so far")
    sc = scenario.load_scenario(out / "scenario.toml")
    current = np.asarray(jax.vmap(sc.inputs.current)(jnp.asarray(sc.ts)))
    t = np.asarray(sc.ts)
    expected = sum(tone["amplitude_A"] * np.sin(2 * np.pi * tone["frequency_Hz"] * (t - doc["start_s"])
                                                + tone["phase_rad"]) for tone in doc["tones"]) * (t >= doc["start_s"])
    np.testing.assert_allclose(current, expected, atol=1e-9)
    assert 1.4e-3 < np.max(np.abs(current)) <= 1.5e-3 * (1 + 1e-9)


def _shortened_example_space(tmp_path):
    """The shipped design space (identification/example/design_space.toml, the README's command) with
    its record cut to 0.3 s and its search shortened: one start, 8 tones and 4 levels, 2 tones refined
    for one iteration. Same file, same code path (parse, small-signal search, refinement through the
    solver, outputs); only the sizes differ."""
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "identification" / "example" / "design_space.toml").read_text()
    for old, new in (('duration = "1 s"', 'duration = "0.3 s"'), ('duration = "0.8 s"', 'duration = "0.2 s"'),
                     ("starts = 6", "starts = 1"), ("refine_tones = 8", "refine_tones = 2"),
                     ("refine_iterations = 16", "refine_iterations = 1"), ("steps = 18", "steps = 4"),
                     ("tones = 32", "tones = 8")):
        assert text.count(old) == 1, old  # the shipped file still says what this shortening changes
        text = text.replace(old, new)
    space = tmp_path / "design_space.toml"
    space.write_text(text)
    return space


def test_the_shipped_design_space_runs_end_to_end_shortened(tmp_path, capsys):
    """The README's `fcsjax design-test identification/example/design_space.toml` on the shortened
    space (_shortened_example_space): every output written, every limit kept, a finite predicted
    standard error for each parameter of both tests. (So short a search need not beat the baseline:
    one start refined once on 0.3 s ended at 1.49x the baseline's worst ratio when this was written;
    the full space's figures are benchmarks/headlines.py's.)"""
    from fcsjax.cli import main

    out = tmp_path / "out"
    assert main(["design-test", str(_shortened_example_space(tmp_path)), "--out", str(out)]) == 0, \
        capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["design.json", "information.png", "input.png", "record.png",
                                                     "scenario.toml"]
    doc = json.loads((out / "design.json").read_text())
    assert set(doc["std_error_ratio"]) == {"actuator.fluid.bulk_modulus", "actuator.cylinder.internal_leak_area",
                                           "actuator.ehsv.area_gradient"}
    assert all(v["margin"] >= 0 for v in doc["limits"].values())
    for test in ("designed", "baseline"):
        assert all(0 < v["value"] < math.inf for v in doc[test]["predicted_std_error"].values()), doc[test]
    assert all(0 < r < math.inf for r in doc["std_error_ratio"].values())


# Slow: at the design's own tolerances (rtol = atol = 1e-6) the gradient is that of the discrete solve,
# whose sensitivities' derivatives are not error-controlled: measured on this case (2026-12-25), its
# norm 0.004937 in one process and 0.005303 in another (the same code; the accept / reject sequence
# moves with rounding), the phases' components 50 % off those at 1e-9, against 0.005213 at 1e-9; so
# the check against differences needs tight solves: ~10 minutes on 2 cores.
@pytest.mark.slow
def test_the_refinements_gradient_is_its_objectives_derivative(tmp_path):
    """The refinement's gradient (reverse mode through the record-and-sensitivities solve) against
    central differences of its own objective, on the shortened shipped space solved at 1e-9, along the
    gradient (so that a wrong direction shows as well as a wrong length) in the 8 variables (2 tones'
    log amplitudes and phases, 4 levels). Measured when this was written: 0.0052129 against 0.0052155
    by differences (step 1e-2). Forward over forward mode through the solver, which this replaced,
    gave 1.96e-6 against 7.39e-6 by differences on a 0.15 s record (the step start's field lost its
    outer tangent)."""
    import dataclasses

    from identification.design.run import noise_sigmas
    from identification.design.solver import noise_free_record, refinement_gradient, refinement_problem

    space = design.load_space(_shortened_example_space(tmp_path))
    sigma = noise_sigmas(space, noise_free_record(space, space.scenario.inputs))
    problem = refinement_problem(space, sigma, np.asarray(space.frequencies)[[1, 4]])
    problem = eqx.tree_at(lambda p: p.config, problem,
                          dataclasses.replace(problem.config, rtol=1e-9, atol=1e-9, max_steps=400_000))
    x = jnp.asarray([np.log(0.3), np.log(0.2), 0.4, 2.0, 0.3, -0.2, 0.1, 0.25])
    g, (obj, value) = refinement_gradient(problem, x)
    assert np.isfinite(float(obj)) and float(obj) == float(value)  # within the limits: no penalty
    d, h = np.asarray(g) / np.linalg.norm(g), 1e-2
    hi, lo = (float(refinement_gradient(problem, x + s * h * jnp.asarray(d))[1][0]) for s in (1, -1))
    fd = (hi - lo) / (2 * h)
    assert abs(np.linalg.norm(g) - fd) < 2e-3 * abs(fd), (np.linalg.norm(g), fd)


@pytest.mark.parametrize("tones, steps", [(5, 4), (5, 0), (0, 3)])
def test_the_tabulated_wave_is_the_input_wave(tones, steps):
    """The small-signal search's current on the peak grid (WaveBasis: products with tabulated sines,
    cosines and level indicators) is input_wave's, sines evaluated at each point, to rounding; a
    level applies from its step time on (a grid point on the time included), zero before the first."""
    from identification.design.waves import WaveBasis, input_wave, peak_grid

    rng = np.random.default_rng(3)
    ts, start = np.linspace(0.0, 0.3, 301), 0.05
    grid = peak_grid(ts, start)
    freqs, step_times = np.linspace(3.0, 170.0, tones), start + 0.05 * np.arange(steps)
    a, ph, lv = rng.uniform(0.1, 1.0, tones), rng.uniform(0, 2 * np.pi, tones), rng.normal(size=steps)
    want = input_wave(jnp.asarray(a), jnp.asarray(ph), jnp.asarray(freqs), jnp.asarray(lv), step_times, grid, start)
    got = WaveBasis(freqs, step_times, grid, start)(jnp.asarray(a), jnp.asarray(ph), jnp.asarray(lv))
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=0, atol=1e-12 * (np.sum(a) + np.sum(np.abs(lv))))
    if not tones:  # levels alone: exactly each level from its time on, exactly zero before the first
        assert np.array_equal(np.asarray(got), np.asarray(want))
