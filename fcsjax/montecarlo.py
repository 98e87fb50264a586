"""Monte Carlo of actuator tolerances: force-fight load statistics, vmapped over samples and sharded.

The two actuators of an active-active surface never match. A *tolerance file* (TOML) says how each
parameter of each actuator scatters; :func:`run_montecarlo` draws ``n`` parameter sets, runs one
*scenario* (the closed-loop step, a sine, or a sweep of sines) on each with the full nonlinear
sampled-data loop of :mod:`fcsjax.closed_loop`, vmapped over the samples in chunks and sharded over
every JAX device, and reduces the histories to per-sample metrics (force fight, lug loads, surface
error, chamber pressures, rainflow/Miner fatigue of the lug loads) and to their statistics and
sensitivities. ``fcsjax montecarlo TOLERANCES.toml --n N --scenario NAME --out DIR`` is :func:`run`.

Tolerance file (every dimensional value with its unit; ``fcsjax montecarlo --print-default`` prints
the built-in set, :data:`DEFAULT_TOLERANCES_TOML`)::

    parameters = "params.toml"        # optional: nominal parameters (default: the built-in ones),
                                      # relative to this file
    [sampling]
    method = "lhs"                    # random | lhs (Latin hypercube) | sobol (scrambled)
    seed = 1                          # integer: the same seed gives the same samples

    [[tolerance]]
    path = "actuator.lvdt.offset"     # actuator.*: each actuator drawn independently (two variables);
                                      # actuator_1.* / actuator_2.* / surface.*: that one parameter
    # common = true                   # actuator.* only: one draw applied to both actuators
    distribution = "truncnormal"      # normal | uniform | truncnormal
    sigma = "0.033 mm"                # normal, truncnormal: standard deviation (before truncation)
    truncate = 3                      # truncnormal: truncated at +-truncate sigma
    # half_width = "0.1 mm"           # uniform: nominal +- half_width
    # mode = "percent"                # the spread as a fraction of the nominal ("3 %"); default absolute

    [[correlation]]                   # optional: correlation of the normal scores of two variables
    between = ["actuator_1.fluid.bulk_modulus", "actuator_2.fluid.bulk_modulus"]
    coefficient = 0.5

    [scenario.step]                   # optional overrides of the scenarios (defaults below)
    angle = "15 deg"
    load = 0.0                        # hinge moment step, fraction of surface.design_hinge_moment
    duration = "1.5 s"
    [scenario.sine]                   # amplitude, frequency, duration
    [scenario.sweep]                  # amplitude, f_min, f_max, count, duration

    [fatigue]                         # optional S-N curve of the lug load *range*: N = C S^-m
    reference_range = "20 kN"         # the curve passes through reference_cycles at reference_range
    reference_cycles = 1e6
    exponent = 5
    endurance_range = "2 kN"          # optional: ranges below it do no damage
    occurrences = 1e5                 # optional: scenario occurrences per life (damage per life)

Sampling: the unit hypercube (plain random, Latin hypercube or scrambled Sobol, scipy.stats.qmc) is
mapped to normal scores by the inverse normal CDF, correlated by the Cholesky factor of the
correlation matrix, mapped back to uniforms by the normal CDF and to each variable by the inverse CDF
of its distribution. (With correlations the Latin hypercube's strata hold only approximately.)

Scenarios (all start from the closed-loop trim): ``step``, the command step of ``angle`` at 0.1 s with
a hinge moment step of ``load`` times the design hinge moment, for ``duration``; ``sine``, a sine
command; ``sweep``, sines at ``count`` log-spaced frequencies from ``f_min`` to ``f_max``, vmapped over
the frequencies as well as the samples. Force-fight amplitude at a frequency is the least-squares
sine fit over the record's last whole periods (at least 40 % of it, or the last 75 % of the record for
periods longer than that).

The run: chunks of ``chunk_size`` samples (a multiple of the device count; the last chunk padded with
nominal samples that are dropped). A chunk's parameter trees are stacked along a sample axis and put
on the devices as global arrays sharded along it (``NamedSharding(Mesh(jax.devices(), ("samples",)),
PartitionSpec("samples"))``); each device then runs a jitted ``vmap`` of the loop over its own rows,
dispatched asynchronously so that accelerators run at once, and the results are reassembled into
arrays of the same sharding (:func:`_on_every_device`: ``shard_map``/``pmap`` break lineax inside the
trim). The CPU's host devices (``XLA_FLAGS=--xla_force_host_platform_device_count=K``) run their
shares one after another: with jax 0.10.2 two of these programs in flight at once on host devices
hung from the second chunk on, and so did a plain ``jit`` of the sharded batch; on a CPU one device
already uses its cores, so splitting it gains nothing here. A sample whose parameters break their physical bounds
(:func:`fcsjax.params.valid`) is run with the nominal values instead (so it cannot stall the batch)
and flagged; a sample whose trim or solve fails, or whose metrics are not finite, is flagged too; none
stops the run. Every finished chunk is written to ``DIR/chunks/chunk_NNNNN.npz`` at once (atomically),
with ``DIR/chunks/manifest.json`` fingerprinting the run: a run interrupted and started again with the
same file, ``n``, scenario and chunk size computes only the missing chunks (a different run in the
same folder is refused; ``--restart`` discards the old chunks).

Memory per chunk: the vmapped loop keeps every sample's state and lane signals at every sample
instant and its outputs after, about 80 floats per instant, i.e. ~1 MB per sample for the 1.5 s step
(1501 instants), plus the solver's working arrays; :data:`DEFAULT_CHUNK` samples per device bound a
chunk at some tens of MB (XLA's own accounting, ``benchmarks/montecarlo.py``),
independent of ``n`` (100,000 samples are 100,000 / chunk sequential chunks; only the per-sample
metrics are kept in memory).

Sensitivities, two routes that should rank alike: (1) gradients: ``vmap`` of ``grad`` of the static
force fight (the closed-loop trim at zero command, where every scenario starts; differentiated through
its Newton solve by the implicit function theorem) with respect to every sampled variable, times that
variable's standard deviation; a variable's share is its mean squared scaled gradient over the total;
(2) standardised regression coefficients (SRC) of the same static force fight taken from the samples'
simulations, share SRC^2 over the total. Both are in ``summary.json`` with their rank correlation, and
the SRC shares of the force fight at the end of the record (``src_final_share``: for the step, the
force fight at the commanded angle, where the LVDT gain errors add to the offsets) beside them.

Beyond one machine: start the same command on every host with JAX's multi-host runtime initialised
first (``jax.distributed.initialize(coordinator_address="host0:1234", num_processes=P, process_id=i)``,
or without arguments under SLURM / Cloud TPU, where JAX finds them itself), e.g. ``python -c "import
jax; jax.distributed.initialize(); from fcsjax.cli import main; main()" montecarlo ...`` on each host.
``jax.devices()`` then lists every device of every host, the mesh spans them all, each chunk's
sample axis is spread over all of them (every process draws the same samples from the seed, and
:func:`_shard` gives each device its rows), results are gathered with
``multihost_utils.process_allgather`` and only process 0 writes files (``DIR`` on a shared file
system). This path is written for JAX's runtime but has been tested on one host only (2 host devices).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import os
import shutil
import sys
import tempfile
import time
import tomllib
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from . import _toml
from . import fatigue as _fatigue
from . import params as _params
from . import units

DEFAULT_SOURCE = "<default tolerances>"
# Samples per device and chunk (see "Memory per chunk" above): on 2 CPU cores 64 ran at 0.041 s per
# sample, 32 at 0.045 and 16 at 0.058 (python benchmarks/montecarlo.py --chunk-size K).
DEFAULT_CHUNK = 64
DISTRIBUTIONS = ("normal", "uniform", "truncnormal")
METHODS = ("random", "lhs", "sobol")
SCENARIOS = ("step", "sine", "sweep")
T_STEP = 0.1  # s, as fcsjax.paper.T_STEP
# The solver's tolerance for the Monte Carlo runs (rtol = atol, on the scaled state): 1e-4, ten times
# the paper's 1e-5, for 1574 steps per 1.5 s step instead of 2365. With the ADC and DAC quantisation
# taken out (40-bit words), 4 drawn samples of the built-in set agree with rtol 1e-8 to 8.5e-8 in the
# force-fight peak, 4.1e-7 in its RMS, 8e-6 in the lug load peak, 2.7e-6 in the pressure extremes and
# 1.6e-5 in the surface error peak (tests/test_montecarlo.py::test_the_solver_tolerance_is_converged);
# with the 16-bit quantisation in, one LSB read differently moves the peak by about 2e-3 at any
# tolerance.
TOLERANCE = 1e-4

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

# Effective bulk modulus: 10 % (entrained air, hose compliance and temperature of each system).
[[tolerance]]
path = "actuator.fluid.bulk_modulus"
distribution = "truncnormal"
mode = "percent"
sigma = "10 %"
truncate = 3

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

    def _standard(self, u):
        from scipy import stats

        u = np.asarray(u, dtype=float)
        if self.distribution == "normal":
            return stats.norm.ppf(u)
        if self.distribution == "truncnormal":
            return stats.truncnorm.ppf(u, -self.truncate, self.truncate)
        return 2.0 * u - 1.0

    def _scale(self) -> float:
        return self.spread * (abs(self.nominal) if self.relative else 1.0)

    def values(self, u) -> np.ndarray:
        """SI values at uniform scores ``u`` (the inverse CDF of the distribution)."""
        return self.nominal + self._scale() * self._standard(u)

    @property
    def sd(self) -> float:
        """Standard deviation (SI) of the variable: the width its gradient is scaled by."""
        from scipy import stats

        if self.distribution == "normal":
            k = 1.0
        elif self.distribution == "truncnormal":
            k = float(stats.truncnorm.std(-self.truncate, self.truncate))
        else:
            k = 1.0 / math.sqrt(3.0)
        return self._scale() * k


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
    curve: _fatigue.SNCurve | None
    occurrences: float
    nominal: Any  # fcsjax.params.Params

    @property
    def names(self) -> list[str]:
        return [v.name for v in self.variables]

    def scenario(self, name: str) -> Scenario:
        if name not in self.scenarios:
            raise ToleranceError(f"unknown scenario {name!r} (choose from {', '.join(SCENARIOS)})")
        return self.scenarios[name]

    def nominal_values(self) -> np.ndarray:
        return np.array([v.nominal for v in self.variables], dtype=float)


class _Reader:
    def __init__(self, source: str):
        self.source = source

    def fail(self, key: str, message: str):
        raise ToleranceError(f"{self.source}: {key}: {message}")

    def table(self, parent: dict, key: str, where: str, required=False) -> dict:
        v = parent.get(key)
        if v is None:
            if required:
                self.fail(where, "missing")
            return {}
        if not isinstance(v, dict):
            self.fail(where, f"expected a table, got {units.describe_toml(v)}")
        return v

    def unknown(self, table: dict, allowed, where: str):
        extra = sorted(set(table) - set(allowed))
        if extra:
            self.fail(f"{where}.{extra[0]}" if where else extra[0], f"unknown key (allowed: {', '.join(sorted(allowed))})")

    def quantity(self, table: dict, key: str, where: str, si_unit: str, default=None):
        if key not in table:
            if default is None:
                self.fail(f"{where}.{key}", "missing")
            raw = default
        else:
            raw = table[key]
        try:
            return units.toml_quantity(raw, si_unit)
        except units.UnitError as e:
            self.fail(f"{where}.{key}", str(e))

    def number(self, table: dict, key: str, where: str, default=None, *, positive=False, integer=False):
        raw = table.get(key, default)
        if raw is None:
            self.fail(f"{where}.{key}", "missing")
        if isinstance(raw, bool) or not isinstance(raw, (int, float)) or (integer and not isinstance(raw, int)):
            self.fail(f"{where}.{key}", f"expected {'an integer' if integer else 'a number'}, got "
                                        f"{units.describe_toml(raw)}")
        if not math.isfinite(raw) or (positive and raw <= 0):
            self.fail(f"{where}.{key}", f"{raw!r} must be {'positive and ' if positive else ''}finite")
        return raw


def _variables(r: _Reader, entries, nominal) -> list[Variable]:
    if not isinstance(entries, list) or not all(isinstance(e, dict) for e in entries):
        r.fail("tolerance", "expected an array of tables ([[tolerance]])")
    out: list[Variable] = []
    seen: dict[str, str] = {}
    for k, e in enumerate(entries):
        where = f"tolerance[{k}]"
        r.unknown(e, ("path", "distribution", "sigma", "half_width", "truncate", "mode", "common"), where)
        path = e.get("path")
        if not isinstance(path, str) or not path:
            r.fail(f"{where}.path", "missing (a parameter path such as 'actuator.lvdt.offset')")
        where = f"tolerance[{k}] ({path})"
        common = e.get("common", False)
        if not isinstance(common, bool):
            r.fail(f"{where}.common", f"expected true or false, got {units.describe_toml(common)}")
        both = path.startswith("actuator.")
        if common and not both:
            r.fail(f"{where}.common", "only for 'actuator.*' paths (one draw applied to both actuators)")
        targets = [path.replace("actuator.", f"actuator_{i}.", 1) for i in (1, 2)] if both else [path]
        metas = []
        for t in targets:
            try:
                metas.append(_params.field_meta(nominal, t))
            except _params.ParameterError as e2:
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
        spread = r.quantity(e, key, where, "1" if relative else unit)
        if spread < 0:
            r.fail(f"{where}.{key}", "must be >= 0")
        truncate = None
        if dist == "truncnormal":
            truncate = float(r.number(e, "truncate", where, positive=True))
        elif "truncate" in e:
            r.fail(f"{where}.truncate", f"only for a truncnormal distribution, not {dist}")
        groups = [targets] if common else [[t] for t in targets]
        for group in groups:
            name = path if common else group[0]
            value = float(_params.get(nominal, group[0]))
            if relative and value == 0.0 and spread > 0:
                r.fail(f"{where}.mode", f"percent of a zero nominal ({group[0]} = 0): give an absolute spread")
            for t in group:
                if t in seen:
                    r.fail(f"{where}.path", f"{t} already has a tolerance ({seen[t]})")
                seen[t] = f"tolerance[{k}]"
            out.append(Variable(name=name, targets=tuple(group), distribution=dist, spread=float(spread),
                                relative=relative, truncate=truncate, nominal=value, unit=unit))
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
        r.unknown(e, ("between", "coefficient"), where)
        pair = e.get("between")
        if not (isinstance(pair, list) and len(pair) == 2 and all(isinstance(p, str) for p in pair)):
            r.fail(f"{where}.between", "expected two variable names, e.g. [\"actuator_1.x\", \"actuator_2.x\"]")
        for p in pair:
            if p not in names:
                r.fail(f"{where}.between", f"{p!r} is not a sampled variable (has: {', '.join(names)})")
        a, b = names.index(pair[0]), names.index(pair[1])
        if a == b:
            r.fail(f"{where}.between", "a variable with itself")
        rho = r.number(e, "coefficient", where)
        if not -1.0 < rho < 1.0:
            r.fail(f"{where}.coefficient", f"{rho!r} must lie in (-1, 1)")
        c[a, b] = c[b, a] = rho
    try:
        np.linalg.cholesky(c)
    except np.linalg.LinAlgError:
        r.fail("correlation", "the correlation matrix is not positive definite")
    return c


def _scenarios(r: _Reader, table: dict) -> dict:
    r.unknown(table, SCENARIOS, "scenario")
    out = {}
    for name, keys in _SCENARIO_DEFAULTS.items():
        t = r.table(table, name, f"scenario.{name}")
        where = f"scenario.{name}"
        r.unknown(t, keys, where)
        vals = {}
        for key, (default, si) in keys.items():
            if key == "count":
                vals[key] = int(r.number(t, key, where, default, positive=True, integer=True))
            elif key == "load":
                vals[key] = float(r.number(t, key, where, default))
            else:
                vals[key] = r.quantity(t, key, where, si, default)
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
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ToleranceError(f"{source}: malformed TOML: {e}") from None
    r.unknown(doc, ("parameters", "sampling", "tolerance", "correlation", "scenario", "fatigue"), "")
    nominal = _params.Params()
    if "parameters" in doc:
        p = doc["parameters"]
        if not isinstance(p, str):
            r.fail("parameters", f"expected a file name, got {units.describe_toml(p)}")
        path = (base_dir or Path(".")) / p
        try:
            nominal = _params.load(path)
        except _params.ParameterError as e:
            r.fail("parameters", str(e))
    s = r.table(doc, "sampling", "sampling")
    r.unknown(s, ("method", "seed"), "sampling")
    method = s.get("method", "lhs")
    if method not in METHODS:
        r.fail("sampling.method", f"{method!r}: choose from {', '.join(METHODS)}")
    seed = int(r.number(s, "seed", "sampling", 0, integer=True))
    if seed < 0:
        r.fail("sampling.seed", "must be >= 0")
    variables = _variables(r, doc.get("tolerance", []), nominal)
    corr = _correlation(r, doc.get("correlation"), [v.name for v in variables])
    scen = _scenarios(r, r.table(doc, "scenario", "scenario"))
    f = r.table(doc, "fatigue", "fatigue")
    curve, occurrences = None, 1.0
    if f:
        r.unknown(f, ("reference_range", "reference_cycles", "exponent", "endurance_range", "occurrences"), "fatigue")
        ref = r.quantity(f, "reference_range", "fatigue", "N")
        cycles = r.number(f, "reference_cycles", "fatigue", positive=True)
        m = r.number(f, "exponent", "fatigue", positive=True)
        endurance = r.quantity(f, "endurance_range", "fatigue", "N", "0 N")
        occurrences = float(r.number(f, "occurrences", "fatigue", 1.0, positive=True))
        if ref <= 0 or endurance < 0:
            r.fail("fatigue.reference_range", "the ranges must be positive")
        curve = _fatigue.SNCurve.from_reference(ref, cycles, m, endurance)
    return Spec(source=source, variables=tuple(variables), correlation=corr, method=method, seed=seed,
                scenarios=scen, curve=curve, occurrences=occurrences, nominal=nominal)


def load_tolerances(path: str | Path | None = None) -> Spec:
    """A tolerance file (None: the built-in :data:`DEFAULT_TOLERANCES_TOML`)."""
    if path is None:
        return loads(DEFAULT_TOLERANCES_TOML)
    path = Path(path)
    text = _toml.read_text(path, ToleranceError, "a tolerance file")
    return loads(text, str(path), path.parent)


# --------------------------------------------------------------------------------------------------
# Sampling
# --------------------------------------------------------------------------------------------------


def unit_samples(method: str, n: int, d: int, seed: int) -> np.ndarray:
    """``(n, d)`` points of the open unit hypercube by ``method`` (random, lhs, sobol)."""
    from scipy.stats import qmc

    if method == "random":
        u = np.random.default_rng(seed).random((n, d))
    elif method == "lhs":
        u = qmc.LatinHypercube(d=d, seed=np.random.default_rng(seed)).random(n)
    elif method == "sobol":
        with warnings.catch_warnings():  # n need not be a power of two
            warnings.simplefilter("ignore", UserWarning)
            u = qmc.Sobol(d=d, scramble=True, seed=np.random.default_rng(seed)).random(n)
    else:
        raise ToleranceError(f"unknown sampling method {method!r} (choose from {', '.join(METHODS)})")
    eps = 1e-12
    return np.clip(u, eps, 1 - eps)


def sample(spec: Spec, n: int) -> np.ndarray:
    """``(n, k)`` SI values of the spec's ``k`` variables: the same seed and ``n`` give the same values."""
    from scipy import stats

    if n < 1:
        raise MonteCarloError(f"n = {n}: at least one sample")
    k = len(spec.variables)
    u = unit_samples(spec.method, n, k, spec.seed)
    if not np.allclose(spec.correlation, np.eye(k)):
        z = stats.norm.ppf(u) @ np.linalg.cholesky(spec.correlation).T
        u = np.clip(stats.norm.cdf(z), 1e-12, 1 - 1e-12)
    return np.stack([v.values(u[:, j]) for j, v in enumerate(spec.variables)], axis=1)


