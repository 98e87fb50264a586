"""Scenarios: what to simulate, as a TOML file (every dimensional value with its unit).

A scenario names the rig (``active-active`` open loop, ``single-actuator`` on a mass/spring test rig,
``closed-loop``: the surface with both position loops closed, ``single-actuator-closed-loop``: the rig
under its own lane), the output time axis, the input signals (``constant``, ``step``, ``sine``,
``chirp``, ``multisine``; ``sequence``: steps and ramps at given times; ``sum`` of any signals;
``table``: samples interpolated, inline or from a CSV column), the failures, parameter overrides,
sensor noise on the written record and the solver settings. The file's form, key by key:
``docs/files.md`` (Scenario files); :data:`DEFAULT_SCENARIO_TOML` is a commented example
(``fcsjax scenario`` prints it). :func:`read_signal` reads one input's signal for any
:class:`fcsjax.files.toml.Reader`, so that other files can use the same form.

Every problem raises :class:`ScenarioError`, one line naming the file and the key. Noise is
measurement noise, added to the outputs ``fcsjax simulate`` writes, never to the model's states.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from fcsjax.files import parameters as parameter_files, records as _io, toml as _toml
from fcsjax.physics import params as _params, units
from fcsjax.physics.components import line, supply
from fcsjax.physics.signals import NEVER, Chirp, Constant, Failures, Multisine, Sampled, Sequence, Sine, Step, Sum
from fcsjax.physics.system import ActiveActive, PlantInputs, Rig, RigInputs, RigParams
from fcsjax.solve.closed_loop import (
    ClosedLoop,
    ClosedLoopInputs,
    HeldPlant,
    RigClosedLoopInputs,
    rig_loop,
    simulate_closed_loop,
)
from fcsjax.solve.simulate import SolverConfig, simulate


class ScenarioError(ValueError):
    """A scenario that is unreadable or wrong: one line naming the file and the key."""


class ScenarioParameterError(ScenarioError, _params.ParameterError):
    """A wrong ``[parameters]`` entry of a scenario (both a ScenarioError and a ParameterError)."""


ACTIVE_ACTIVE = "active-active"
SINGLE_ACTUATOR = "single-actuator"
CLOSED_LOOP = "closed-loop"
RIG_CLOSED_LOOP = "single-actuator-closed-loop"
RIGS = (ACTIVE_ACTIVE, SINGLE_ACTUATOR, CLOSED_LOOP, RIG_CLOSED_LOOP)
LOOPS = (CLOSED_LOOP, RIG_CLOSED_LOOP)
RIG_TREES = (SINGLE_ACTUATOR, RIG_CLOSED_LOOP)  # the rigs whose parameters are RigParams
MAX_SAMPLES = 10_000_000
MAX_COMPONENTS = 1000

_RIG_OUTPUTS = ("current_1", "xp_1", "vp_1", "xv_1", "p_a_1", "p_b_1", "p_supply_1", "p_inlet_1", "p_return_1",
                "q_supply_1", "q_return_1", "force_1", "mode_1", "x_load", "external_force")
_LOOP_OUTPUTS = ("theta_cmd", "theta_ref", "ram_cmd_1", "lvdt_1", "error_1", "ram_cmd_2", "lvdt_2", "error_2")
_PLANT_OUTPUTS = tuple(n for n in _io.CHANNELS if n not in ("x_load", "external_force") + _LOOP_OUTPUTS)
OUTPUTS = {
    SINGLE_ACTUATOR: _RIG_OUTPUTS,
    ACTIVE_ACTIVE: _PLANT_OUTPUTS,
    CLOSED_LOOP: _PLANT_OUTPUTS + _LOOP_OUTPUTS,
    RIG_CLOSED_LOOP: _RIG_OUTPUTS + tuple(n for n in _LOOP_OUTPUTS if not n.endswith("_2")),
}
"""The outputs (:data:`fcsjax.files.records.CHANNELS` names) that each rig's simulation gives."""

DEFAULT_SOURCE = "<default scenario>"
DEFAULT_SCENARIO_TOML = """\
# The built-in scenario of `fcsjax simulate` (open loop).
[simulation]
description = "open loop: 1 Hz sine on both valves (2: +0.005 mA), 2000 N m hinge moment step at 0.8 s"
duration = "1.5 s"
sample_time = "1 ms"
rig = "active-active"

[inputs.current_1]
type = "sine"
amplitude = "2 mA"
frequency = "1 Hz"
start = "0.1 s"

[inputs.current_2]       # the same command with a 0.005 mA mismatch, so that the force fight shows
type = "sine"
amplitude = "2 mA"
frequency = "1 Hz"
start = "0.1 s"
offset = "0.005 mA"

[inputs.hinge_moment]
type = "step"
time = "0.8 s"
after = "2000 N m"
"""


