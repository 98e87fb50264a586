"""Experiment files: which bench records to fit, which parameters, and how (the ``fcsjax fit`` input).

An experiment file (TOML, every dimensional value with its unit) names the optimiser, the shared
fitted parameters with their bounds, and per experiment a bench-schema CSV, its rig, the columns that
drive the model's inputs and how they are read between samples, the fitted channels with their noise
levels, a time window, fixed overrides and the experiment's own fitted parameters. The form, key by
key: ``docs/files.md`` (Experiment files); the shipped example: ``identification/example/``.

Every problem raises :class:`ExperimentError` (a ``ValueError``): one line naming the file and the
key, or, for a CSV that does not follow the bench schema, read_csv's message naming the CSV file and
line.
"""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np

from fcsjax.files import parameters as _parameters, records as _io, toml as _toml
from fcsjax.physics import params as _params, units
from fcsjax.physics.signals import Constant, Sampled
from fcsjax.physics.system import PlantInputs, RigInputs, RigParams
from fcsjax.scenario import (
    ACTIVE_ACTIVE,
    CLOSED_LOOP,
    OUTPUTS,
    RIG_CLOSED_LOOP,
    RIG_TREES,
    RIGS,
    SINGLE_ACTUATOR,
    SYSTEM_KEYS,
    read_signal,
    read_solver,
    read_system,
)
from fcsjax.solve.closed_loop import ClosedLoopInputs, RigClosedLoopInputs
from identification.fit import GLOBAL_SEARCH, Experiment, FitParameter
from identification.shooting import MAX_SEGMENTS, check_segments

METHODS = ("lm", "lbfgs", "adam")
MAX_GLOBAL_POINTS = 200  # scan points per parameter in the global step, at most
INTERPOLATIONS = ("cubic", "linear")
MIN_SAMPLES = 10

# model input -> (kind, SI unit)
INPUTS = {
    SINGLE_ACTUATOR: {"current_1": "A", "external_force": "N"},
    ACTIVE_ACTIVE: {"current_1": "A", "current_2": "A", "hinge_moment": "N m"},
    CLOSED_LOOP: {"theta_cmd": "rad", "hinge_moment": "N m"},
    RIG_CLOSED_LOOP: {"theta_cmd": "rad", "external_force": "N"},
}

SIGNAL_KINDS = {"A": "current", "N": "force", "N m": "torque", "rad": "angle"}  # an input's SI unit -> signal kind

_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$")


class ExperimentError(ValueError):
    """An experiment file (or one of its CSV records) that is unreadable or wrong: one line."""


class ExperimentParameterError(ExperimentError, _params.ParameterError):
    """A wrong parameter path or value in an experiment file."""


class ExperimentCsvError(ExperimentError, _io.CsvError):
    """A CSV record that does not follow the bench schema (read_csv's message, naming file and line)."""


@dataclasses.dataclass(frozen=True)
class FitOptions:
    method: str = "lm"
    max_iterations: int = 50
    rtol: float = 1e-9
    shooting_segments: int = 1  # 1: single shooting; more: multiple shooting (identification.shooting)
    coarse_factor: float | None = None  # LM's loosened first iterations (None: identification.fit.COARSE_FACTOR)
    global_search: str = "auto"  # the global step: "auto", "always" or "off" (identification.fit.fit)
    global_points: int | None = None  # scan points per parameter (None: identification.fit.GLOBAL_POINTS)


