"""The tolerance file of the Monte Carlo: what scatters, how, and the scenarios run on each sample.

The file's form is in ``docs/montecarlo.md`` and :data:`DEFAULT_TOLERANCES_TOML` (``fcsjax montecarlo
--print-default`` prints it). :func:`load_tolerances` and :func:`loads` read it into a :class:`Spec`;
every error is one :class:`ToleranceError` line naming the file and the key.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from fcsjax.analysis import fatigue
from fcsjax.files import parameters, toml as toml_files
from fcsjax.physics import params as params_tree

DEFAULT_SOURCE = "<default tolerances>"
DISTRIBUTIONS = ("normal", "uniform", "truncnormal", "lognormal")
METHODS = ("random", "lhs", "sobol")
SCENARIOS = ("step", "sine", "sweep")
MAX_SWEEP_POINTS = 1000  # frequencies of a sweep scenario, at most
T_STEP = 0.1  # s, as fcsjax.paper.T_STEP
DEFAULT_TOLERANCES_TOML = """\
# fcsjax montecarlo: the built-in tolerance set, typical manufacturing and rigging spreads of two
# production actuators. 'actuator.*' draws each actuator independently; truncnormal at 3 sigma means
# the acceptance-test limit is 3 sigma (a unit outside it is rejected at the test).
[sampling]
method = "lhs"
seed = 20261213

# LVDT null: +-0.1 mm rigging/null limit of the position sensor (acceptance test), 3 sigma.
[[tolerance]]
path = "actuator.lvdt.offset"
distribution = "truncnormal"
sigma = "0.033 mm"
truncate = 3

# LVDT scale factor: +-0.5 % per unit (sensor data sheets, calibration limit), 3 sigma.
[[tolerance]]
path = "actuator.lvdt.gain_error"
distribution = "truncnormal"
sigma = "0.167 %"
truncate = 3

# Servovalve null bias: +-0.1 mA = +-1 % of rated current after null adjustment (valve ATP), 3 sigma.
[[tolerance]]
path = "actuator.ehsv.null_bias"
distribution = "truncnormal"
sigma = "0.033 mA"
truncate = 3

# Servovalve flow gain (metering area gradient): +-10 % of nominal rated flow (valve spec), 3 sigma.
[[tolerance]]
path = "actuator.ehsv.area_gradient"
distribution = "truncnormal"
mode = "percent"
sigma = "3.3 %"
truncate = 3

# Piston seal leakage: anywhere from half to 1.5x nominal (new seals vs the acceptance limit).
[[tolerance]]
path = "actuator.cylinder.internal_leak_area"
distribution = "uniform"
mode = "percent"
half_width = "50 %"

# Effective bulk modulus: 10 % (entrained air, hose compliance and temperature of each system). Not a
# part's tolerance that a drawing can tighten: fcsjax allocate holds it.
[[tolerance]]
path = "actuator.fluid.bulk_modulus"
distribution = "truncnormal"
mode = "percent"
sigma = "10 %"
truncate = 3
allocate = false

# Lug and backup-structure stiffness: 5 % (machining, bearing fit, structure), 3 sigma.
[[tolerance]]
path = "actuator.attachment.lug_stiffness"
distribution = "truncnormal"
mode = "percent"
sigma = "5 %"
truncate = 3

# Rod-end rigging: +-0.1 mm, what is left after rigging each actuator to the surface's rigging pin, uniform.
[[tolerance]]
path = "actuator.attachment.rigging_offset"
distribution = "uniform"
half_width = "0.1 mm"

# The two hydraulic systems share fluid spec and ambient temperature: bulk moduli partly correlated.
[[correlation]]
between = ["actuator_1.fluid.bulk_modulus", "actuator_2.fluid.bulk_modulus"]
coefficient = 0.5