@dataclass(frozen=True, eq=False)
class Scenario:
    """A loaded scenario. Unpacks as ``system, params, inputs, ts = scenario``."""

    system: Any  # ActiveActive(), Rig() or ClosedLoop()
    params: Any  # Params or RigParams
    inputs: Any  # PlantInputs, RigInputs or ClosedLoopInputs
    ts: np.ndarray  # s, output times
    rig: str = ACTIVE_ACTIVE
    config: SolverConfig = field(default_factory=SolverConfig)
    source: str = DEFAULT_SOURCE
    description: str = ""
    noise: Noise = field(default_factory=lambda: Noise())  # measurement noise of the written record

    def __iter__(self):
        return iter((self.system, self.params, self.inputs, self.ts))

    @property
    def duration(self) -> float:
        return float(self.ts[-1] - self.ts[0])

    def simulate(self):
        """Run it: :func:`fcsjax.solve.simulate.simulate` with this scenario's system, inputs and solver (for
        the closed loop :func:`fcsjax.solve.closed_loop.simulate_closed_loop`, kept at the output times)."""
        if self.rig not in LOOPS:
            return simulate(self.params, self.inputs, self.ts, system=self.system, config=self.config)
        tr = simulate_closed_loop(self.params, self.inputs, self.duration, loop=self.system, config=self.config)
        stride = _stride(self.system, self.ts)
        keep = lambda x: x[::stride]  # noqa: E731
        return eqx.tree_at(lambda t: (t.ts, t.states, t.outputs), tr,
                           (keep(tr.ts), jax.tree.map(keep, tr.states), {k: keep(v) for k, v in tr.outputs.items()}))


def _stride(loop: ClosedLoop, ts) -> int:
    return int(round(float(ts[1] - ts[0]) * loop.sample_rate)) if len(ts) > 1 else 1


# --------------------------------------------------------------------------------------------------
# Values
# --------------------------------------------------------------------------------------------------

# kind: (SI unit, unit used in examples)
_KINDS = {
    "time": ("s", "s"),
    "frequency": ("Hz", "Hz"),
    "angle": ("rad", "deg"),
    "current": ("A", "mA"),
    "torque": ("N m", "N m"),
    "force": ("N", "N"),
}


LIMITS = {"current": 1.0}
"""The largest magnitude (SI) an input of a kind may take: 1 A of valve current, 100 times the rated
current of the largest flight servovalves (a larger value is a typo or a unit slip, and would only
run the solver to its step budget)."""

MAX_SUM_DEPTH = 16  # sums within sums, at most


def _signal_value(r: _toml.Reader, key: str, raw, kind: str) -> float:
    """A value of a signal of ``kind`` (its unit required), within :data:`LIMITS`."""
    v = r.quantity(key, raw, *_KINDS[kind])
    if kind in LIMITS and not abs(v) <= LIMITS[kind]:
        raise r.error(key, f"{raw!r} is beyond any servovalve's range (at most {LIMITS[kind]:g} {_KINDS[kind][0]} "
                           "in magnitude)")
    return v


class _Reader(_toml.Reader):
    def __init__(self, source: str, base_dir: Path | None):
        super().__init__(source, ScenarioError)
        self.base_dir = base_dir

    def kind(self, key: str, raw, kind: str) -> float:
        return self.quantity(key, raw, *_KINDS[kind])


_join = _toml.join
_describe = _toml.describe


# --------------------------------------------------------------------------------------------------
# Signals
# --------------------------------------------------------------------------------------------------

# type: (class, {key: kind or None for the input's own kind}, required keys)
_SIGNALS = {
    "constant": (Constant, {"value": None}, ("value",)),
    "step": (Step, {"time": "time", "after": None, "before": None}, ("time", "after")),
    "sine": (Sine, {"amplitude": None, "frequency": "frequency", "offset": None, "start": "time", "phase": "angle"},
             ("amplitude", "frequency")),
    "chirp": (Chirp, {"amplitude": None, "f0": "frequency", "f1": "frequency", "duration": "time", "start": "time",
                      "offset": None}, ("amplitude", "f0", "f1", "duration")),
    "multisine": (Multisine, {"amplitude": None, "f0": "frequency", "f1": "frequency", "components": "count",
                              "start": "time", "offset": None}, ("amplitude", "f0", "f1")),
}