# --------------------------------------------------------------------------------------------------
# The batched model
# --------------------------------------------------------------------------------------------------


def _jax():
    import jax

    jax.config.update("jax_enable_x64", True)
    return jax


def solver_config():
    """The :class:`fcsjax.SolverConfig` of the Monte Carlo runs (see :data:`TOLERANCE`)."""
    from .simulate import SolverConfig

    return SolverConfig(rtol=TOLERANCE, atol=TOLERANCE)


def scenario_inputs(sc: Scenario, nominal):
    """The :class:`fcsjax.closed_loop.ClosedLoopInputs` of a scenario (the sweep's batched over frequency)."""
    import equinox as eqx
    import jax.numpy as jnp

    from .closed_loop import ClosedLoopInputs
    from .signals import Sine, Step

    if sc.name == "step":
        hm = sc.load * float(nominal.surface.design_hinge_moment)
        return ClosedLoopInputs(theta_cmd=Step(T_STEP, sc.angle), hinge_moment=Step(T_STEP, hm))
    if sc.name == "sine":
        return ClosedLoopInputs(theta_cmd=Sine(amplitude=sc.amplitude, frequency=sc.frequencies[0]))
    jax = _jax()
    freqs = jnp.asarray(sc.frequencies, dtype=float)
    inputs = _params.as_arrays(ClosedLoopInputs(theta_cmd=Sine(amplitude=sc.amplitude, frequency=1.0)))
    inputs = jax.tree.map(lambda x: jnp.broadcast_to(x, freqs.shape), inputs)
    return eqx.tree_at(lambda i: i.theta_cmd.frequency, inputs, freqs)