@dataclasses.dataclass(frozen=True, eq=False)
class Setup:
    """A loaded experiment file.

    ``shared`` are the shared :class:`FitParameter` (SI), ``shared_keys`` their paths as written in
    the file (``actuator.x`` for a tied pair); each experiment's ``local`` fitted parameters are in
    ``experiments[k].local`` and their keys in ``local_keys[k]``. ``defaults`` is the rig's default
    parameter tree; the fitted parameter file is :meth:`with_estimates`.
    """

    experiments: list
    shared: list
    options: FitOptions
    rig: str
    source: str
    shared_keys: list = dataclasses.field(default_factory=list)
    local_keys: list = dataclasses.field(default_factory=list)
    defaults: Any = None
    rigs: tuple = ()  # each experiment's rig kind (``rig`` joins the distinct ones with " + ")

    def names(self) -> list[str]:
        """Display names of all fitted parameters in the fit's order (shared, then each experiment's own
        as ``key@experiment``)."""
        out = list(self.shared_keys)
        for e, keys in zip(self.experiments, self.local_keys):
            out += [f"{k}@{e.name}" for k in keys]
        return out

    def fit(self, *, progress=None, stop=None, state=None, log=None):
        """Fit the file's experiments as its ``[fit]`` table says (:func:`identification.fit.fit`, or
        :func:`identification.shooting.fit_multiple_shooting` with ``shooting_segments`` above 1): what
        ``fcsjax fit`` and each unit of ``fcsjax fit-fleet`` run. ``progress``, ``stop``, ``state`` and
        ``log`` are :func:`identification.fit.fit`'s."""
        from identification.fit import fit
        from identification.shooting import fit_multiple_shooting

        o = self.options
        common = dict(max_iterations=o.max_iterations, rtol=o.rtol, progress=progress, stop=stop, state=state,
                      global_search=o.global_search, global_points=o.global_points, log=log)
        if o.shooting_segments > 1:  # the file's reader has refused any method but lm with shooting segments
            return fit_multiple_shooting(self.experiments, self.shared, o.shooting_segments, **common)
        return fit(self.experiments, self.shared, method=o.method, coarse_factor=o.coarse_factor, **common)

    def fitted(self) -> list:
        """All fitted parameters in the fit's order."""
        return list(self.shared) + [fp for e in self.experiments for fp in e.local]

    def units(self) -> list[str]:
        """SI unit of each fitted parameter, in the fit's order."""
        out = []
        for fp, e in zip(self.fitted(), self._owners()):
            out.append(_params.field_meta(e.params if e is not None else self.defaults, fp.paths[0]).get("unit", "1"))
        return out

    def _owners(self):
        return [None] * len(self.shared) + [e for e in self.experiments for _ in e.local]

    def base_params(self):
        """The rig's defaults with every fixed override that all experiments agree on (e.g. the rig's
        load stiffness); a value the experiments set differently (a test condition) keeps its default."""
        p = self.defaults
        for path, default, _ in _params.leaves_with_meta(self.defaults):
            values = {float(_params.get(e.params, path)) for e in self.experiments}
            if len(values) == 1 and values != {float(default)}:
                p = _params.replace(p, path, values.pop())
        return p

    def with_estimates(self, estimates):
        """:meth:`base_params` with the shared estimates (SI) in it: the fitted parameter file."""
        p = self.base_params()
        for fp, v in zip(self.shared, estimates[: len(self.shared)]):
            for path in fp.paths:
                p = _params.replace(p, path, float(v))
        return p


# --------------------------------------------------------------------------------------------------
# Reading values
# --------------------------------------------------------------------------------------------------


_describe = _toml.describe
_join = _toml.join
_key = _toml.quote


class _Reader(_toml.Reader):
    def __init__(self, source: str):
        super().__init__(source, ExperimentError)


# --------------------------------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------------------------------


def _defaults(rig: str):
    return RigParams() if rig in RIG_TREES else _params.Params()


def _tree_paths(rig: str, path: str) -> tuple:
    """The tree paths a file's parameter path names (``actuator.*`` is both actuators on the plant)."""
    if rig not in RIG_TREES and path.startswith("actuator."):
        return tuple(path.replace("actuator.", f"actuator_{k}.", 1) for k in (1, 2))
    return (path,)


def parameter_unit(rig: str, path: str) -> str:
    """The SI unit of a parameter ``path`` as an experiment file on ``rig`` names it (``actuator.*`` is
    both actuators on the plant); ExperimentParameterError where the rig's tree has no such
    parameter."""
    try:
        return _params.field_meta(_defaults(rig), _tree_paths(rig, path)[0]).get("unit", "1")
    except _params.ParameterError as e:
        raise ExperimentParameterError(str(e).replace(" in actuator_1.", " in actuator.")) from None