_INPUTS = {
    ACTIVE_ACTIVE: {"current_1": "current", "current_2": "current", "hinge_moment": "torque"},
    SINGLE_ACTUATOR: {"current_1": "current", "external_force": "force"},
    CLOSED_LOOP: {"theta_cmd": "angle", "hinge_moment": "torque"},
    RIG_CLOSED_LOOP: {"theta_cmd": "angle", "external_force": "force"},
}


SIGNAL_TYPES = (*_SIGNALS, "sequence", "sum", "table")
"""Every ``type`` of an input signal in a scenario file."""

INTERPOLATIONS = ("linear", "cubic")


def _signal(r: _Reader, key: str, raw, kind: str):
    return read_signal(r, key, raw, kind, r.base_dir)


def read_signal(r: _toml.Reader, key: str, raw, kind: str, base_dir: str | Path | None = None):
    """The signal (:mod:`fcsjax.physics.signals`, SI) of the TOML value ``raw`` at ``key``: a table with a
    ``type`` (:data:`SIGNAL_TYPES`) or a value such as ``"2 mA"`` (a constant). ``kind`` is what the input
    measures (``"current"``, ``"force"``, ``"torque"``, ``"angle"``, ...: a :data:`_KINDS` name); ``base_dir``
    is the folder a table's relative ``csv`` is taken from (default: the working folder). Any
    :class:`fcsjax.files.toml.Reader` works; every problem is its ``error``, one line naming ``key``."""
    if kind not in _KINDS:
        raise ValueError(f"unknown signal kind {kind!r} (one of {', '.join(_KINDS)})")
    q = lambda k, v, kd: _signal_value(r, k, v, kd)  # noqa: E731
    if isinstance(raw, str):  # shorthand for a constant
        return Constant(q(key, raw, kind))
    if not isinstance(raw, dict):
        raise r.error(key, f"expected a signal table (type = {' | '.join(SIGNAL_TYPES)}) or a value such as "
                           f"'1 {_KINDS[kind][1]}', got {_describe(raw)}")
    if "type" not in raw:
        raise r.error(_join(key, "type"), f"missing (one of {', '.join(SIGNAL_TYPES)})")
    typ = r.string(_join(key, "type"), raw["type"], SIGNAL_TYPES)
    if typ == "sequence":
        return _sequence(r, key, raw, kind)
    if typ == "sum":
        return _sum(r, key, raw, kind, base_dir)
    if typ == "table":
        return _table_signal(r, key, raw, kind, base_dir)
    cls, fields, required = _SIGNALS[typ]
    r.table(key, raw, ("type", *fields), required)
    values = {name: _count(r, _join(key, name), raw[name]) if fkind == "count" else
              q(_join(key, name), raw[name], fkind or kind) for name, fkind in fields.items() if name in raw}
    for name in ("frequency", "f0", "f1"):
        if name in values and values[name] < 0:
            raise r.error(_join(key, name), f"{raw[name]!r}: a frequency must not be negative")
    if typ == "chirp" and values["duration"] <= 0:
        raise r.error(_join(key, "duration"), f"{raw['duration']!r}: must be positive")
    if typ == "multisine":
        if values["f0"] <= 0 or values["f1"] < values["f0"]:
            raise r.error(key, f"f0 = {raw['f0']!r}, f1 = {raw['f1']!r}: need 0 < f0 <= f1")
    return cls(**values)


def _tables(r: _toml.Reader, key: str, raw, what: str) -> list:
    """``raw`` if it is a non-empty array of tables (``[[key]]`` or an inline array)."""
    if not isinstance(raw, list) or not raw:
        got = "an empty array" if raw == [] else _describe(raw)
        raise r.error(key, f"expected a non-empty array of {what} ([[{key}]] or [{{...}}, ...]), got {got}")
    return raw