# S-N curve of the lug (load range): 1e6 cycles at a 40 kN range, slope 5, no damage below 4 kN.
[fatigue]
reference_range = "40 kN"
reference_cycles = 1e6
exponent = 5
endurance_range = "4 kN"
occurrences = 1e5
"""

_SCENARIO_DEFAULTS = {
    "step": dict(angle=("15 deg", "rad"), load=(0.0, "1"), duration=("1.5 s", "s")),
    "sine": dict(amplitude=("0.5 deg", "rad"), frequency=("5 Hz", "Hz"), duration=("1 s", "s")),
    "sweep": dict(amplitude=("0.05 deg", "rad"), f_min=("0.1 Hz", "Hz"), f_max=("100 Hz", "Hz"), count=(8, "1"),
                  duration=("2 s", "s")),
}


class ToleranceError(ValueError):
    """A tolerance file that is unreadable or wrong: one line naming the file and the key."""


class MonteCarloError(ValueError):
    """A Monte Carlo run that cannot go on (a foreign chunk folder, a bad sample count)."""


# --------------------------------------------------------------------------------------------------
# The tolerance file
# --------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Variable:
    """One sampled variable: ``name`` (a parameter path, or ``actuator.x`` for a common draw), the paths it
    sets, its distribution and spread (SI, or a fraction of the nominal where ``relative``)."""

    name: str
    targets: tuple[str, ...]
    distribution: str
    spread: float
    relative: bool
    truncate: float | None
    nominal: float
    unit: str

    def standard(self, u):
        """Standard scores at uniform scores ``u``: normal (of the log for lognormal), truncated normal, or
        uniform on [-1, 1]."""
        from scipy import stats

        u = np.asarray(u, dtype=float)
        if self.distribution in ("normal", "lognormal"):
            return stats.norm.ppf(u)
        if self.distribution == "truncnormal":
            return stats.truncnorm.ppf(u, -self.truncate, self.truncate)
        return 2.0 * u - 1.0

    def _scale(self) -> float:
        return self.spread * (abs(self.nominal) if self.relative else 1.0)

    def values(self, u) -> np.ndarray:
        """SI values at uniform scores ``u`` (the inverse CDF of the distribution). A lognormal variable's
        nominal is its median and its spread the standard deviation of its log."""
        return self.scaled(self.standard(u), 1.0)

    def scaled(self, z, ratio):
        """Values at standard scores ``z`` with the spread multiplied by ``ratio`` (the reparameterised
        draw of tolerance allocation: ``ratio = 1`` gives :meth:`values`)."""
        if self.distribution == "lognormal":
            return self.nominal * np.exp(ratio * self.spread * np.asarray(z, dtype=float))
        return self.nominal + ratio * self._scale() * np.asarray(z, dtype=float)

    def d_scaled(self, z, ratio):
        """d :meth:`scaled` / d ``ratio``."""
        z = np.asarray(z, dtype=float)
        if self.distribution == "lognormal":
            return self.scaled(z, ratio) * self.spread * z
        return self._scale() * z

    def score_bound(self) -> float | None:
        """The largest standard score the distribution draws (None where unbounded)."""
        return {"uniform": 1.0, "truncnormal": self.truncate}.get(self.distribution)

    @property
    def sd(self) -> float:
        """Standard deviation (SI) of the variable: the width its gradient is scaled by."""
        from scipy import stats

        if self.distribution == "lognormal":
            s2 = self.spread**2
            return abs(self.nominal) * math.exp(0.5 * s2) * math.sqrt(math.expm1(s2))
        if self.distribution == "normal":
            k = 1.0
        elif self.distribution == "truncnormal":
            k = float(stats.truncnorm.std(-self.truncate, self.truncate))
        else:
            k = 1.0 / math.sqrt(3.0)
        return self._scale() * k


@dataclasses.dataclass(frozen=True)
class Tolerance:
    """One ``[[tolerance]]`` entry as :func:`fcsjax.montecarlo.allocation.allocate` sees it: the
    variables it draws (indices into ``Spec.variables``: one per actuator, or one common draw), its
    width as read (``key`` sigma or half_width, in the unit it was written in), and its cost model:
    holding it at width ``w`` costs ``cost_fixed + cost * width / w`` (``cost`` is the cost at the file's
    width, 1 where not given); ``ratio_min`` and ``ratio_max`` are the file's ``width_min`` and
    ``width_max`` (default 0.1x and 2x) as ratios of its width; ``allocate = false`` holds it there."""

    path: str
    variables: tuple[int, ...]
    key: str
    width: float  # as written, in `unit_written`
    unit_written: str
    cost: float
    cost_fixed: float
    ratio_min: float
    ratio_max: float
    allocate: bool


@dataclasses.dataclass(frozen=True)
class Scenario:
    name: str
    duration: float
    angle: float = 0.0  # rad (step)
    load: float = 0.0  # fraction of the design hinge moment (step)
    amplitude: float = 0.0  # rad (sine, sweep)
    frequencies: tuple[float, ...] = ()  # Hz (sine: one; sweep: count)


@dataclasses.dataclass(frozen=True)
class Spec:
    """A read tolerance file."""

    source: str
    variables: tuple[Variable, ...]
    correlation: np.ndarray
    method: str
    seed: int
    scenarios: dict
    curve: fatigue.SNCurve | None
    occurrences: float
    nominal: Any  # fcsjax.params.Params
    tolerances: tuple[Tolerance, ...] = ()
    document: dict = dataclasses.field(default_factory=dict)  # the file's tables as read (for allocated.toml)
    base_dir: Path | None = None

    @property
    def names(self) -> list[str]:
        return [v.name for v in self.variables]

    def scenario(self, name: str) -> Scenario:
        if name not in self.scenarios:
            raise ToleranceError(f"unknown scenario {name!r} (choose from {', '.join(SCENARIOS)})")
        return self.scenarios[name]

    def nominal_values(self) -> np.ndarray:
        return np.array([v.nominal for v in self.variables], dtype=float)


class _Reader(toml_files.Reader):
    def __init__(self, source: str):
        super().__init__(source, ToleranceError)

    def section(self, doc: dict, key: str, allowed) -> dict:
        """The table ``doc[key]`` (empty where absent), with only ``allowed`` keys."""
        return self.table(key, doc.get(key, {}), allowed)

    def value(self, table: dict, key: str, where: str, si_unit: str, default=toml_files.MISSING) -> float:
        return self.quantity(f"{where}.{key}", self.get(table, key, where, default), si_unit)

    def count(self, table: dict, key: str, where: str, default=toml_files.MISSING, **kw):
        return self.number(f"{where}.{key}", self.get(table, key, where, default), **kw)


def _ratio(r: _Reader, e: dict, key: str, where: str, width_si: float, si_unit: str, default: float) -> float:
    """``width_min`` / ``width_max`` of a tolerance, in the spread's own unit, as a ratio of its width."""
    if key not in e:
        return default
    v = r.value(e, key, where, si_unit)
    if not (v > 0 and width_si > 0):
        r.fail(f"{where}.{key}", "must be positive, as must the width itself")
    return v / width_si