def _fit_parameter(r: _Reader, key: str, path: str, raw, rig: str, tree) -> FitParameter:
    paths = _tree_paths(rig, path)
    try:
        metas = [_params.field_meta(tree, p) for p in paths]
    except _params.ParameterError as e:
        msg = str(e)
        if len(paths) > 1:  # name the tied path as written, not actuator_1's
            msg = msg.replace(repr(paths[0]), repr(path)).replace(" in actuator_1.", " in actuator.")
        raise ExperimentParameterError(f"{r.source}: {key}: {msg}") from None
    meta = metas[0]
    unit = meta.get("unit", "1")
    r.table(key, raw, ("initial", "lower", "upper", "tied"), ("initial", "lower", "upper"))
    if "tied" in raw:  # other parameters that take the same value (one fitted value for all of them)
        tied = raw["tied"]
        if not (isinstance(tied, list) and tied and all(isinstance(t, str) for t in tied)):
            raise r.error(_join(key, "tied"), f"expected a list of parameter paths, got {_describe(tied)}")
        for t in tied:
            for tp in _tree_paths(rig, t):
                try:
                    tmeta = _params.field_meta(tree, tp)
                except _params.ParameterError as e:
                    raise ExperimentParameterError(f"{r.source}: {_join(key, 'tied')}: {e}") from None
                if tmeta.get("unit", "1") != unit:
                    raise r.error(_join(key, "tied"), f"{t} is in {tmeta.get('unit', '1')}, {path} in {unit}: "
                                                      "a tied parameter takes the same value in the same unit")
                if tp in paths:
                    raise r.error(_join(key, "tied"), f"{t} is tied twice")
                paths = paths + (tp,)
    v = {k: r.quantity(_join(key, k), raw[k], unit) for k in ("initial", "lower", "upper")}
    if not v["lower"] < v["upper"]:
        raise r.error(key, f"lower {raw['lower']!r} must be below upper {raw['upper']!r}")
    if not v["lower"] < v["initial"] < v["upper"]:
        raise r.error(_join(key, "initial"), f"{raw['initial']!r} is not strictly between lower {raw['lower']!r} "
                                             f"and upper {raw['upper']!r}")
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is not None and v["lower"] < lo:
        raise r.error(_join(key, "lower"), f"{raw['lower']!r} is below the physical bound {lo:g} {unit}")
    if hi is not None and v["upper"] > hi:
        raise r.error(_join(key, "upper"), f"{raw['upper']!r} is above the physical bound {hi:g} {unit}")
    try:
        _params.check_value(path, v["initial"], meta)
    except _params.ParameterError as e:
        raise ExperimentParameterError(f"{r.source}: {_join(key, 'initial')}: {e}") from None
    try:
        return FitParameter(paths[0] if len(paths) == 1 else paths, v["initial"], v["lower"], v["upper"])
    except ValueError as e:  # pragma: no cover - the checks above cover FitParameter's
        raise r.error(key, str(e)) from None


def _fit_parameters(r: _Reader, key: str, raw, rig: str, tree) -> tuple[list, list]:
    if not isinstance(raw, dict):
        raise r.error(key, f"expected a table of parameters by path, got {_describe(raw)}")
    fps, keys = [], []
    for path, spec in raw.items():
        k = f'{key}."{path}"'
        if not isinstance(spec, dict) or not ({"initial", "lower", "upper"} & set(spec)):
            # a dotted key written bare ([parameters.actuator.fluid.bulk_modulus]) nests tables
            raise r.error(k, 'expected a table with initial, lower, upper (quote a dotted path: '
                             '[parameters."actuator.fluid.bulk_modulus"])')
        fps.append(_fit_parameter(r, k, path, spec, rig, tree))
        keys.append(path)
    return fps, keys