def _amplitude(ts, y, f, duration):
    """Least-squares sine amplitude of ``y`` at ``f`` over the record's last whole periods (traceable)."""
    import jax.numpy as jnp

    period = 1.0 / f
    cycles = jnp.maximum(1.0, jnp.floor(0.4 * duration / period))
    start = jnp.maximum(duration - cycles * period, 0.25 * duration)
    w = (ts >= start - 1e-9).astype(float)
    x = jnp.stack([jnp.ones_like(ts), jnp.sin(2 * jnp.pi * f * ts), jnp.cos(2 * jnp.pi * f * ts)], axis=1) * w[:, None]
    beta = jnp.linalg.solve(x.T @ x, x.T @ (y * w))
    return jnp.hypot(beta[1], beta[2])


def _metrics(out, result, trim_ok, steps):
    import diffrax
    import jax.numpy as jnp

    ff = out["force_fight"]
    f1, f2 = out["force_1"], out["force_2"]
    err = jnp.rad2deg(out["theta_ref"] - out["theta_s"])
    pressures = jnp.stack([out[k] for k in ("p_a_1", "p_b_1", "p_a_2", "p_b_2")])
    m = dict(
        force_fight_peak_N=jnp.max(jnp.abs(ff)), force_fight_rms_N=jnp.sqrt(jnp.mean(ff**2)),
        force_fight_initial_N=ff[0], force_fight_final_N=ff[-1],
        lug_1_peak_N=jnp.max(jnp.abs(f1)), lug_2_peak_N=jnp.max(jnp.abs(f2)),
        lug_load_peak_N=jnp.maximum(jnp.max(jnp.abs(f1)), jnp.max(jnp.abs(f2))),
        surface_error_peak_deg=jnp.max(jnp.abs(err)), surface_error_final_deg=err[-1],
        pressure_max_Pa=jnp.max(pressures), pressure_min_Pa=jnp.min(pressures),
    )
    solver_ok = result == diffrax.RESULTS.successful
    return m, solver_ok, trim_ok, steps