def _sequence(r: _toml.Reader, key: str, raw, kind: str) -> Sequence:
    r.table(key, raw, ("type", "initial", "steps"), ("steps",))
    skey = _join(key, "steps")
    entries = _tables(r, skey, raw["steps"], "steps such as {time = '0.1 s', value = '2 mA'}")
    initial = _signal_value(r, _join(key, "initial"), raw["initial"], kind) if "initial" in raw else 0.0
    times, values, ramps = [], [], []
    for i, e in enumerate(entries):
        ekey = f"{skey}[{i + 1}]"
        r.table(ekey, e, ("time", "value", "ramp"), ("time", "value"))
        t = r.quantity(_join(ekey, "time"), e["time"], *_KINDS["time"])
        if times and not t > times[-1]:
            raise r.error(_join(ekey, "time"), f"{e['time']!r} is not after the previous entry's time "
                                               f"{entries[i - 1]['time']!r} (times must increase)")
        ramp = r.quantity(_join(ekey, "ramp"), e["ramp"], *_KINDS["time"]) if "ramp" in e else 0.0
        if ramp < 0:
            raise r.error(_join(ekey, "ramp"), f"{e['ramp']!r}: must not be negative")
        times.append(t)
        values.append(_signal_value(r, _join(ekey, "value"), e["value"], kind))
        ramps.append(ramp)
    for i in range(len(times) - 1):
        if times[i] + ramps[i] - times[i + 1] > 1e-12 * max(1.0, abs(times[i + 1])):
            raise r.error(f"{skey}[{i + 1}].ramp", f"{entries[i]['ramp']!r} from {entries[i]['time']!r} ends after "
                                                   f"the next entry's time {entries[i + 1]['time']!r}")
    return Sequence(times=np.asarray(times), values=np.asarray(values), ramps=np.asarray(ramps), initial=initial)


def _sum(r: _toml.Reader, key: str, raw, kind: str, base_dir) -> Sum:
    r.table(key, raw, ("type", "terms"), ("terms",))
    if key.count(".terms[") >= MAX_SUM_DEPTH:
        raise r.error(key, f"a sum nested more than {MAX_SUM_DEPTH} deep: write its terms into one sum")
    tkey = _join(key, "terms")
    terms = _tables(r, tkey, raw["terms"], "signal tables")
    return Sum(tuple(read_signal(r, f"{tkey}[{i + 1}]", t, kind, base_dir) for i, t in enumerate(terms)))


def _numbers(r: _toml.Reader, key: str, raw) -> np.ndarray:
    if not isinstance(raw, list):
        raise r.error(key, f"expected an array of numbers, got {_describe(raw)}")
    return np.asarray([float(r.number(f"{key}[{i + 1}]", v)) for i, v in enumerate(raw)], dtype=float)


def _unit(r: _toml.Reader, key: str, raw, si: str) -> float:
    """The factor to SI of the unit string ``raw`` (of the dimension of ``si``)."""
    try:
        return units.conversion_factor(r.string(key, raw), si)
    except units.UnitError as e:
        raise r.error(key, str(e)) from None


def _table_signal(r: _toml.Reader, key: str, raw, kind: str, base_dir) -> Sampled:
    inline = ("times", "time_unit", "values", "unit")
    r.table(key, raw, ("type", "csv", "column", *inline, "interpolation"))
    interpolation = r.string(_join(key, "interpolation"), raw.get("interpolation", "linear"), INTERPOLATIONS)
    si = _KINDS[kind][0]
    if "csv" in raw:
        for k in inline:
            if k in raw:
                raise r.error(_join(key, k), "not with csv (a table is either csv and column, or times and values)")
        if "column" not in raw:
            raise r.error(_join(key, "column"), "missing (required with csv)")
        ts, ys = _csv_column(r, key, raw, si, base_dir)
    else:
        if "column" in raw:
            raise r.error(_join(key, "column"), "only with csv")
        for k in inline:
            if k not in raw:
                raise r.error(_join(key, k), "missing (required: csv and column, or times, time_unit, values, unit)")
        ts = _numbers(r, _join(key, "times"), raw["times"]) * _unit(r, _join(key, "time_unit"), raw["time_unit"], "s")
        ys = _numbers(r, _join(key, "values"), raw["values"]) * _unit(r, _join(key, "unit"), raw["unit"], si)
        if len(ts) != len(ys):
            raise r.error(_join(key, "values"), f"{len(ys)} values for {len(ts)} times (need one per time)")
        if len(ts) < 2:
            raise r.error(_join(key, "times"), f"{len(ts)} point(s), at least 2 needed")
        bad = np.flatnonzero(np.diff(ts) <= 0)
        if bad.size:
            i = int(bad[0]) + 1
            raise r.error(f"{key}.times[{i + 1}]", f"{raw['times'][i]!r} is not after {raw['times'][i - 1]!r} "
                                                   "(times must increase)")
    if interpolation == "cubic":
        return Sampled.spline(ts, ys)
    return Sampled(times=jnp.asarray(ts), values=jnp.asarray(ys))