def _overrides(r: _Reader, key: str, raw, rig: str):
    """The rig's default tree with an experiment's ``[experiment.parameters]`` overrides."""
    source = f"{r.source}: {key}"
    if not isinstance(raw, dict):
        raise r.error(key, f"expected a table, got {_describe(raw)}")
    if rig not in RIG_TREES:
        try:
            return _parameters.from_dict(raw, _params.Params(), source=source)
        except _params.ParameterError as e:
            raise ExperimentParameterError(str(e)) from None
    return rig_params_from_dict(raw, source=source)


def rig_params_from_dict(table: dict, base: RigParams | None = None, source: str = "parameters") -> RigParams:
    """Single-actuator rig parameters from the parameter TOML form (groups ``actuator`` and ``load``,
    as :func:`fcsjax.files.parameters.dumps` writes a :class:`RigParams`); ExperimentParameterError naming the key."""
    base = RigParams() if base is None else base
    for k, v in table.items():
        if k not in ("actuator", "load"):
            raise ExperimentParameterError(f"{source}: {k}: not a parameter group of the {SINGLE_ACTUATOR} rig "
                                           "(has: actuator, load)")
        if not isinstance(v, dict):
            raise ExperimentParameterError(f"{source}: {k}: expected a table, got {_describe(v)}")
    try:  # the parameter reader (units, bounds, cross-field rules) on the rig's own tree
        return _parameters.from_dict(table, base, source=source)
    except _params.ParameterError as e:
        raise ExperimentParameterError(str(e)) from None


def load_rig_params(path) -> RigParams:
    """Single-actuator rig parameters from a TOML file (e.g. ``fitted_parameters.toml`` of a rig fit)."""
    path = Path(path)
    try:
        table = _toml.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ExperimentParameterError(f"{path}: no such file") from None
    except tomllib.TOMLDecodeError as e:
        raise ExperimentParameterError(f"{path}: malformed TOML: {' '.join(str(e).split())}") from None
    return rig_params_from_dict(table, source=str(path))


# --------------------------------------------------------------------------------------------------
# Records
# --------------------------------------------------------------------------------------------------


def _read_record(r: _Reader, key: str, raw, base_dir: Path):
    name = r.string(key, raw)
    path = Path(name)
    if not path.is_absolute():
        path = base_dir / path
    try:
        ts, cols = _io.read_csv(path)
    except _io.CsvError as e:
        raise ExperimentCsvError(" ".join(str(e).split())) from None
    except FileNotFoundError:
        raise r.error(key, f"no such file {str(path)!r}") from None
    except OSError as e:
        raise r.error(key, f"cannot read {str(path)!r}: {e.strerror or e}") from None
    return path, ts, cols


def _column_si(name: str, unit_in_csv: str) -> str:
    chan = _io.CHANNELS.get(name)
    return chan.si_unit if chan is not None else unit_in_csv