def _chunk_local(loop, batch, nominal, inputs, n, config, kind, duration):
    """One device's share of a chunk: the loop vmapped over the rows of ``batch`` (a parameter tree)."""
    import jax
    import jax.numpy as jnp

    ts = jnp.arange(n) * loop.period

    def one(p):
        good = _params.valid(p)
        # An out-of-bounds sample runs the nominal values (it must not stall the batch) and is flagged.
        p = jax.tree.map(lambda a, b: jnp.where(good, a, b), p, nominal)

        def run(inp):
            _, _, out, result, steps, trim_ok = loop.run(p, inp, n, config)
            return out, result, trim_ok, steps

        if kind == "sweep":
            outs, result, trim_ok, steps = jax.vmap(run)(inputs)
            amp = jax.vmap(lambda y, f: _amplitude(ts, y, f, duration))(outs["force_fight"],
                                                                       inputs.theta_cmd.frequency)
            ms, solver_ok, trim_ok, steps = jax.vmap(_metrics)(outs, result, trim_ok, steps)
            m = {k: (jnp.max(x) if k.endswith(("peak_N", "rms_N", "peak_deg", "max_Pa")) else
                     jnp.min(x) if k == "pressure_min_Pa" else x[0]) for k, x in ms.items()}
            flags = dict(valid=good, trim_ok=jnp.all(trim_ok), solver_ok=jnp.all(solver_ok),
                         num_steps=jnp.sum(steps))
            return m, flags, dict(amplitude=amp)
        out, result, trim_ok, steps = run(inputs)
        m, solver_ok, trim_ok, steps = _metrics(out, result, trim_ok, steps)
        extra = dict(force_1=out["force_1"], force_2=out["force_2"])
        if kind == "sine":
            extra["amplitude"] = _amplitude(ts, out["force_fight"], inputs.theta_cmd.frequency, duration)[None]
        return m, dict(valid=good, trim_ok=trim_ok, solver_ok=solver_ok, num_steps=steps), extra

    return jax.vmap(one)(batch)


def _grad_local(loop, batch, inputs, t0):
    """One device's share: the static force fight at the trim and its gradient w.r.t. every parameter."""
    import jax

    from .closed_loop import held_inputs

    def static_ff(p):
        y, lane, ok = loop.trim(p, inputs, t0)
        out = loop.held.outputs(t0, y, p, held_inputs(inputs, lane.current))
        return out["force_fight"], ok & _params.valid(p)

    (ff, ok), g = jax.vmap(jax.value_and_grad(static_ff, has_aux=True))(batch)
    return ff, ok, g


_PROGRAMS: dict = {}


def _program(name: str, loop, n=None, config=None, kind=None, duration=None):
    """The jitted per-device program ``name`` ("chunk" or "gradients"), kept per key."""
    jax = _jax()
    key = (name, loop, n, config, kind, duration)
    if key not in _PROGRAMS:
        if name == "chunk":
            def local(batch, nominal, inputs):
                return _chunk_local(loop, batch, nominal, inputs, n, config, kind, duration)
        else:
            def local(batch, inputs, t0):
                return _grad_local(loop, batch, inputs, t0)
        _PROGRAMS[key] = jax.jit(local)
    return _PROGRAMS[key]


def _on_every_device(fn, batch, *replicated):
    """``fn`` on each device's rows of ``batch`` (a tree of arrays sharded along the samples by
    :func:`_sharding`), the replicated arguments copied to that device; the results reassembled into
    arrays with the same sharding.

    Each device's call is dispatched asynchronously, so that accelerators run concurrently, and none
    talks to another inside the solver's loop. (A plain ``jit`` of the sharded batch puts a
    cross-device reduction of the loop predicate into every iteration of the solver's loop, and on
    the CPU's host devices it hung; ``shard_map`` / ``pmap`` break lineax's linear solves inside the
    trim.) The CPU's host devices run one after another (see the module's docstring). One compile per
    device kind and placement: on n identical devices the program is compiled n times.
    """
    jax = _jax()
    sharding = _sharding()
    leaves, treedef = jax.tree.flatten(batch)
    rows = leaves[0].shape[0]
    by_device = [{s.device: s.data for s in leaf.addressable_shards} for leaf in leaves]
    devices_here = sorted(by_device[0], key=lambda d: d.id)
    outs = {}
    for d in devices_here:
        sub = jax.tree.unflatten(treedef, [m[d] for m in by_device])
        rep = jax.device_put(replicated, d)
        outs[d] = fn(sub, *rep)
        if d.platform == "cpu" and len(devices_here) > 1:
            # The CPU's host devices run one at a time: two of these programs in flight at once on
            # XLA's host devices hung (jax 0.10.2, from the second chunk of 32 per device on), as did one SPMD program.
            jax.block_until_ready(outs[d])
    first = outs[devices_here[0]]
    out_leaves = [jax.tree.leaves(outs[d]) for d in devices_here]
    assembled = []
    for j, leaf in enumerate(jax.tree.leaves(first)):
        shape = (rows,) + tuple(leaf.shape[1:])
        assembled.append(jax.make_array_from_single_device_arrays(shape, sharding, [o[j] for o in out_leaves]))
    return jax.tree.unflatten(jax.tree.structure(first), assembled)


