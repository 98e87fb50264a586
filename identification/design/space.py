"""The design-space file: its tables read and checked (:func:`load_space`), the tones' and steps' grids."""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path

import numpy as np

from fcsjax import scenario as _scenario
from fcsjax.files import toml as _toml
from fcsjax.physics import params as _params
from fcsjax.physics.system import RigInputs

CRITERIA = ("D", "A", "E", "MV")
INPUT_TYPES = ("multisine", "steps", "both")
DEFAULT_STEPS = 16
MAX_STEPS = 200
SHARPNESS = 50.0  # of the smooth maximum the MV criterion is optimised with (within log(p) / 50 of the maximum)
MAX_TONES = 200
DEFAULT_TONES = 32
PEAK_POINTS = 16  # points per sample interval at which the current's peak is found
PENALTY = 1e3  # weight of a limit's squared relative excess in the objective
PRESSURE_CHANNELS = ("p_a_1", "p_b_1")


class DesignStopped(Exception):
    """Raised by :func:`design_test` once its ``stop`` is set, between stages (Ctrl-C)."""


class DesignError(ValueError):
    """A bad design-space file or design request (one line, naming the file and key)."""


# --------------------------------------------------------------------------------------------------
# The design space
# --------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Limits:
    """The bench's limits, SI; None where the file sets none. ``stroke``: the largest ``|xp_1|``;
    ``pressure``: the range of both chamber pressures."""

    current: float
    stroke: float | None = None
    pressure_min: float | None = None
    pressure_max: float | None = None


@dataclasses.dataclass(frozen=True, eq=False)
class Space:
    """A loaded design space: the bench (a :class:`fcsjax.scenario.Scenario`, whose input is the
    baseline test), the parameters to identify, the sensors, the input family and the limits."""

    source: str
    scenario: _scenario.Scenario
    paths: tuple  # parameter paths in the rig's tree
    nominal: np.ndarray  # SI
    units: tuple  # SI unit of each
    noise: dict  # sensed channel -> (sigma, relative to the baseline record's peak-to-peak)
    frequencies: np.ndarray  # Hz, the tones the design may use (none for a step sequence alone)
    start: float  # s, the designed input's onset
    limits: Limits
    step_times: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))  # s, the levels' onsets
    criterion: str = "D"
    starts: int = 8
    seed: int = 0
    refine_tones: int = 8
    refine_iterations: int = 8
    input_type: str = "multisine"  # the family: "multisine", "steps" or "both"
    relative_to: str = "nominal"  # the criterion's parameter scaling: "nominal" values or the "baseline" test's errors
    raw: dict = dataclasses.field(default_factory=dict)  # the scenario's tables as read (for scenario.toml)

    @property
    def channels(self) -> tuple:
        return tuple(sorted(self.noise))

    def params(self):
        return self.scenario.params

    def inputs(self, signal):
        """The rig's inputs with ``signal`` as the valve current (the baseline's other inputs kept)."""
        base = self.scenario.inputs
        return RigInputs(current=signal, force=base.force, failures=base.failures)


_DESIGN_KEYS = ("identify", "criterion", "relative_to", "starts", "seed", "input", "limits", "refine_tones",
                "refine_iterations")
RELATIVE_TO = ("nominal", "baseline")
_INPUT_KEYS = ("type", "f0", "f1", "tones", "spacing", "start", "steps")
_LIMIT_KEYS = ("current", "stroke", "pressure_min", "pressure_max")


def load_space(path: str | Path) -> Space:
    """A design space from a TOML file: a single-actuator scenario (its input is the baseline test,
    its ``[noise]`` the sensors) and a ``[design]`` table. DesignError, one line, if it is wrong."""
    path = Path(path)
    text = _toml.read_text(path, DesignError, "a design-space file")
    try:
        table = _toml.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise DesignError(f"{path}: malformed TOML: {' '.join(str(e).split())}") from None
    return space_from_table(table, str(path), path.parent)