def _csv_column(r: _toml.Reader, key: str, raw, si: str, base_dir):
    ckey = _join(key, "csv")
    path = Path(r.string(ckey, raw["csv"]))
    if not path.is_absolute() and base_dir is not None:
        path = Path(base_dir) / path
    try:
        ts, cols = _io.read_csv(path)
        header = _io.header_units(path)
    except _io.CsvError as e:
        raise r.error(ckey, " ".join(str(e).split())) from None
    except FileNotFoundError:
        raise r.error(ckey, f"no such file {str(path)!r}") from None
    except OSError as e:
        raise r.error(ckey, f"cannot read {str(path)!r}: {e.strerror or e}") from None
    col = r.string(_join(key, "column"), raw["column"])
    if col not in cols:
        raise r.error(_join(key, "column"), f"{str(path)!r} has no column {col!r} (has: {', '.join(cols) or 'none'})")
    have = header[col]
    if units.dimension(have) != units.dimension(si):
        raise r.error(_join(key, "column"), f"column {col!r} [{have}] is a {units.describe(have)}, the input needs "
                                            f"a {units.describe(si)}")
    if len(ts) < 2:
        raise r.error(ckey, f"{str(path)!r} has {len(ts)} data row(s), at least 2 needed")
    return ts, cols[col]


def _count(r: _Reader, key: str, raw) -> int:
    if isinstance(raw, bool) or not isinstance(raw, int) or not 1 <= raw <= MAX_COMPONENTS:
        raise r.error(key, f"expected an integer from 1 to {MAX_COMPONENTS}, got {_describe(raw)}")
    return raw


# --------------------------------------------------------------------------------------------------
# Noise
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Noise:
    """Measurement noise of a record: per output, ``(sigma, relative)`` (SI, or a fraction of the
    channel's peak-to-peak when ``relative``), and the generator's seed."""

    seed: int = 0
    channels: dict = field(default_factory=dict)

    def apply(self, outputs: dict) -> dict:
        """``outputs`` (name -> array) with the noise added (a new dict; outputs without noise kept)."""
        rng = np.random.default_rng(self.seed)
        noisy = dict(outputs)
        for name in sorted(self.channels):  # a fixed order: the same seed gives the same noise
            sigma, relative = self.channels[name]
            y = np.asarray(outputs[name], dtype=float)
            s = sigma * float(np.ptp(y)) if relative else sigma
            noisy[name] = y + s * rng.standard_normal(y.shape)
        return noisy


def _noise(r: _Reader, raw, rig: str) -> Noise:
    if raw is None:
        return Noise()
    if not isinstance(raw, dict):
        raise r.error("noise", f"expected a table, got {_describe(raw)}")
    seed = raw.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise r.error("noise.seed", f"expected a non-negative integer, got {_describe(seed)}")
    channels = {}
    for name, v in raw.items():
        if name == "seed":
            continue
        key = f"noise.{name}"
        if name not in OUTPUTS[rig]:
            raise r.error(key, f"not an output of the {rig} system (has: {', '.join(OUTPUTS[rig])})")
        try:
            channels[name] = units.toml_spread(v, _io.CHANNELS[name].si_unit, _io.CHANNELS[name].unit)
        except units.UnitError as e:
            raise r.error(key, str(e)) from None
    return Noise(seed=seed, channels=channels)


def _failures(r: _Reader, raw, rig: str) -> Failures:
    n = 1 if rig in RIG_TREES else 2
    kinds = ("hydraulic_loss", "electrical_loss", "spool_jam")
    allowed = [f"{k}_{i}" for k in kinds for i in range(1, n + 1)] + ["transition"]
    r.table("failures", raw, allowed)
    times = {k: [NEVER, NEVER] for k in kinds}
    for k in kinds:
        for i in range(1, n + 1):
            key = f"{k}_{i}"
            if key not in raw:
                continue
            v = raw[key]
            if isinstance(v, str) and v.strip().lower() == "never":
                continue
            t = r.kind(f"failures.{key}", v, "time")
            if t < 0:
                raise r.error(f"failures.{key}", f"{v!r}: an onset time must not be negative")
            times[k][i - 1] = t
    extra = {}
    if "transition" in raw:
        extra["transition"] = r.kind("failures.transition", raw["transition"], "time")
        if extra["transition"] <= 0:
            raise r.error("failures.transition", f"{raw['transition']!r}: must be positive")
    return Failures(hydraulic_loss=tuple(times["hydraulic_loss"]), electrical_loss=tuple(times["electrical_loss"]),
                    spool_jam=tuple(times["spool_jam"]), **extra)