def batch_params(spec: Spec, values: np.ndarray):
    """The parameter tree with a leading sample axis: the nominal values, each variable's column at its paths."""
    jax = _jax()
    m = values.shape[0]
    batch = jax.tree.map(lambda x: np.full(m, float(x)), spec.nominal)
    for j, v in enumerate(spec.variables):
        for t in v.targets:
            batch = _params.replace(batch, t, np.asarray(values[:, j], dtype=float))
    return batch


def devices() -> list:
    return list(_jax().devices())


def _sharding():
    jax = _jax()
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    mesh = Mesh(np.array(jax.devices()), ("samples",))
    return NamedSharding(mesh, PartitionSpec("samples"))


def _shard(values: np.ndarray):
    """``values`` (rows = samples) as a global array whose rows are spread over every device."""
    jax = _jax()
    sharding = _sharding()
    return jax.make_array_from_callback(values.shape, sharding, lambda idx: values[idx])


def _gather(x) -> np.ndarray:
    if getattr(x, "is_fully_addressable", True):
        return np.asarray(x)
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(x, tiled=True))


def default_chunk_size(scenario: Scenario, n_devices: int | None = None) -> int:
    """:data:`DEFAULT_CHUNK` samples per device (per frequency of a sweep: fewer samples, at least one)."""
    nd = len(devices()) if n_devices is None else n_devices
    per = max(1, DEFAULT_CHUNK // max(1, len(scenario.frequencies) if scenario.name == "sweep" else 1))
    return per * nd


def simulate_chunk(spec: Spec, scenario: Scenario, values: np.ndarray, *, gradients: bool = True) -> dict:
    """Run the rows of ``values`` (one chunk, a multiple of the device count) through the scenario;
    returns numpy per-sample metrics, flags, extras (histories, amplitudes) and gradients."""
    import jax.numpy as jnp

    from .closed_loop import ClosedLoop, ClosedLoopInputs, samples
    jax = _jax()
    loop = ClosedLoop()
    nominal = _params.as_arrays(spec.nominal)
    inputs = _params.as_arrays(scenario_inputs(scenario, spec.nominal))
    n = samples(loop, scenario.duration)
    batch = jax.tree.map(_shard, batch_params(spec, np.asarray(values, dtype=float)))
    chunk = _program("chunk", loop, n, solver_config(), scenario.name, scenario.duration)
    m, flags, extra = _on_every_device(chunk, batch, nominal, inputs)
    res = {"metrics": {k: _gather(v) for k, v in m.items()}, "flags": {k: _gather(v) for k, v in flags.items()},
           "extra": {k: _gather(v) for k, v in extra.items()}}
    if gradients:
        # The static force fight at the trim of a zero command, where every scenario starts (the trim
        # at a scenario's final command is not used: from its zero-angle guess the trim's Newton does
        # not converge at a 15 deg command).
        ff, ok, g = _on_every_device(_program("gradients", loop), batch, _params.as_arrays(ClosedLoopInputs()),
                                     jnp.asarray(0.0, dtype=float))
        g = jax.tree.map(_gather, g)
        grad = np.stack([sum(np.asarray(_params.get(g, t)) for t in v.targets) for v in spec.variables], axis=1)
        res["gradient"] = dict(static_force_fight_N=_gather(ff), ok=_gather(ok), grad=grad)
    return res


# --------------------------------------------------------------------------------------------------
# The run: chunks, files, resume
# --------------------------------------------------------------------------------------------------

METRICS = ("force_fight_peak_N", "force_fight_rms_N", "force_fight_initial_N", "force_fight_final_N",
           "lug_1_peak_N", "lug_2_peak_N", "lug_load_peak_N", "surface_error_peak_deg", "surface_error_final_deg",
           "pressure_max_Pa", "pressure_min_Pa")
FAILURES = {0: "", 1: "parameters out of bounds", 2: "trim failed", 3: "solver failed", 4: "non-finite result"}


def _fingerprint(spec: Spec, scenario: Scenario, n: int, chunk_size: int, gradients: bool) -> str:
    nominal = [float(v) for _, v, _ in _params.leaves_with_meta(spec.nominal)]
    doc = dict(variables=[dataclasses.asdict(v) for v in spec.variables], correlation=spec.correlation.tolist(),
               method=spec.method, seed=spec.seed, scenario=dataclasses.asdict(scenario), n=n, chunk_size=chunk_size,
               gradients=gradients, nominal=nominal,
               curve=None if spec.curve is None else dataclasses.asdict(spec.curve), occurrences=spec.occurrences)
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:16]


def _atomic_save_npz(path: Path, **arrays) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **arrays)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _damage(histories: np.ndarray, curve) -> np.ndarray:
    if curve is None:
        return np.full(histories.shape[0], np.nan)
    return np.array([_fatigue.damage(h, curve) if np.all(np.isfinite(h)) else np.nan for h in histories])


def _process_chunk(spec, scenario, vals, n_real, gradients) -> dict:
    res = simulate_chunk(spec, scenario, vals, gradients=gradients)
    m = {k: v[:n_real] for k, v in res["metrics"].items()}
    fl = {k: v[:n_real] for k, v in res["flags"].items()}
    finite = np.all(np.stack([np.isfinite(m[k]) for k in METRICS]), axis=0)
    code = np.where(~fl["valid"], 1, np.where(~fl["trim_ok"], 2, np.where(~fl["solver_ok"], 3,
                                                                           np.where(~finite, 4, 0))))
    arrays = {f"m_{k}": m[k] for k in METRICS}
    arrays.update(failure=code.astype(np.int64), num_steps=fl["num_steps"][:n_real].astype(np.int64))
    ex = res["extra"]
    if "force_1" in ex and spec.curve is not None:
        d1 = _damage(ex["force_1"][:n_real], spec.curve)
        d2 = _damage(ex["force_2"][:n_real], spec.curve)
        arrays["m_lug_damage"] = np.fmax(d1, d2)
    if "amplitude" in ex:
        arrays["amplitude"] = ex["amplitude"][:n_real]
    if gradients:
        g = res["gradient"]
        arrays.update(static_ff=g["static_force_fight_N"][:n_real], grad_ok=g["ok"][:n_real], grad=g["grad"][:n_real])
    return arrays


