"""Scenario files' composed signals: ``sequence`` (a step programme), ``sum`` and ``table`` (inline or
a CSV column), their one-line errors, and ``fcsjax simulate`` on a sequence input."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fcsjax import scenario
from fcsjax.files import records as io, toml as _toml
from fcsjax.physics.signals import Chirp, Sampled, Sequence, Sine, Step, Sum

HEAD = """\
[simulation]
duration = "0.05 s"
sample_time = "1 ms"
rig = "single-actuator"
line_modes = 1
"""
T = jnp.linspace(0.0, 0.5, 501)


def load(inputs: str, **kw) -> scenario.Scenario:
    return scenario.loads(HEAD + inputs, "s.toml", **kw)


def values(signal, t=T) -> np.ndarray:
    return np.asarray(jax.vmap(signal)(jnp.asarray(t)))


def test_sequence_in_array_of_tables_and_inline_forms():
    tables = load("""
[inputs.current_1]
type = "sequence"
initial = "0.5 mA"
[[inputs.current_1.steps]]
time = "0.1 s"
value = "2 mA"
[[inputs.current_1.steps]]
time = "200 ms"
value = "4 mA"
ramp = "50 ms"
[[inputs.current_1.steps]]
time = "0.3 s"
value = "0.001 A"
""").inputs.current
    inline = load("""
[inputs.current_1]
type = "sequence"
initial = "0.5 mA"
steps = [{time = "0.1 s", value = "2 mA"}, {time = "0.2 s", value = "4 mA", ramp = "50 ms"},
         {time = "0.3 s", value = "1 mA", ramp = "0 s"}]
""").inputs.current
    for s in (tables, inline):
        assert isinstance(s, Sequence)
        np.testing.assert_allclose(values(s, [0.0, 0.1, 0.2, 0.225, 0.25, 0.3]),
                                   [0.5e-3, 2e-3, 2e-3, 3e-3, 4e-3, 1e-3], rtol=1e-12)
    np.testing.assert_allclose(values(tables), values(inline), rtol=1e-15, atol=0)
    # no initial: 0 before the first entry
    s = load('[inputs.current_1]\ntype = "sequence"\nsteps = [{time = "0.1 s", value = "2 mA"}]\n').inputs.current
    assert float(s(0.05)) == 0.0 and float(s(0.1)) == pytest.approx(2e-3)


def test_sum_in_a_file_is_the_sum_of_its_terms():
    s = load("""
[inputs.external_force]
type = "sum"
[[inputs.external_force.terms]]
type = "sine"
amplitude = "100 N"
frequency = "20 Hz"
start = "0.05 s"
[[inputs.external_force.terms]]
type = "sequence"
steps = [{time = "0.1 s", value = "1 kN", ramp = "20 ms"}, {time = "0.3 s", value = "0 N"}]
[[inputs.external_force.terms]]
type = "sum"
terms = ["-50 N", {type = "step", time = "0.2 s", after = "0.1 kN"},
         {type = "chirp", amplitude = "10 N", f0 = "1 Hz", f1 = "30 Hz", duration = "0.4 s"}]
""").inputs.force
    assert isinstance(s, Sum) and len(s.terms) == 3 and isinstance(s.terms[2], Sum)
    want = (values(Sine(amplitude=100.0, frequency=20.0, start=0.05))
            + values(Sequence(times=[0.1, 0.3], values=[1000.0, 0.0], ramps=[0.02, 0.0]))
            - 50.0 + values(Step(time=0.2, after=100.0))
            + values(Chirp(amplitude=10.0, f0=1.0, f1=30.0, duration=0.4)))
    np.testing.assert_allclose(values(s), want, rtol=1e-12, atol=1e-9)
    assert float(s(0.11)) == pytest.approx(100 * np.sin(2 * np.pi * 20 * 0.06) + 500.0 - 50.0
                                           + float(Chirp(amplitude=10.0, f0=1.0, f1=30.0, duration=0.4)(0.11)))
    # every term's jumps: the sine's start, the sequence's two times and ramp ends, the step, the chirp's ends
    assert sorted(np.asarray(s.jump_times()).tolist()) == pytest.approx([0.0, 0.05, 0.1, 0.12, 0.2, 0.3, 0.3, 0.4])


def test_inline_table_interpolates_linearly():
    s = load("""