# --------------------------------------------------------------------------------------------------
# Parameters and solver
# --------------------------------------------------------------------------------------------------


def _base_params(r: _Reader, raw) -> _params.Params:
    if raw is None:
        return _params.Params()
    name = r.string("simulation.parameters", raw)
    path = Path(name)
    if not path.is_absolute() and r.base_dir is not None:
        path = r.base_dir / path
    try:
        return parameter_files.load(path)
    except _params.ParameterError as e:
        raise ScenarioParameterError(f"{r.source}: simulation.parameters: {e}") from None
    except OSError as e:
        raise r.error("simulation.parameters", f"cannot read {str(path)!r}: {e.strerror or e}") from None


def _from_dict(r: _Reader, table: dict, base):
    try:
        return parameter_files.from_dict(table, base, source=f"{r.source}: parameters")
    except _params.ParameterError as e:
        raise ScenarioParameterError(str(e)) from None


def _parameters(r: _Reader, raw, rig: str, base: _params.Params):
    raw = {} if raw is None else raw
    if not isinstance(raw, dict):
        raise r.error("parameters", f"expected a table, got {_describe(raw)}")
    if rig not in RIG_TREES:
        return _from_dict(r, raw, base)
    groups = ("actuator", "actuator_1", "load")
    for k, v in raw.items():
        if k not in groups:
            raise r.error(f"parameters.{k}", f"not a parameter group of the {SINGLE_ACTUATOR} rig "
                                             "(has: actuator, load)")
        if not isinstance(v, dict):
            raise r.error(f"parameters.{k}", f"expected a table, got {_describe(v)}")
    p = _from_dict(r, {k: v for k, v in raw.items() if k != "load"}, base)
    rig_params = RigParams(actuator=p.actuator_1)
    if "load" in raw:  # the rig's own group, read by the same parameter reader
        rig_params = _from_dict(r, {"load": raw["load"]}, rig_params)
    return rig_params


SOLVER_KEYS = ("method", "rtol", "atol", "max_steps", "max_steps_per_sample", "dtmax")


def read_solver(r: _toml.Reader, key: str, raw, allowed=SOLVER_KEYS, **fixed) -> SolverConfig:
    """A :class:`SolverConfig` from a solver table at ``key`` (the keys ``allowed`` of :data:`SOLVER_KEYS`),
    with ``fixed`` settings (e.g. ``adjoint="forward"``) on top; any :class:`fcsjax.files.toml.Reader`."""
    r.table(key, raw, allowed)
    kw = dict(fixed)
    if "method" in raw:
        kw["solver"] = r.string(f"{key}.method", raw["method"])
    for name in ("rtol", "atol"):
        if name in raw:
            kw[name] = r.fraction(f"{key}.{name}", raw[name])
    for name in ("max_steps", "max_steps_per_sample"):
        if name in raw:
            kw[name] = r.positive_integer(f"{key}.{name}", raw[name])
    if "dtmax" in raw:
        kw["dtmax"] = r.quantity(f"{key}.dtmax", raw["dtmax"], *_KINDS["time"])
        if not kw["dtmax"] > 0:
            raise r.error(f"{key}.dtmax", f"{raw['dtmax']!r}: must be positive")
    config = SolverConfig(**kw)
    try:
        config.make_solver()
    except ValueError as e:
        raise r.error(f"{key}.method", str(e)) from None
    return config


def _solver(r: _Reader, raw) -> SolverConfig:
    return SolverConfig() if raw is None else read_solver(r, "solver", raw)


# --------------------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------------------