def _experiment(r: _Reader, k: int, raw, base_dir: Path, names: set) -> tuple:
    if not isinstance(raw, dict):
        raise r.error(f"experiment[{k + 1}]", f"expected a table ([[experiment]]), got {_describe(raw)}")
    name = raw.get("name", f"experiment{k + 1}")
    where = f"experiment[{k + 1}]"
    name = r.string(f"{where}.name", name)
    if not _NAME.match(name):
        raise r.error(f"{where}.name", f"{name!r}: use letters, digits, '_', '.' and '-' only")
    if name in names:
        raise r.error(f"{where}.name", f"{name!r} is used by another experiment")
    names.add(name)
    where = f"experiment.{name}"
    r.table(where, raw, ("name", "csv", "rig", "window", "inputs", "interpolation", "fit", "parameters", "local",
                         "solver") + SYSTEM_KEYS,
            ("csv", "rig", "fit"))
    rig = r.string(f"{where}.rig", raw["rig"], RIGS)
    interpolation = r.string(f"{where}.interpolation", raw.get("interpolation", "cubic"), INTERPOLATIONS)

    params = _overrides(r, f"{where}.parameters", raw.get("parameters", {}), rig)
    local, local_keys = _fit_parameters(r, f"{where}.local", raw.get("local", {}), rig, params)

    path, times, cols = _read_record(r, f"{where}.csv", raw["csv"], base_dir)
    csv_units = _io.header_units(path)

    # window
    lo, hi = -math.inf, math.inf
    if "window" in raw:
        w = raw["window"]
        if not isinstance(w, list) or len(w) != 2:
            raise r.error(f"{where}.window", f"expected [start, end] such as ['0 s', '0.3 s'], got {_describe(w)}")
        lo, hi = (r.quantity(f"{where}.window", x, "s") for x in w)
        if not lo < hi:
            raise r.error(f"{where}.window", f"start {w[0]!r} must be before end {w[1]!r}")
    eps = 1e-9 * float(times[-1] - times[0])  # a window edge on a sample includes it despite rounding
    mask = (times >= lo - eps) & (times <= hi + eps)
    n = int(np.count_nonzero(mask))
    if n < MIN_SAMPLES:
        raise r.error(f"{where}.window" if "window" in raw else f"{where}.csv",
                      f"{n} samples of {str(path)!r} in the window, at least {MIN_SAMPLES} needed")
    ts = times[mask]

    # inputs
    allowed = INPUTS[rig]
    raw_inputs = raw.get("inputs", {})
    r.table(f"{where}.inputs", raw_inputs, tuple(allowed))
    signals = {}
    for inp, col in raw_inputs.items():
        key = f"{where}.inputs.{inp}"
        if isinstance(col, dict):  # a signal written out (a step programme, say), as in a scenario file
            signals[inp] = read_signal(r, key, col, SIGNAL_KINDS[allowed[inp]], base_dir)
            continue
        col = r.string(key, col)
        if col not in cols:
            raise r.error(key, f"{str(path)!r} has no column {col!r} (has: {', '.join(cols)})")
        si = allowed[inp]
        have = _column_si(col, csv_units.get(col, "1"))
        if units.dimension(have) != units.dimension(si):
            raise r.error(key, f"column {col!r} is a {units.describe(have)}, input {inp} needs a {units.describe(si)}")
        if interpolation == "cubic":
            signals[inp] = Sampled.spline(times, cols[col])
        else:
            signals[inp] = Sampled(times=jnp.asarray(times), values=jnp.asarray(cols[col]))

    # fitted channels
    fit_raw = r.table(f"{where}.fit", raw["fit"], OUTPUTS[rig])
    if not fit_raw:
        raise r.error(f"{where}.fit", "no fitted channels (e.g. fit = { xp_1 = '0.01 mm' })")
    data, sigma = {}, {}
    for c, s in fit_raw.items():
        key = f"{where}.fit.{c}"
        if c not in cols:
            raise r.error(key, f"{str(path)!r} has no column {c!r} (has: {', '.join(cols)})")
        y = np.asarray(cols[c][mask], dtype=float)
        si = _io.CHANNELS[c].si_unit
        try:
            value, relative = units.toml_spread(s, si, _io.CHANNELS[c].unit)
        except units.UnitError as e:
            raise r.error(key, str(e)) from None
        if relative:
            value *= float(np.ptp(y))
            if not value > 0:
                raise r.error(key, f"sigma {s!r} of the channel's peak-to-peak ({float(np.ptp(y)):g} {si}) is "
                                   f"{value:g} {si}: must be positive")
        elif not value > 0:
            raise r.error(key, f"sigma {s!r}: must be positive")
        data[c] = jnp.asarray(y)
        sigma[c] = value

    system = read_system(r, where, raw, rig, params)
    if rig == SINGLE_ACTUATOR:
        inputs = RigInputs(current=signals.get("current_1", Constant(0.0)),
                           force=signals.get("external_force", Constant(0.0)))
    elif rig in (CLOSED_LOOP, RIG_CLOSED_LOOP):
        period = 1.0 / system.sample_rate
        steps = np.diff(ts)
        if ts.size > 1 and np.max(np.abs(steps - period)) > 1e-6 * period:
            raise r.error(f"{where}.csv", f"{str(path)!r}: a closed-loop record is compared at the loop's samples, "
                                          f"so its time axis must step by {period * 1e3:g} ms (it steps by "
                                          f"{np.min(steps) * 1e3:g} to {np.max(steps) * 1e3:g} ms)")
        if rig == CLOSED_LOOP:
            inputs = ClosedLoopInputs(theta_cmd=signals.get("theta_cmd", Constant(0.0)),
                                      hinge_moment=signals.get("hinge_moment", Constant(0.0)))
        else:
            inputs = RigClosedLoopInputs(theta_cmd=signals.get("theta_cmd", Constant(0.0)),
                                         force=signals.get("external_force", Constant(0.0)))
    else:
        inputs = PlantInputs(current=(signals.get("current_1", Constant(0.0)), signals.get("current_2", Constant(0.0))),
                             hinge_moment=signals.get("hinge_moment", Constant(0.0)))
    # its own tolerances and step limits (the fit always differentiates in forward mode)
    config = read_solver(r, f"{where}.solver", raw["solver"], SOLVER_KEYS, adjoint="forward") if "solver" in raw else None
    e = Experiment(system=system, params=params, inputs=inputs, ts=jnp.asarray(ts), data=data, sigma=sigma, name=name,
                   local=tuple(local), config=config)
    return e, rig, local_keys