def _bar(done: int, total: int, width: int = 30) -> str:
    k = int(round(width * done / max(total, 1)))
    return "[" + "#" * k + "." * (width - k) + "]"


def progress_bar(done_chunks, total_chunks, done_samples, failed, elapsed, stream=None):
    """The default progress report: one line per finished chunk on stderr."""
    stream = sys.stderr if stream is None else stream
    print(f"fcsjax: montecarlo: {_bar(done_chunks, total_chunks)} chunk {done_chunks}/{total_chunks}, "
          f"{done_samples} samples, {failed} failed, {elapsed:.1f} s", file=stream, flush=True)


def run_montecarlo(spec: Spec, n: int, scenario: str, out: str | Path | None = None, *, chunk_size: int | None = None,
                   values: np.ndarray | None = None, gradients: bool = True, restart: bool = False,
                   progress=progress_bar) -> dict:
    """Draw ``n`` samples (or take ``values``, ``(n, k)`` SI), run ``scenario`` on them in chunks and
    return the results (``table`` per sample, statistics, envelopes, sensitivities).

    With ``out``, finished chunks go to ``out/chunks`` as they complete and a run with the same inputs
    resumes from them; :func:`write_results` writes the summary, table and plots.
    """
    jax = _jax()
    sc = spec.scenario(scenario)
    t_start = time.perf_counter()
    if values is None:
        values = sample(spec, n)
    values = np.asarray(values, dtype=float)
    if values.shape != (n, len(spec.variables)):
        raise MonteCarloError(f"values: expected shape {(n, len(spec.variables))}, got {values.shape}")
    nd = len(jax.devices())
    chunk_size = default_chunk_size(sc, nd) if chunk_size is None else int(chunk_size)
    if chunk_size < 1 or chunk_size % nd:
        raise MonteCarloError(f"chunk size {chunk_size}: must be a positive multiple of the {nd} device(s)")
    n_chunks = -(-n // chunk_size)
    chunk_dir = None
    writer = jax.process_index() == 0
    if out is not None:
        chunk_dir = Path(out) / "chunks"
        fp = _fingerprint(spec, sc, n, chunk_size, gradients)
        manifest = chunk_dir / "manifest.json"
        if chunk_dir.exists() and manifest.exists():
            old = json.loads(manifest.read_text()).get("fingerprint")
            if old != fp:
                if not restart:
                    raise MonteCarloError(f"{chunk_dir}: chunks of another run (other tolerances, n, scenario or "
                                          "chunk size): pass --restart to discard them, or use another --out")
                shutil.rmtree(chunk_dir)
        elif restart and chunk_dir.exists():
            shutil.rmtree(chunk_dir)
        if writer:
            chunk_dir.mkdir(parents=True, exist_ok=True)
            if not manifest.exists():
                manifest.write_text(json.dumps(dict(fingerprint=fp, n=n, scenario=scenario, chunk_size=chunk_size,
                                                    variables=spec.names, source=spec.source), indent=2) + "\n")
    nominal_row = spec.nominal_values()
    parts, times, computed = [], [], 0
    failed = 0
    for c in range(n_chunks):
        lo, hi = c * chunk_size, min(n, (c + 1) * chunk_size)
        path = None if chunk_dir is None else chunk_dir / f"chunk_{c:05d}.npz"
        if path is not None and path.exists():
            with np.load(path) as z:
                arrays = {k: z[k] for k in z.files}
        else:
            t0 = time.perf_counter()
            vals = values[lo:hi]
            if hi - lo < chunk_size:  # pad the last chunk with nominal samples (dropped below)
                vals = np.concatenate([vals, np.tile(nominal_row, (chunk_size - (hi - lo), 1))])
            arrays = _process_chunk(spec, sc, vals, hi - lo, gradients)
            arrays["chunk_s"] = np.asarray(time.perf_counter() - t0)
            computed += 1
            if path is not None and writer:
                _atomic_save_npz(path, **arrays)
        times.append(float(arrays["chunk_s"]))
        parts.append(arrays)
        failed += int(np.sum(arrays["failure"] != 0))
        if progress is not None:
            progress(c + 1, n_chunks, hi, failed, time.perf_counter() - t_start)
    wall = time.perf_counter() - t_start
    merged = {k: np.concatenate([np.atleast_1d(p[k]) for p in parts]) for k in parts[0] if k != "chunk_s"}
    later = times[1:] if len(times) > 1 else times
    per_sample = float(np.median(later)) / chunk_size
    return _results(spec, sc, values, merged, n=n, wall=wall, per_sample=per_sample, chunk_size=chunk_size,
                    chunk_times=times, computed=computed, n_devices=nd, gradients=gradients)


# --------------------------------------------------------------------------------------------------
# Results: statistics, envelopes, sensitivities
# --------------------------------------------------------------------------------------------------


def stats(x) -> dict:
    """mean, std, p50, p95, p99, max of the finite values of ``x`` (None where there are none)."""
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return dict(mean=None, std=None, p50=None, p95=None, p99=None, max=None)
    return dict(mean=float(np.mean(x)), std=float(np.std(x, ddof=1)) if x.size > 1 else 0.0,
                p50=float(np.percentile(x, 50)), p95=float(np.percentile(x, 95)), p99=float(np.percentile(x, 99)),
                max=float(np.max(x)))


def src(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, float]:
    """Standardised regression coefficients of ``y`` on the columns of ``x`` (zero for constant columns)
    and the regression's R^2."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    sx, sy = np.std(x, axis=0), np.std(y)
    beta = np.zeros(x.shape[1])
    if x.shape[0] < x.shape[1] + 2 or sy == 0:
        return beta * np.nan, float("nan")
    live = sx > 0
    xs = (x[:, live] - x[:, live].mean(axis=0)) / sx[live]
    ys = (y - y.mean()) / sy
    b, *_ = np.linalg.lstsq(xs, ys, rcond=None)
    beta[live] = b
    r2 = 1.0 - np.sum((ys - xs @ b) ** 2) / np.sum(ys**2)
    return beta, float(r2)


def _shares(w: np.ndarray) -> np.ndarray:
    w = np.where(np.isfinite(w), w, 0.0)
    s = w.sum()
    return w / s if s > 0 else np.zeros_like(w)


def _leading(share: np.ndarray, fraction: float = 0.9) -> set:
    """The fewest variables whose shares add up to ``fraction`` of the total (ties at the margin included)."""
    order = np.argsort(-share, kind="stable")
    total, chosen = 0.0, set()
    for i in order:
        if total >= fraction - 1e-9 and share[i] < share[order[len(chosen) - 1]] * (1 - 0.05):
            break
        chosen.add(int(i))
        total += share[i]
    return chosen


def agreement(a: np.ndarray, b: np.ndarray) -> dict:
    """How far two share vectors rank alike: Spearman's rank correlation over the variables with at least
    1 % in either (below that the ranks are noise), the largest difference of a share, and whether the
    leading variables (those making 90 % of each total, near-ties at the margin included) are the same."""
    from scipy import stats as sps

    live = (a >= 0.01) | (b >= 0.01)
    rho = sps.spearmanr(a[live], b[live]).statistic if live.sum() >= 3 else float("nan")
    return dict(spearman=float(rho) if np.isfinite(rho) else None, variables_ranked=int(live.sum()),
                max_share_difference=float(np.max(np.abs(a - b))), leading_same=_leading(a) == _leading(b),
                leading=sorted(_leading(a)))


def sensitivities(spec: Spec, values: np.ndarray, merged: dict, ok: np.ndarray) -> dict:
    """Which tolerances drive the force fight: gradient shares and SRC shares, ranked, with their agreement."""
    names = spec.names
    sd = np.array([v.sd for v in spec.variables])
    y = merged["m_force_fight_initial_N"]
    beta, r2 = src(values[ok], y[ok])
    src_share = _shares(beta**2)
    beta_end, r2_end = src(values[ok], merged["m_force_fight_final_N"][ok])
    out: dict = dict(metric="static force fight at the start (the closed-loop trim at zero command), "
                            "force_fight_initial_N", src_r2=r2, src_final_r2=r2_end)
    grad_share = None
    if "grad" in merged:
        gok = ok & merged["grad_ok"].astype(bool) & np.all(np.isfinite(merged["grad"]), axis=1)
        if gok.any():
            scaled = merged["grad"][gok] * sd
            grad_share = _shares(np.mean(scaled**2, axis=0))
            out["gradient_metric"] = "the same static force fight, d/dvalue by implicit differentiation of the trim"
            out["gradient_samples"] = int(gok.sum())
    primary = grad_share if grad_share is not None else src_share
    order = np.argsort(-primary, kind="stable")
    ranked = []
    for i in order:
        entry = dict(path=names[i], share=float(primary[i]), src=float(beta[i]) if np.isfinite(beta[i]) else None,
                     src_share=float(src_share[i]),
                     src_final_share=float(_shares(beta_end**2)[i]))
        if grad_share is not None:
            entry["gradient_share"] = float(grad_share[i])
        ranked.append(entry)
    out["ranked"] = ranked
    if grad_share is not None and np.all(np.isfinite(beta)):
        out["agreement"] = agreement(grad_share, src_share)
        out["agreement"]["leading"] = [names[i] for i in out["agreement"]["leading"]]
    return out


def _results(spec, sc, values, merged, *, n, wall, per_sample, chunk_size, chunk_times, computed, n_devices,
             gradients) -> dict:
    code = merged["failure"]
    ok = code == 0
    table = {"sample": np.arange(n), "ok": ok.astype(int),
             "failure": np.array([FAILURES[int(c)] for c in code], dtype=object)}
    for j, v in enumerate(spec.variables):
        table[v.name] = values[:, j]
    for k in METRICS:
        table[k] = np.where(ok, merged[f"m_{k}"], np.nan)
    if "m_lug_damage" in merged:
        table["lug_damage"] = np.where(ok, merged["m_lug_damage"], np.nan)
    if "static_ff" in merged:
        table["force_fight_static_trim_N"] = np.where(ok, merged["static_ff"], np.nan)
    table["num_steps"] = merged["num_steps"]
    summary = dict(n=n, failed=int(np.sum(~ok)), wall_s=wall, per_sample_s=per_sample, devices=n_devices,
                   chunk_size=chunk_size, chunks=len(chunk_times), chunks_computed=computed,
                   first_chunk_s=chunk_times[0] if chunk_times else None, scenario=dataclasses.asdict(sc),
                   source=spec.source, sampling=dict(method=spec.method, seed=spec.seed),
                   failures={FAILURES[c]: int(np.sum(code == c)) for c in FAILURES if c and np.any(code == c)})
    for k in METRICS:
        key = {"force_fight_final_N": "force_fight_final_abs_N", "force_fight_initial_N": "force_fight_initial_abs_N",
               "surface_error_final_deg": "surface_error_final_abs_deg"}.get(k, k)
        x = table[k]
        summary[key] = stats(np.abs(x) if key != k else x)
    if "lug_damage" in table:
        summary["lug_damage"] = stats(table["lug_damage"])
        summary["lug_damage_per_life"] = stats(table["lug_damage"] * spec.occurrences)
        summary["fatigue"] = dict(C=spec.curve.C, m=spec.curve.m, endurance_range_N=spec.curve.endurance,
                                  occurrences_per_life=spec.occurrences,
                                  note="Miner damage of one scenario run, the larger of the two lugs (rainflow, "
                                       "ASTM E1049-85)")
    envelope = None
    if "amplitude" in merged:
        amp = merged["amplitude"][ok]
        f = np.asarray(sc.frequencies)
        envelope = dict(f_hz=f.tolist(),
                        p50_N=np.percentile(amp, 50, axis=0).tolist() if amp.size else None,
                        p99_N=np.percentile(amp, 99, axis=0).tolist() if amp.size else None,
                        max_N=np.max(amp, axis=0).tolist() if amp.size else None)
        summary["force_fight_amplitude"] = envelope
        for j, fj in enumerate(f):
            table[f"force_fight_amplitude_{fj:.4g}Hz_N"] = np.where(ok, merged["amplitude"][:, j], np.nan)
    sens = sensitivities(spec, values, merged, ok) if ok.sum() else {"ranked": []}
    summary["sensitivity"] = sens["ranked"]
    summary["sensitivity_detail"] = {k: v for k, v in sens.items() if k != "ranked"}
    summary["units"] = {v.name: v.unit for v in spec.variables}
    return dict(summary=summary, table=table, values=values, ok=ok, envelope=envelope, merged=merged)


# --------------------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------------------


def write_table(path: Path, table: dict) -> None:
    """The per-sample table as CSV with a header line (``pandas.read_csv`` reads it)."""
    import csv

    cols = list(table)
    n = len(table[cols[0]])
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for i in range(n):
            row = []
            for c in cols:
                v = table[c][i]
                if isinstance(v, (float, np.floating)):
                    row.append("" if not np.isfinite(v) else repr(float(v)))
                else:
                    row.append(str(v.item() if hasattr(v, "item") else v))
            w.writerow(row)


def read_table(path: str | Path) -> dict:
    """A per-sample table written by :func:`write_table`: column -> numpy array (floats where numeric)."""
    import csv

    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    cols, data = rows[0], rows[1:]
    out = {}
    for j, c in enumerate(cols):
        col = [r[j] for r in data]
        try:
            out[c] = np.array([float(x) if x != "" else np.nan for x in col])
        except ValueError:
            out[c] = np.array(col, dtype=object)
    return out


def plot_results(res: dict, folder: Path) -> list[str]:
    """Histograms, the exceedance curve, the frequency envelope (sine, sweep) and sensitivity bars (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t, ok, s = res["table"], res["ok"], res["summary"]
    names = []
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for ax, key, label in zip(axes, ("force_fight_peak_N", "force_fight_rms_N", "lug_load_peak_N"),
                              ("force-fight peak (kN)", "force-fight RMS (kN)", "lug load peak (kN)")):
        x = t[key][ok] / 1e3
        ax.hist(x[np.isfinite(x)], bins=min(40, max(5, int(np.sqrt(ok.sum())))), color="C0", alpha=0.8)
        ax.set_xlabel(label)
        ax.grid(True, lw=0.3)
    axes[0].set_ylabel("samples")
    fig.suptitle(f"{s['n']} samples, {s['failed']} failed, scenario {s['scenario']['name']}", fontsize="medium")
    fig.tight_layout()
    fig.savefig(folder / "histograms.png", dpi=100)
    plt.close(fig)
    names.append("histograms.png")

    fig, ax = plt.subplots(figsize=(6, 4))
    x = np.sort(t["force_fight_peak_N"][ok])[::-1] / 1e3
    if x.size:
        ax.semilogy(x, np.arange(1, x.size + 1) / x.size, drawstyle="steps-post")
    ax.set_xlabel("force-fight peak (kN)")
    ax.set_ylabel("probability of exceedance")
    ax.grid(True, which="both", lw=0.3)
    fig.tight_layout()
    fig.savefig(folder / "exceedance.png", dpi=100)
    plt.close(fig)
    names.append("exceedance.png")

    env = res["envelope"]
    if env is not None and env["p50_N"] is not None:
        fig, ax = plt.subplots(figsize=(6, 4))
        ax.loglog(env["f_hz"], np.asarray(env["p50_N"]) / 1e3, "o-", label="p50")
        ax.loglog(env["f_hz"], np.asarray(env["p99_N"]) / 1e3, "s-", label="p99")
        ax.set_xlabel("command frequency (Hz)")
        ax.set_ylabel("force-fight amplitude (kN)")
        ax.legend()
        ax.grid(True, which="both", lw=0.3)
        fig.tight_layout()
        fig.savefig(folder / "frequency_envelope.png", dpi=100)
        plt.close(fig)
        names.append("frequency_envelope.png")

    ranked = s["sensitivity"]
    if ranked:
        fig, ax = plt.subplots(figsize=(7, 0.35 * len(ranked) + 1.5))
        y = np.arange(len(ranked))
        if "gradient_share" in ranked[0]:
            ax.barh(y - 0.2, [r["gradient_share"] for r in ranked], 0.4, label="gradient")
        ax.barh(y + 0.2, [r["src_share"] for r in ranked], 0.4, label="regression (SRC^2)")
        ax.set_yticks(y, [r["path"] for r in ranked], fontsize="small")
        ax.invert_yaxis()
        ax.set_xlabel("share of the force-fight variance")
        ax.legend()
        ax.grid(True, axis="x", lw=0.3)
        fig.tight_layout()
        fig.savefig(folder / "sensitivity.png", dpi=100)
        plt.close(fig)
        names.append("sensitivity.png")
    return names


def write_results(res: dict, out: str | Path) -> list[str]:
    """``out/summary.json``, ``out/samples.csv`` and the plots, written beside ``out`` and moved in."""
    from . import io

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.resolve().parent))
    try:
        (tmp / "summary.json").write_text(json.dumps(io.jsonable(res["summary"]), indent=2, allow_nan=False) + "\n")
        write_table(tmp / "samples.csv", res["table"])
        names = ["summary.json", "samples.csv"] + plot_results(res, tmp)
        for f in sorted(tmp.iterdir()):
            os.replace(f, out / f.name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return names


# --------------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------------


def add_parser(sub, common) -> argparse.ArgumentParser:
    """Register ``montecarlo`` on the ``fcsjax`` sub-command parser ``sub``."""
    p = sub.add_parser(
        "montecarlo", parents=[common], help="Monte Carlo of actuator tolerances: force-fight load statistics",
        description="Draw N parameter sets from a tolerance file (default: the built-in set), run a closed-loop "
                    "scenario on each (vmapped, sharded over the JAX devices, in chunks written as they finish so "
                    "that an interrupted run resumes) and write DIR/summary.json, DIR/samples.csv and plots.",
    )
    p.add_argument("tolerances", nargs="?", metavar="TOLERANCES.toml", help="tolerance file (default: built-in)")
    p.add_argument("--n", type=int, default=None, metavar="N", help="number of samples")
    p.add_argument("--scenario", default="step", choices=SCENARIOS, help="scenario per sample (default: step)")
    p.add_argument("--out", metavar="DIR", help="output folder (chunks in DIR/chunks; resumed if present)")
    p.add_argument("--chunk-size", type=int, default=None, metavar="K",
                   help=f"samples per chunk, a multiple of the device count (default {DEFAULT_CHUNK} per device)")
    p.add_argument("--no-gradients", action="store_true", help="skip the gradient sensitivities")
    p.add_argument("--restart", action="store_true", help="discard chunks of an earlier, different run in DIR")
    p.add_argument("--print-default", action="store_true", help="print the built-in tolerance file and exit")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    """``fcsjax montecarlo``: returns the exit status (errors raise ValueError / OSError / RuntimeError)."""
    if args.print_default:
        sys.stdout.write(DEFAULT_TOLERANCES_TOML)
        return 0
    if args.n is None or args.out is None:
        raise MonteCarloError("montecarlo: --n and --out are required")
    if args.n < 1:
        raise MonteCarloError(f"--n {args.n}: at least one sample")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise OSError(f"cannot write {args.out}: it exists and is not a folder")
    if not out.resolve().parent.is_dir():
        raise OSError(f"cannot write {args.out}: folder {str(out.resolve().parent)!r} does not exist")
    spec = load_tolerances(args.tolerances)
    spec.scenario(args.scenario)
    try:
        from .cli import enable_compilation_cache

        enable_compilation_cache()
    except ImportError:  # pragma: no cover
        pass
    jax = _jax()
    print(f"fcsjax: montecarlo: {spec.source}: {len(spec.variables)} variables, {args.n} samples "
          f"({spec.method}, seed {spec.seed}), scenario {args.scenario}, {len(jax.devices())} device(s)", flush=True)
    res = run_montecarlo(spec, args.n, args.scenario, out, chunk_size=args.chunk_size,
                         gradients=not args.no_gradients, restart=args.restart)
    if jax.process_index() == 0:
        names = write_results(res, out)
    else:  # pragma: no cover
        names = []
    s = res["summary"]
    pk, rms = s["force_fight_peak_N"], s["force_fight_rms_N"]

    def kn(x):
        return "n/a" if x is None else f"{x / 1e3:.2f}"

    print(f"fcsjax: montecarlo: force fight peak p50 {kn(pk['p50'])} kN, p99 {kn(pk['p99'])} kN, max {kn(pk['max'])} "
          f"kN; RMS p50 {kn(rms['p50'])} kN; {s['failed']} of {s['n']} failed; {s['wall_s']:.1f} s")
    if s["sensitivity"]:
        top = ", ".join(f"{r['path']} {100 * r['share']:.0f} %" for r in s["sensitivity"][:3])
        print(f"fcsjax: montecarlo: drivers: {top}")
    print(f"fcsjax: wrote {out}/{', '.join(names)}")
    return 0