[inputs.current_1]
type = "table"
times = [0, 100, 200, 400]
time_unit = "ms"
values = [0, 2, 2, -1]
unit = "mA"
""").inputs.current
    assert isinstance(s, Sampled) and float(s.cubic) == 0.0
    np.testing.assert_allclose(values(s, [0.0, 0.1, 0.2, 0.4]), [0.0, 2e-3, 2e-3, -1e-3], rtol=1e-12)
    np.testing.assert_allclose(values(s, [0.05, 0.15, 0.3]), [1e-3, 2e-3, 0.5e-3], rtol=1e-12)
    np.testing.assert_allclose(values(s, [-1.0, 9.0]), [0.0, -1e-3], rtol=1e-12)  # held outside


def test_csv_table_gives_si_values(tmp_path):
    (tmp_path / "bench.csv").write_text("time [s],current_1 [mA],load [kN]\n0.0,0,1.5\n0.1,2,2.5\n0.2,2,0.5\n")
    folder = tmp_path / "scenarios"
    folder.mkdir()
    path = folder / "s.toml"
    path.write_text(HEAD + """
[inputs.current_1]
type = "table"
csv = "../bench.csv"
column = "current_1"
[inputs.external_force]
type = "table"
csv = "../bench.csv"
column = "load"
interpolation = "linear"
""")
    sc = scenario.load_scenario(path)
    np.testing.assert_allclose(values(sc.inputs.current, [0.0, 0.05, 0.1, 0.2]), [0.0, 1e-3, 2e-3, 2e-3], rtol=1e-12)
    np.testing.assert_allclose(values(sc.inputs.force, [0.0, 0.15]), [1500.0, 1500.0], rtol=1e-12)
    # read_signal on another reader (another error class), the CSV relative to base_dir
    r = _toml.Reader("exp.toml", KeyError)
    s = scenario.read_signal(r, "inputs.x", {"type": "table", "csv": "bench.csv", "column": "current_1"}, "current",
                             tmp_path)
    assert float(s(0.1)) == pytest.approx(2e-3)
    with pytest.raises(KeyError, match=r"exp.toml: inputs.x.column: column 'current_1' \[mA\] is a current, "
                                       r"the input needs a force"):
        scenario.read_signal(r, "inputs.x", {"type": "table", "csv": "bench.csv", "column": "current_1"}, "force",
                             tmp_path)


def test_cubic_table_follows_a_smooth_signal():
    ts = np.linspace(0.0, 0.5, 51)  # a 5 Hz sine, 20 samples a period
    text = f"""