SOLVER_KEYS = ("rtol", "atol", "max_steps", "max_steps_per_sample", "dtmax")  # an experiment's [experiment.solver]


def _family(rig: str) -> str:
    """The parameter tree a rig kind is fitted in: the single actuator's (open or closed loop) or the plant's."""
    return "single actuator" if rig in RIG_TREES else "active-active plant"


def _refuse_duplicates(r: _Reader, shared, shared_keys, experiments, local_keys) -> None:
    """A tree path fitted twice (the same path shared and local, or ``actuator.x`` with ``actuator_1.x``)
    is refused, naming both keys."""
    owner = {}
    for fp, key in zip(shared, shared_keys):
        for path in fp.paths:
            if path in owner:
                raise r.error(f'parameters."{key}"', f"fits {path} a second time (parameters.\"{owner[path]}\" "
                                                     "fits it already): fit each parameter once")
            owner[path] = key
    for e, keys in zip(experiments, local_keys):
        mine = {}
        for fp, key in zip(e.local, keys):
            for path in fp.paths:
                where = f'experiment.{e.name}.local."{key}"'
                if path in owner:
                    raise r.error(where, f"fits {path}, which parameters.\"{owner[path]}\" fits for every "
                                         "experiment: fit it shared or per experiment, not both")
                if path in mine:
                    raise r.error(where, f"fits {path} a second time (experiment.{e.name}.local.\"{mine[path]}\" "
                                         "fits it already)")
                mine[path] = key


def _options(r: _Reader, raw, experiments=None) -> FitOptions:
    """The ``[fit]`` table; ``shooting_segments`` is checked against the ``experiments`` when given
    (open loop, enough samples in each segment)."""
    r.table("fit", raw, ("method", "max_iterations", "rtol", "shooting_segments", "coarse_factor", "global_search",
                         "global_points"))
    kw = {}
    if "method" in raw:
        kw["method"] = r.string("fit.method", raw["method"], METHODS)
    if "max_iterations" in raw:
        kw["max_iterations"] = r.positive_integer("fit.max_iterations", raw["max_iterations"])
    if "rtol" in raw:
        kw["rtol"] = r.fraction("fit.rtol", raw["rtol"])
    if "coarse_factor" in raw:
        k = r.number("fit.coarse_factor", raw["coarse_factor"])
        if k < 1:
            raise r.error("fit.coarse_factor", f"{k!r} must be at least 1 (1: no loosened iterations)")
        kw["coarse_factor"] = float(k)
    if "global_search" in raw:
        kw["global_search"] = r.string("fit.global_search", raw["global_search"], GLOBAL_SEARCH)
        if kw["global_search"] != "off" and kw.get("method", FitOptions.method) != "lm":
            raise r.error("fit.global_search", f"the global step refines by Levenberg-Marquardt (fit.method = "
                                               f"\"lm\"), not {kw['method']!r}: give \"off\" with it")
    if "global_points" in raw:
        n = r.positive_integer("fit.global_points", raw["global_points"])
        if not 2 <= n <= MAX_GLOBAL_POINTS:
            raise r.error("fit.global_points", f"{n} points: give 2 to {MAX_GLOBAL_POINTS} per parameter")
        kw["global_points"] = n
    if "shooting_segments" in raw:
        key, n = "fit.shooting_segments", r.positive_integer("fit.shooting_segments", raw["shooting_segments"])
        if n > MAX_SEGMENTS:
            raise r.error(key, f"{n} segments: at most {MAX_SEGMENTS}")
        if n > 1 and kw.get("method", FitOptions.method) != "lm":
            raise r.error(key, f"multiple shooting fits by Levenberg-Marquardt only (fit.method = \"lm\"), "
                               f"not {kw['method']!r}")
        if experiments is not None:
            try:
                check_segments(experiments, n)
            except ValueError as e:
                raise r.error(key, str(e)) from None
        kw["shooting_segments"] = n
    return FitOptions(**kw)