def _cost_model(r: _Reader, e: dict, where: str, key: str, spread: float, si_unit: str):
    """The allocation keys of one tolerance: (cost, cost_fixed, ratio_min, ratio_max, allocate)."""
    allocate = e.get("allocate", True)
    if not isinstance(allocate, bool):
        r.fail(f"{where}.allocate", f"expected true or false, got {toml_files.describe(allocate)}")
    cost = float(r.count(e, "cost", where, 1.0))
    fixed = float(r.count(e, "cost_fixed", where, 0.0))
    if not (math.isfinite(cost) and cost > 0):
        r.fail(f"{where}.cost", f"{cost!r}: the cost of holding the file's width must be positive")
    if not (math.isfinite(fixed) and fixed >= 0):
        r.fail(f"{where}.cost_fixed", f"{fixed!r}: must be >= 0")
    lo = _ratio(r, e, "width_min", where, spread, si_unit, 0.1)
    hi = _ratio(r, e, "width_max", where, spread, si_unit, 2.0)
    if not lo <= 1.0 <= hi:
        r.fail(f"{where}.width_min", f"the range [{lo:g}, {hi:g}] x the file's width must hold the file's width "
                                     f"({key} as given)")
    return cost, fixed, lo, hi, allocate


def _written(raw) -> tuple[float, str]:
    """A spread as written: ``"0.1 mm"`` -> ``(0.1, "mm")``, a bare number -> ``(x, "")``."""
    if isinstance(raw, str):
        from fcsjax.physics import units

        return units.parse_quantity(raw)
    return float(raw), ""