[inputs.current_1]
type = "table"
times = {ts.tolist()}
time_unit = "s"
values = {np.sin(2 * np.pi * 5 * ts).tolist()}
unit = "mA"
interpolation = "{{}}"
"""
    cubic, linear = (load(text.format(k)).inputs.current for k in ("cubic", "linear"))
    assert float(cubic.cubic) == 1.0
    mid = (ts[5:-5] + 0.005)
    exact = 1e-3 * np.sin(2 * np.pi * 5 * mid)
    err_c, err_l = (np.max(np.abs(values(s, mid) - exact)) for s in (cubic, linear))
    assert err_c < 2e-4 * 1e-3 < 5e-3 * 1e-3 < err_l
    np.testing.assert_allclose(values(cubic, ts), 1e-3 * np.sin(2 * np.pi * 5 * ts), atol=1e-15)


SEQUENCE = '[inputs.current_1]\ntype = "sequence"\nsteps = [{steps}]\n'
TABLE = '[inputs.current_1]\ntype = "table"\n{body}\n'
INLINE = 'times = [0, 1]\ntime_unit = "s"\nvalues = [0, 1]\nunit = "mA"\n'


@pytest.mark.parametrize("inputs, match", [
    (SEQUENCE.format(steps='{time = "0.2 s", value = "1 mA"}, {time = "0.2 s", value = "2 mA"}'),
     r"s.toml: inputs.current_1.steps\[2\].time: '0.2 s' is not after the previous entry's time '0.2 s'"),
    (SEQUENCE.format(steps='{time = "0.2 s", value = "1 mA"}, {time = "100 ms", value = "2 mA"}'),
     r"inputs.current_1.steps\[2\].time: .*\(times must increase\)"),
    (SEQUENCE.format(steps='{time = "0.1 s", value = "1 mA", ramp = "0.2 s"}, {time = "0.2 s", value = "2 mA"}'),
     r"inputs.current_1.steps\[1\].ramp: '0.2 s' from '0.1 s' ends after the next entry's time '0.2 s'"),
    (SEQUENCE.format(steps='{time = "0.1 s", value = "1 mA", ramp = "-1 ms"}'),
     r"inputs.current_1.steps\[1\].ramp: '-1 ms': must not be negative"),
    (SEQUENCE.format(steps='{time = "0.1 s", value = "1 N"}'),
     r"inputs.current_1.steps\[1\].value: .*'N' is a force, expected a current"),
    (SEQUENCE.format(steps='{time = "0.1 s", value = "1 mA", hold = "1 s"}'),
     r"inputs.current_1.steps\[1\].hold: unknown key \(allowed here: time, value, ramp\)"),
    (SEQUENCE.format(steps='{value = "1 mA"}'), r"inputs.current_1.steps\[1\].time: missing"),
    (SEQUENCE.format(steps=''), r"inputs.current_1.steps: expected a non-empty array"),
    ('[inputs.current_1]\ntype = "sequence"\ninitial = "0 mA"\n', r"inputs.current_1.steps: missing"),
    ('[inputs.current_1]\ntype = "sum"\nterms = []\n', r"inputs.current_1.terms: expected a non-empty array"),
    ('[inputs.current_1]\ntype = "sum"\nterms = [{type = "step", time = "0.1 s", after = "1 N"}]\n',
     r"inputs.current_1.terms\[1\].after: .*'N' is a force, expected a current"),
    ('[inputs.current_1]\ntype = "sum"\nterms = [{type = "ramp"}]\n',
     r"inputs.current_1.terms\[1\].type: 'ramp' is not one of .*sequence, sum, table"),
    (TABLE.format(body=INLINE.replace('"mA"', '"N"')), r"inputs.current_1.unit: unit 'N' is a force, expected a current"),
    (TABLE.format(body=INLINE.replace('"s"', '"mA"')), r"inputs.current_1.time_unit: unit 'mA' is a current"),
    (TABLE.format(body=INLINE.replace("values = [0, 1]", "values = [0, 1, 2]")),
     r"inputs.current_1.values: 3 values for 2 times"),
    (TABLE.format(body=INLINE.replace("[0, 1]", "[0]")), r"inputs.current_1.times: 1 point\(s\), at least 2"),
    (TABLE.format(body=INLINE.replace("times = [0, 1]", "times = [1, 1]")),
     r"inputs.current_1.times\[2\]: 1 is not after 1"),
    (TABLE.format(body=INLINE.replace("values = [0, 1]", "values = [0, 'a']")),
     r"inputs.current_1.values\[2\]: expected a number"),
    (TABLE.format(body=INLINE.replace('unit = "mA"\n', '')), r"inputs.current_1.unit: missing"),
    (TABLE.format(body=INLINE + 'interpolation = "spline"'), r"inputs.current_1.interpolation: 'spline' is not one"),
    (TABLE.format(body=INLINE + 'column = "x"'), r"inputs.current_1.column: only with csv"),
    (TABLE.format(body='csv = "bench.csv"'), r"inputs.current_1.column: missing"),
    (TABLE.format(body='csv = "bench.csv"\ncolumn = "current_2"'),
     r"inputs.current_1.column: '.*bench.csv' has no column 'current_2' \(has: current_1, load\)"),
    (TABLE.format(body='csv = "bench.csv"\ncolumn = "load"'),
     r"inputs.current_1.column: column 'load' \[kN\] is a force, the input needs a current"),
    (TABLE.format(body='csv = "missing.csv"\ncolumn = "load"'), r"inputs.current_1.csv: no such file"),
    (TABLE.format(body='csv = "bad.csv"\ncolumn = "load"'), r"inputs.current_1.csv: .*bad.csv:3: time 0.0 does not"),
    (TABLE.format(body='csv = "bench.csv"\ncolumn = "load"\nunit = "kN"'),
     r"inputs.current_1.unit: not with csv"),
    ('[inputs.current_1]\ntype = "table"\ncolumns = "x"\n', r"inputs.current_1.columns: unknown key"),
    ('[inputs.current_1]\ntype = "sequence"\nsteps = [{time = "0.1 s", value = "1 mA"}]\nramp = "1 s"\n',
     r"inputs.current_1.ramp: unknown key \(allowed here: type, initial, steps\)"),
    ('[inputs.current_1]\ntype = "step"\ntime = "0.1 s"\nafter = "1e300 mA"\n',
     r"inputs.current_1.after: '1e300 mA' is beyond any servovalve's range \(at most 1 A in magnitude\)"),
    (SEQUENCE.format(steps='{time = "0.1 s", value = "-2 A"}'), r"inputs.current_1.steps\[1\].value: '-2 A' is beyond"),
    ('[inputs]\ncurrent_1 = "5 A"\n', r"inputs.current_1: '5 A' is beyond any servovalve's range"),
    ('[inputs.current_1]\ntype = "sum"\nterms = [' + '{type = "sum", terms = [' * 20
     + '{type = "step", time = "0.1 s", after = "1 mA"}' + "]}" * 20 + "]\n",
     r"inputs.current_1(.terms\[1\]){16}: a sum nested more than 16 deep"),
    ('[inputs]\ncurrent_1 = ["1 mA"]\n',
     r"inputs.current_1: expected a signal table \(type = constant \| step \| sine \| chirp \| multisine \| "
     r"sequence \| sum \| table\) or a value such as '1 mA'"),
])
def test_bad_signals_are_one_line_errors(tmp_path, inputs, match):
    (tmp_path / "bench.csv").write_text("time [s],current_1 [mA],load [kN]\n0,0,0\n1,1,1\n")
    (tmp_path / "bad.csv").write_text("time [s],load [kN]\n0.0,0\n0.0,1\n")
    with pytest.raises(scenario.ScenarioError, match=match) as e:
        load(inputs, base_dir=tmp_path)
    assert "\n" not in str(e.value) and str(e.value).startswith("s.toml: inputs.")


@pytest.fixture
def cache_dir(tmp_path, monkeypatch):
    """A private persistent cache for the CLI run; JAX's cache settings restored afterwards."""
    from jax.experimental.compilation_cache import compilation_cache

    names = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
             "jax_persistent_cache_min_entry_size_bytes")
    saved = {n: getattr(jax.config, n) for n in names}
    monkeypatch.setenv("FCSJAX_CACHE_DIR", str(tmp_path / "jax-cache"))
    yield
    for n, v in saved.items():
        jax.config.update(n, v)
    compilation_cache.reset_cache()