def _time_axis(r: _Reader, sim: dict) -> np.ndarray:
    duration = r.kind("simulation.duration", sim["duration"], "time")
    if duration <= 0:
        raise r.error("simulation.duration", f"{sim['duration']!r}: must be positive")
    dt = r.kind("simulation.sample_time", sim["sample_time"], "time")
    if dt <= 0:
        raise r.error("simulation.sample_time", f"{sim['sample_time']!r}: must be positive")
    n = math.floor(duration / dt + 1e-9)
    if n < 1:
        raise r.error("simulation.sample_time",
                      f"{sim['sample_time']!r} is longer than the duration {sim['duration']!r}")
    if n + 1 > MAX_SAMPLES:
        raise r.error("simulation.sample_time", f"{n + 1} samples are too many (at most {MAX_SAMPLES}); "
                                                "increase the sample time")
    return np.arange(n + 1, dtype=float) * dt


def system_for(rig: str, line_modes: int = line.N_MODES, **options):
    """The system a rig kind names (one of :data:`RIGS`), its lines with ``line_modes`` modes each and
    the plant's other structural ``options`` (``accumulator``, ``line_friction``, ``line_modulus``,
    ``line_cavity``: :class:`fcsjax.ActiveActive`'s)."""
    if rig in (ACTIVE_ACTIVE, CLOSED_LOOP):
        plant = ActiveActive(line_modes=line_modes, **options)
        return plant if rig == ACTIVE_ACTIVE else ClosedLoop(held=HeldPlant(plant))
    plant = Rig(line_modes=line_modes, **options)
    return rig_loop(plant=plant) if rig == RIG_CLOSED_LOOP else plant


def line_modes(r: _toml.Reader, key: str, raw) -> int:
    """A ``line_modes`` value from a file: the number of quarter-wave modes of each line, 1 to 32."""
    n = r.positive_integer(key, raw)
    if n > line.MAX_MODES:
        raise r.error(key, f"{raw!r}: at most {line.MAX_MODES} modes per line")
    return n


# The plant's structural settings a file may give, beside its other keys: in a scenario's
# [simulation], in an experiment file's [[experiment]] (docs/files.md, docs/model.md).
SYSTEM_KEYS = ("line_modes", "line_band", "line_friction", "line_modulus", "line_cavity", "accumulator")


def modes_for_params(params, band: float = line.F_MAX) -> int:
    """The fewest line modes that every line of ``params`` (a :class:`fcsjax.Params` or
    :class:`fcsjax.RigParams`) needs for the default accuracy up to ``band`` (Hz):
    :func:`fcsjax.physics.components.supply.modes_for` of each actuator's lines, the most of them."""
    acts = (params.actuator,) if isinstance(params, RigParams) else (params.actuator_1, params.actuator_2)
    return max(supply.modes_for(a.supply, a.fluid, band) for a in acts)


def read_system(r: _toml.Reader, where: str, raw: dict, rig: str, params):
    """The system of rig kind ``rig`` that table ``raw`` (at key ``where``) sets up with its
    :data:`SYSTEM_KEYS` (other keys are the caller's): ``line_modes`` a count, or "auto" (the default):
    the fewest modes that the lines of ``params`` need up to ``line_band`` (300 Hz by default; only
    with "auto"); ``line_friction``, ``line_modulus``, ``line_cavity`` one of their choices;
    ``accumulator`` true or false."""
    def key(k):
        return f"{where}.{k}" if where else k

    options = {}
    if "line_friction" in raw:
        options["line_friction"] = r.string(key("line_friction"), raw["line_friction"], line.FRICTIONS)
    if "line_modulus" in raw:
        options["line_modulus"] = r.string(key("line_modulus"), raw["line_modulus"], line.MODULI)
    if "line_cavity" in raw:
        options["line_cavity"] = r.string(key("line_cavity"), raw["line_cavity"], line.CAVITIES)
    if "accumulator" in raw:
        if not isinstance(raw["accumulator"], bool):
            raise r.error(key("accumulator"), f"expected true or false, got {_describe(raw['accumulator'])}")
        options["accumulator"] = raw["accumulator"]
    given = raw.get("line_modes", "auto")
    if given != "auto":
        if isinstance(given, str):
            raise r.error(key("line_modes"), f"{given!r}: give a number of modes (1 to {line.MAX_MODES}) or \"auto\"")
        if "line_band" in raw:
            raise r.error(key("line_band"), f"chooses the number of modes, which line_modes = {given!r} gives: "
                                            "drop one of them")
        return system_for(rig, line_modes(r, key("line_modes"), given), **options)
    band = line.F_MAX
    if "line_band" in raw:
        band = r.quantity(key("line_band"), raw["line_band"], "Hz")
        if not 0 < band <= MAX_LINE_BAND:
            raise r.error(key("line_band"), f"{raw['line_band']!r}: give a band above 0 and up to {MAX_LINE_BAND:g} Hz")
    try:
        n = modes_for_params(params, band)
    except ValueError as e:
        raise r.error(key("line_band" if "line_band" in raw else "line_modes"), f"{e}; give line_modes") from None
    return system_for(rig, n, **options)