def space_from_table(table: dict, source: str = "<design space>", base_dir=None) -> Space:
    r = _toml.Reader(source, DesignError)
    if not isinstance(table.get("design"), dict):
        raise r.error("design", "missing (a [design] table: identify, input, limits)" if "design" not in table
                      else f"expected a table, got {_toml.describe(table['design'])}")
    raw = {k: v for k, v in table.items() if k != "design"}
    sim = raw.get("simulation", {})
    if isinstance(sim, dict) and sim.get("rig", _scenario.ACTIVE_ACTIVE) != _scenario.SINGLE_ACTUATOR:
        rig = sim.get("rig", _scenario.ACTIVE_ACTIVE)
        raise r.error("simulation.rig", f"{rig!r}: design-test designs open-loop tests of the single-actuator "
                                        f"rig (rig = \"{_scenario.SINGLE_ACTUATOR}\")")
    try:
        sc = _scenario.from_table(raw, source, base_dir)
    except _scenario.ScenarioError as e:
        raise DesignError(str(e)) from None
    d = r.table("design", table["design"], _DESIGN_KEYS, ("identify", "limits"))

    # the parameters to identify, each with its nominal value (default: the scenario's)
    ident = d["identify"]
    if not isinstance(ident, dict) or not ident:
        raise r.error("design.identify", "expected a table of parameter paths and nominal values, e.g. "
                                         '"actuator.fluid.bulk_modulus" = "1.2 GPa"')
    params, paths, nominal, unit_list = sc.params, [], [], []
    for p, v in ident.items():
        key = f'design.identify."{p}"'
        try:
            meta = _params.field_meta(params, p)
        except _params.ParameterError as e:
            raise r.error(key, str(e)) from None
        unit = meta.get("unit", "1")
        value = float(_params.get(params, p)) if v == "nominal" else r.quantity(key, v, unit)
        try:
            _params.check_value(p, value, meta)
        except _params.ParameterError as e:
            raise r.error(key, str(e)) from None
        if not value > 0:
            raise r.error(key, f"{v!r}: a parameter to identify needs a positive nominal value (its errors are "
                               "relative to it)")
        params = _params.replace(params, p, value)
        paths.append(p)
        nominal.append(value)
        unit_list.append(unit)
    sc = dataclasses.replace(sc, params=params)

    # the sensors: the scenario's [noise] channels
    noise = dict(sc.noise.channels)
    if not noise:
        raise r.error("noise", "no sensors: name each sensed channel's noise in [noise], e.g. xp_1 = \"1 %\" "
                               "(of the baseline record's peak-to-peak) or p_a_1 = \"0.1 bar\"")
    for c, (s, _) in noise.items():
        if not s > 0:
            raise r.error(f"noise.{c}", "a sensor's noise must be positive (the information is infinite at zero)")

    # the input family
    inp = r.table("design.input", d.get("input", {}), _INPUT_KEYS)
    family = r.string("design.input.type", inp.get("type", "multisine"), INPUT_TYPES)
    if family == "multisine" and "steps" in inp:
        raise r.error("design.input.steps", 'a multisine has no steps (type = "steps" or "both" for a step sequence)')
    f0 = r.quantity("design.input.f0", inp.get("f0", "1 Hz"), "Hz")
    dt = float(sc.ts[1] - sc.ts[0])
    f1 = r.quantity("design.input.f1", inp["f1"], "Hz") if "f1" in inp else 0.4 / dt
    tones = r.positive_integer("design.input.tones", inp.get("tones", DEFAULT_TONES))
    if tones > MAX_TONES:
        raise r.error("design.input.tones", f"{tones}: at most {MAX_TONES}")
    if not 0 < f0 < f1:
        raise r.error("design.input", f"need 0 < f0 < f1, got f0 = {f0:g} Hz, f1 = {f1:g} Hz")
    if f1 > 0.5 / dt:
        raise r.error("design.input.f1", f"{f1:g} Hz is above the record's Nyquist frequency {0.5 / dt:g} Hz")
    spacing = r.string("design.input.spacing", inp.get("spacing", "log"), ("log", "linear"))
    start = r.quantity("design.input.start", inp.get("start", "0 s"), "s")
    if not sc.ts[0] <= start < sc.ts[-1]:
        raise r.error("design.input.start", f"{start:g} s is outside the record (0 to {sc.ts[-1]:g} s)")
    freqs = tone_grid(f0, f1, tones, spacing, float(sc.ts[-1]) - start) if family != "steps" else np.zeros(0)
    step_times = np.zeros(0)
    if family != "multisine":
        steps = r.positive_integer("design.input.steps", inp.get("steps", DEFAULT_STEPS))
        step_times = step_grid(start, float(sc.ts[-1]), steps, dt)
        if steps > MAX_STEPS or step_times.size < steps:
            raise r.error("design.input.steps", f"{steps}: at most {min(MAX_STEPS, step_times.size)} levels fit the "
                                                f"record after the start, one sample interval apart or more")
    if family != "steps" and freqs.size == 0:
        raise r.error("design.input", f"no whole number of periods in the {float(sc.ts[-1]) - start:g} s after the "
                                      f"start lies between f0 = {f0:g} Hz and f1 = {f1:g} Hz")

    # the limits
    lim = r.table("design.limits", d["limits"], _LIMIT_KEYS, ("current",))
    current = r.quantity("design.limits.current", lim["current"], "A", "mA")
    values = {}
    for k, unit, ex in (("stroke", "m", "mm"), ("pressure_min", "Pa", "bar"), ("pressure_max", "Pa", "bar")):
        if k in lim:
            values[k] = r.quantity(f"design.limits.{k}", lim[k], unit, ex)
    for k in ("current", "stroke"):
        v = current if k == "current" else values.get(k)
        if v is not None and not v > 0:
            raise r.error(f"design.limits.{k}", f"{lim[k]!r}: must be positive")
    if "pressure_min" in values and "pressure_max" in values and not values["pressure_min"] < values["pressure_max"]:
        raise r.error("design.limits", "pressure_min must be below pressure_max")
    supply = float(sc.params.actuator.supply.pressure)
    if values.get("pressure_min", -math.inf) >= supply:
        raise r.error("design.limits.pressure_min", f"{lim['pressure_min']!r} is not below the supply's "
                                                    f"{supply / 1e6:.4g} MPa: no chamber can stay above it")
    if values.get("pressure_max", math.inf) <= 0:
        raise r.error("design.limits.pressure_max", f"{lim['pressure_max']!r}: must be above zero (gauge)")
    limits = Limits(current=current, **values)

    criterion_name = r.string("design.criterion", d.get("criterion", "D"), CRITERIA)
    relative_to = r.string("design.relative_to", d.get("relative_to", "nominal"), RELATIVE_TO)
    starts = r.positive_integer("design.starts", d.get("starts", 8))
    seed = d.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise r.error("design.seed", f"expected a non-negative integer, got {_toml.describe(seed)}")
    refine_tones = r.positive_integer("design.refine_tones", d.get("refine_tones", 8))
    refine_iterations = d.get("refine_iterations", 8)
    if isinstance(refine_iterations, bool) or not isinstance(refine_iterations, int) or refine_iterations < 0:
        raise r.error("design.refine_iterations", f"expected a non-negative integer, got "
                                                  f"{_toml.describe(refine_iterations)}")
    return Space(source=source, scenario=sc, paths=tuple(paths), nominal=np.asarray(nominal), units=tuple(unit_list),
                 noise=noise, frequencies=freqs, start=start, limits=limits, step_times=step_times, input_type=family,
                 criterion=criterion_name, starts=starts,
                 seed=seed, refine_tones=min(refine_tones, freqs.size), refine_iterations=refine_iterations,
                 relative_to=relative_to, raw=raw)


def step_grid(start: float, end: float, steps: int, dt: float) -> np.ndarray:
    """``steps`` onsets spread evenly from ``start`` over the record to ``end``, each on a sample instant
    (so that a level holds over whole samples; duplicates dropped)."""
    times = start + (end - start) * np.arange(steps) / steps
    return np.unique(np.rint(times / dt)) * dt


def tone_grid(f0: float, f1: float, tones: int, spacing: str, length: float) -> np.ndarray:
    """``tones`` frequencies from ``f0`` to ``f1`` (``log`` or ``linear`` spacing), each moved to the
    nearest whole number of periods in ``length`` (so that the tones are orthogonal over the record;
    duplicates dropped)."""
    freqs = np.geomspace(f0, f1, tones) if spacing == "log" else np.linspace(f0, f1, tones)
    df = 1.0 / length
    lo, hi = math.ceil(f0 / df - 1e-9), math.floor(f1 / df + 1e-9)
    if lo > hi:  # no whole period in the band (np.clip would put every tone at hi, below f0)
        return np.zeros(0)
    k = np.unique(np.clip(np.rint(freqs / df), lo, hi))
    return k[k >= 1] * df