def _variables(r: _Reader, entries, nominal, tolerances: list | None = None) -> list[Variable]:
    if not isinstance(entries, list) or not all(isinstance(e, dict) for e in entries):
        r.fail("tolerance", "expected an array of tables ([[tolerance]])")
    out: list[Variable] = []
    seen: dict[str, str] = {}
    for k, e in enumerate(entries):
        where = f"tolerance[{k}]"
        r.table(where, e, ("path", "distribution", "sigma", "half_width", "truncate", "mode", "common", "cost",
                           "cost_fixed", "width_min", "width_max", "allocate"))
        path = e.get("path")
        if not isinstance(path, str) or not path:
            r.fail(f"{where}.path", "missing (a parameter path such as 'actuator.lvdt.offset')")
        where = f"tolerance[{k}] ({path})"
        common = e.get("common", False)
        if not isinstance(common, bool):
            r.fail(f"{where}.common", f"expected true or false, got {toml_files.describe(common)}")
        both = path.startswith("actuator.")
        if common and not both:
            r.fail(f"{where}.common", "only for 'actuator.*' paths (one draw applied to both actuators)")
        targets = [path.replace("actuator.", f"actuator_{i}.", 1) for i in (1, 2)] if both else [path]
        metas = []
        for t in targets:
            try:
                metas.append(params_tree.field_meta(nominal, t))
            except params_tree.ParameterError as e2:
                r.fail(f"{where}.path", str(e2))
        dist = e.get("distribution")
        if dist not in DISTRIBUTIONS:
            r.fail(f"{where}.distribution", f"{dist!r}: choose from {', '.join(DISTRIBUTIONS)}")
        mode = e.get("mode", "absolute")
        if mode not in ("absolute", "percent"):
            r.fail(f"{where}.mode", f"{mode!r}: choose 'absolute' or 'percent'")
        relative = mode == "percent"
        key = "half_width" if dist == "uniform" else "sigma"
        other = "sigma" if dist == "uniform" else "half_width"
        if other in e:
            r.fail(f"{where}.{other}", f"not used by a {dist} distribution (give {key})")
        unit = metas[0].get("unit", "1")
        if dist == "lognormal" and "mode" in e:
            r.fail(f"{where}.mode", "not used by a lognormal distribution (its sigma is that of the log: "
                                    "a number or a percentage such as '3 %')")
        spread = r.value(e, key, where, "1" if relative or dist == "lognormal" else unit)
        if spread < 0:
            r.fail(f"{where}.{key}", "must be >= 0")
        truncate = None
        if dist == "truncnormal":
            truncate = float(r.count(e, "truncate", where, positive=True))
        elif "truncate" in e:
            r.fail(f"{where}.truncate", f"only for a truncnormal distribution, not {dist}")
        si = "1" if relative or dist == "lognormal" else unit
        model = _cost_model(r, e, where, key, spread, si)
        groups = [targets] if common else [[t] for t in targets]
        first = len(out)
        for group in groups:
            name = path if common else group[0]
            value = float(params_tree.get(nominal, group[0]))
            if dist == "lognormal" and not value > 0:
                r.fail(f"{where}.distribution", f"lognormal needs a positive nominal ({group[0]} = {value:g})")
            if relative and value == 0.0 and spread > 0:
                r.fail(f"{where}.mode", f"percent of a zero nominal ({group[0]} = 0): give an absolute spread")
            for t in group:
                if t in seen:
                    r.fail(f"{where}.path", f"{t} already has a tolerance ({seen[t]})")
                seen[t] = f"tolerance[{k}]"
            out.append(Variable(name=name, targets=tuple(group), distribution=dist, spread=float(spread),
                                relative=relative, truncate=truncate, nominal=value, unit=unit))
        if tolerances is not None:
            w, wu = _written(e[key])
            tolerances.append(Tolerance(path=path, variables=tuple(range(first, len(out))), key=key, width=w,
                                        unit_written=wu, cost=model[0], cost_fixed=model[1], ratio_min=model[2],
                                        ratio_max=model[3], allocate=model[4]))
    if not out:
        r.fail("tolerance", "no tolerances given")
    return out


def _correlation(r: _Reader, entries, names: list[str]) -> np.ndarray:
    k = len(names)
    c = np.eye(k)
    if entries is None:
        return c
    if not isinstance(entries, list) or not all(isinstance(e, dict) for e in entries):
        r.fail("correlation", "expected an array of tables ([[correlation]])")
    for j, e in enumerate(entries):
        where = f"correlation[{j}]"
        r.table(where, e, ("between", "coefficient"))
        pair = e.get("between")
        if not (isinstance(pair, list) and len(pair) == 2 and all(isinstance(p, str) for p in pair)):
            r.fail(f"{where}.between", "expected two variable names, e.g. [\"actuator_1.x\", \"actuator_2.x\"]")
        for p in pair:
            if p not in names:
                r.fail(f"{where}.between", f"{p!r} is not a sampled variable (has: {', '.join(names)})")
        a, b = names.index(pair[0]), names.index(pair[1])
        if a == b:
            r.fail(f"{where}.between", "a variable with itself")
        rho = r.count(e, "coefficient", where)
        if not -1.0 < rho < 1.0:
            r.fail(f"{where}.coefficient", f"{rho!r} must lie in (-1, 1)")
        c[a, b] = c[b, a] = rho
    try:
        np.linalg.cholesky(c)
    except np.linalg.LinAlgError:
        r.fail("correlation", "the correlation matrix is not positive definite")
    return c