# The widest band a line's modes are chosen for: its tail mode is tuned up to line.F_MAX, and the
# count stays a state count a solve can afford.
MAX_LINE_BAND = 2000.0


def from_table(table: dict, source: str = "<scenario>", base_dir: str | Path | None = None) -> Scenario:
    """A scenario from a dict as read from TOML; ``source`` names it in errors, ``base_dir`` is the
    folder that a relative ``simulation.parameters`` file is taken from."""
    r = _Reader(source, Path(base_dir) if base_dir is not None else None)
    r.table("", table, ("simulation", "inputs", "failures", "parameters", "solver", "noise"), ("simulation",))
    sim = r.table("simulation", table["simulation"],
                  ("duration", "sample_time", "rig", "description", "parameters") + SYSTEM_KEYS, ("duration", "sample_time"))
    rig = r.string("simulation.rig", sim.get("rig", ACTIVE_ACTIVE), RIGS)
    description = r.string("simulation.description", sim.get("description", ""))
    ts = _time_axis(r, sim)

    allowed = _INPUTS[rig]
    raw_inputs = table.get("inputs", {})
    if not isinstance(raw_inputs, dict):
        raise r.error("inputs", f"expected a table, got {_describe(raw_inputs)}")
    for k in raw_inputs:
        if k not in allowed:
            raise r.error(f"inputs.{k}", f"not an input of the {rig} system (has: {', '.join(allowed)})")
    sig = {k: _signal(r, f"inputs.{k}", raw_inputs[k], kind) if k in raw_inputs else Constant(0.0)
           for k, kind in allowed.items()}
    failures = _failures(r, table.get("failures", {}), rig)
    base = _base_params(r, sim.get("parameters"))
    p = _parameters(r, table.get("parameters"), rig, base)
    config = _solver(r, table.get("solver"))
    noise = _noise(r, table.get("noise"), rig)

    system = read_system(r, "simulation", sim, rig, p)
    if rig == ACTIVE_ACTIVE:
        inputs = PlantInputs(current=(sig["current_1"], sig["current_2"]), hinge_moment=sig["hinge_moment"],
                             failures=failures)
    elif rig in LOOPS:
        stride = (ts[1] - ts[0]) * system.sample_rate if len(ts) > 1 else 1.0
        if abs(stride - round(stride)) > 1e-6 * stride or round(stride) < 1:
            raise r.error("simulation.sample_time", f"{sim['sample_time']!r}: the closed loop's outputs are at its "
                                                    f"samples; use a multiple of {1e3 / system.sample_rate:g} ms")
        if rig == CLOSED_LOOP:
            inputs = ClosedLoopInputs(theta_cmd=sig["theta_cmd"], hinge_moment=sig["hinge_moment"], failures=failures)
        else:
            inputs = RigClosedLoopInputs(theta_cmd=sig["theta_cmd"], force=sig["external_force"], failures=failures)
    else:
        inputs = RigInputs(current=sig["current_1"], force=sig["external_force"], failures=failures)
    return Scenario(system=system, params=p, inputs=inputs, ts=ts, rig=rig, config=config, source=source,
                    description=description, noise=noise)


def loads(text: str, source: str = "<scenario>", base_dir: str | Path | None = None) -> Scenario:
    """A scenario from TOML text."""
    try:
        table = _toml.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{source}: malformed TOML: {' '.join(str(e).split())}") from None
    return from_table(table, source, base_dir)


def load_scenario(path: str | Path) -> Scenario:
    """A scenario from a TOML file; ScenarioError (one line, naming the file and key) if it is wrong."""
    path = Path(path)
    text = _toml.read_text(path, ScenarioError, "a scenario file")
    return loads(text, str(path), path.parent)


def default_scenario() -> Scenario:
    """The built-in scenario (:data:`DEFAULT_SCENARIO_TOML`): 1.5 s open loop, 1 Hz sine of 2 mA on both
    valves from 0.1 s, actuator 2 offset by 0.005 mA, a 2000 N m hinge-moment step at 0.8 s."""
    return loads(DEFAULT_SCENARIO_TOML, DEFAULT_SOURCE)