def test_simulate_runs_a_sequence_scenario(tmp_path, capsys, cache_dir):
    from fcsjax.cli import main

    path = tmp_path / "programme.toml"
    path.write_text(HEAD + """
[inputs.current_1]
type = "sequence"
[[inputs.current_1.steps]]
time = "10 ms"
value = "2 mA"
ramp = "5 ms"
[[inputs.current_1.steps]]
time = "30 ms"
value = "-1 mA"
""")
    rc = main(["simulate", str(path), "--csv", str(tmp_path / "out.csv")])
    out, err = capsys.readouterr()
    assert rc == 0, err
    ts, outputs = io.read_csv(tmp_path / "out.csv")
    assert ts.shape == (51,)
    i = {round(t * 1e3): k for k, t in enumerate(ts)}
    np.testing.assert_allclose(outputs["current_1"][[i[0], i[10], i[12], i[15], i[29], i[31], i[50]]],
                               [0.0, 0.0, 0.8e-3, 2e-3, 2e-3, -1e-3, -1e-3], rtol=1e-9, atol=1e-15)
    xp = outputs["xp_1"]
    out_, back = xp[i[29]] - xp[i[10]], xp[i[50]] - xp[i[31]]
    assert abs(out_) > 1e-5 and out_ * back < 0  # the ram follows the programme: out, then back


def test_a_file_nested_past_the_recursion_limit_is_malformed_toml(tmp_path):
    """A sum nested 400 deep: Python's TOML reader runs out of recursion before any key is read; the
    error is the file's one line, not 'maximum recursion depth exceeded'."""
    deep = ('[inputs.current_1]\ntype = "sum"\nterms = [' + '{type = "sum", terms = [' * 400
            + '{type = "step", time = "0.1 s", after = "1 mA"}' + "]}" * 400 + "]\n")
    with pytest.raises(scenario.ScenarioError, match=r"^s.toml: malformed TOML: nested too deep$"):
        load(deep, base_dir=tmp_path)