def _scenarios(r: _Reader, table: dict) -> dict:
    out = {}
    for name, keys in _SCENARIO_DEFAULTS.items():
        where = f"scenario.{name}"
        t = r.table(where, table.get(name, {}), keys)
        vals = {}
        for key, (default, si) in keys.items():
            if key == "count":
                vals[key] = int(r.count(t, key, where, default, positive=True, integer=True))
                if vals[key] > MAX_SWEEP_POINTS:
                    r.fail(f"{where}.{key}", f"{vals[key]} frequencies: at most {MAX_SWEEP_POINTS} (each is a "
                                             "sine run per sample)")
            elif key == "load":
                vals[key] = float(r.count(t, key, where, default))
            else:
                vals[key] = r.value(t, key, where, si, default)
        if vals["duration"] <= 0 or vals["duration"] > 60:
            r.fail(f"{where}.duration", "must lie in (0, 60] s")
        if name == "step":
            out[name] = Scenario(name, vals["duration"], angle=vals["angle"], load=vals["load"])
        elif name == "sine":
            if vals["frequency"] <= 0:
                r.fail(f"{where}.frequency", "must be positive")
            out[name] = Scenario(name, vals["duration"], amplitude=vals["amplitude"], frequencies=(vals["frequency"],))
        else:
            if not 0 < vals["f_min"] < vals["f_max"]:
                r.fail(f"{where}.f_min", "must be positive and below f_max")
            f = np.logspace(math.log10(vals["f_min"]), math.log10(vals["f_max"]), vals["count"])
            out[name] = Scenario(name, vals["duration"], amplitude=vals["amplitude"],
                                 frequencies=tuple(float(x) for x in f))
    return out


def loads(text: str, source: str = DEFAULT_SOURCE, base_dir: Path | None = None) -> Spec:
    """A tolerance file's text read into a :class:`Spec` (raises ToleranceError, one line)."""
    r = _Reader(source)
    try:
        doc = toml_files.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ToleranceError(f"{source}: malformed TOML: {e}") from None
    r.table("", doc, ("parameters", "sampling", "tolerance", "correlation", "scenario", "fatigue"))
    nominal = params_tree.Params()
    if "parameters" in doc:
        p = doc["parameters"]
        if not isinstance(p, str):
            r.fail("parameters", f"expected a file name, got {toml_files.describe(p)}")
        path = (base_dir or Path(".")) / p
        try:
            nominal = parameters.load(path)
        except params_tree.ParameterError as e:
            r.fail("parameters", str(e))
    s = r.section(doc, "sampling", ("method", "seed"))
    method = s.get("method", "lhs")
    if method not in METHODS:
        r.fail("sampling.method", f"{method!r}: choose from {', '.join(METHODS)}")
    seed = int(r.count(s, "seed", "sampling", 0, integer=True))
    if not 0 <= seed < 2 ** 64:
        r.fail("sampling.seed", f"{seed} is outside 0 to 2^64 - 1 (a 64-bit seed)")
    tolerances: list[Tolerance] = []
    variables = _variables(r, doc.get("tolerance", []), nominal, tolerances)
    corr = _correlation(r, doc.get("correlation"), [v.name for v in variables])
    scen = _scenarios(r, r.section(doc, "scenario", SCENARIOS))
    f = r.section(doc, "fatigue", ("reference_range", "reference_cycles", "exponent", "endurance_range", "occurrences"))
    curve, occurrences = None, 1.0
    if f:
        ref = r.value(f, "reference_range", "fatigue", "N")
        cycles = r.count(f, "reference_cycles", "fatigue", positive=True)
        m = r.count(f, "exponent", "fatigue", positive=True)
        endurance = r.value(f, "endurance_range", "fatigue", "N", "0 N")
        occurrences = float(r.count(f, "occurrences", "fatigue", 1.0, positive=True))
        if ref <= 0 or endurance < 0:
            r.fail("fatigue.reference_range", "the ranges must be positive")
        curve = fatigue.SNCurve.from_reference(ref, cycles, m, endurance)
    return Spec(source=source, variables=tuple(variables), correlation=corr, method=method, seed=seed,
                scenarios=scen, curve=curve, occurrences=occurrences, nominal=nominal, tolerances=tuple(tolerances),
                document=doc, base_dir=base_dir)


def load_tolerances(path: str | Path | None = None) -> Spec:
    """A tolerance file (None: the built-in :data:`DEFAULT_TOLERANCES_TOML`)."""
    if path is None:
        return loads(DEFAULT_TOLERANCES_TOML)
    path = Path(path)
    text = toml_files.read_text(path, ToleranceError, "a tolerance file")
    return loads(text, str(path), path.parent)