def from_table(table: dict, source: str = "<experiments>", base_dir: str | Path = ".") -> Setup:
    """A :class:`Setup` from a dict as read from TOML; CSV paths are relative to ``base_dir``."""
    r = _Reader(source)
    r.table("", table, ("fit", "parameters", "experiment"))
    _options(r, table.get("fit", {}))  # its errors first; shooting_segments is checked on the experiments below
    raw_exps = table.get("experiment")
    if raw_exps is None or (isinstance(raw_exps, list) and not raw_exps):
        raise r.error("experiment", "no experiments (add an [[experiment]] table)")
    if not isinstance(raw_exps, list):
        raise r.error("experiment", "expected [[experiment]] tables (an array of tables), got a single table")
    # The shared parameters' paths are read in the experiments' parameter tree: one actuator on its
    # rig (open and closed loop records may be mixed) or the active-active plant (open and closed loop).
    experiments, local_keys, names, rigs = [], [], set(), []
    for k, raw in enumerate(raw_exps):
        e, e_rig, keys = _experiment(r, k, raw, Path(base_dir), names)
        if rigs and _family(e_rig) != _family(rigs[0]):
            raise r.error(f"experiment.{e.name}.rig", f"{e_rig!r} differs from the first experiment's {rigs[0]!r} in "
                                                      f"its parameters (the {_family(e_rig)}'s, not the "
                                                      f"{_family(rigs[0])}'s): one file fits one of them")
        rigs.append(e_rig)
        experiments.append(e)
        local_keys.append(keys)
    options = _options(r, table.get("fit", {}), experiments)
    rig = " + ".join(dict.fromkeys(rigs))
    defaults = _defaults(rigs[0])
    shared, shared_keys = _fit_parameters(r, "parameters", table.get("parameters", {}), rigs[0], defaults)
    if not shared and not any(e.local for e in experiments):
        raise r.error("parameters", "nothing to fit: no [parameters.\"path\"] nor [experiment.local.\"path\"] tables")
    _refuse_duplicates(r, shared, shared_keys, experiments, local_keys)
    return Setup(experiments=experiments, shared=shared, options=options, rig=rig, source=source,
                 shared_keys=shared_keys, local_keys=local_keys, defaults=defaults, rigs=tuple(rigs))


def loads(text: str, source: str = "<experiments>", base_dir: str | Path = ".") -> Setup:
    """A :class:`Setup` from TOML text."""
    try:
        table = _toml.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ExperimentError(f"{source}: malformed TOML: {' '.join(str(e).split())}") from None
    return from_table(table, source, base_dir)


def load_experiments(path) -> Setup:
    """A :class:`Setup` from an experiment file; ExperimentError (one line) if anything is wrong."""
    path = Path(path)
    text = _toml.read_text(path, ExperimentError, "an experiment file")
    return loads(text, str(path), path.parent)
