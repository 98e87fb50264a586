"""Track files: one unit's in-service records, the parameters to track, their prior and drift.

A track file (TOML; every dimensional value with its unit)::

    [track]
    description = "SN0004 in service"
    prior = "fleet.json"        # fcsjax fit-fleet's fleet.json or population.toml, or a unit's fit.json
    false_alarm = 0.01          # per record and parameter

    [parameters."actuator.fluid.bulk_modulus"]
    drift = "random_walk"       # or "constant"
    rate = "3 %"                # per flight: of the value (lognormal) or in the parameter's unit (normal)
    lower_limit = "0.9 GPa"     # optional: an alarm once the estimate is below it with confidence

    [parameters."actuator.cylinder.internal_leak_area"]
    drift = "trend"             # moves at a rate the filter estimates (and a random walk of `rate`)
    trend = "2 %"               # the rate's prior spread, per flight; trend_change: its change a flight
    upper_limit = "1.5e-7 m^2"
    horizon = 20                # flights: an alarm once the limit is forecast within them with confidence

    [parameters."actuator.fluid.air_fraction"]   # one the prior file does not name: its own prior
    prior = { distribution = "lognormal", median = "0.001", log_std = 1.5 }   # or normal: mean, std
    drift = "random_walk"
    rate = "50 %"
    upper_limit = "0.05"

    [record]                    # how each record is read: an experiment file's [[experiment]] table
    rig = "single-actuator-closed-loop"
    inputs = { theta_cmd = "xp_cmd" }
    fit = { xp_1 = "2 %" }

    [[records]]                 # in flight order
    csv = "flight_001.csv"
    flight = 1

A parameter's own ``prior`` takes the place of the prior file's entry for it; ``[track] prior`` may be
left out where every tracked parameter states its own. Each record is read as ``fcsjax fit`` reads an experiment (:func:`identification.experiment.from_table`),
so its CSV, channels, inputs and overrides are checked the same way; every error is one line naming
the file and the key (:class:`TrackError`), before anything compiles.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

from identification.fleet import from_z, to_z
from identification.track.filter import Drift

DISTRIBUTIONS = ("normal", "lognormal")


class TrackError(ValueError):
    """A bad track file, prior or record (one line)."""


@dataclasses.dataclass(frozen=True)
class Tracked:
    """A tracked parameter: its ``path``, ``distribution`` (its ``z`` is the log of a lognormal one),
    prior ``centre`` and ``spread`` in ``z``, ``drift`` per flight (in ``z``), optional limits (SI),
    its SI ``unit``, and for a trend the ``horizon`` (flights) of its forecast alarm."""

    path: str
    distribution: str
    centre: float
    spread: float
    drift: Drift
    lower_limit: float | None
    upper_limit: float | None
    unit: str
    horizon: float | None = None  # flights: a trend parameter's forecast against its limits

    def to_z(self, x):
        return to_z(x, self.distribution)

    def from_z(self, z):
        return from_z(z, self.distribution)


@dataclasses.dataclass(frozen=True)
class Record:
    flight: float
    csv: str
    experiments: tuple  # identification.fit.Experiment, as the record's experiment table reads


@dataclasses.dataclass(frozen=True)
class Track:
    source: str
    description: str
    prior: str
    false_alarm: float
    parameters: tuple  # Tracked
    records: tuple  # Record, in flight order


def _population_toml(r, path: Path, where: str) -> dict:
    """The prior of a ``population.toml`` (``fcsjax fit-fleet``'s tolerance file for the Monte Carlo, read
    as ``fcsjax montecarlo`` reads it): each parameter's nominal and spread, normal or lognormal, named
    as the single actuator's tree names it (``actuator.x`` for the plant's ``actuator_1.x``)."""
    from fcsjax.montecarlo.spec import ToleranceError, load_tolerances

    try:
        spec = load_tolerances(path)
    except ToleranceError as e:
        raise r.error(where, str(e)) from None
    out = {}
    for v in spec.variables:
        if v.distribution not in DISTRIBUTIONS:
            raise r.error(where, f"{path}: {v.name}: a {v.distribution} tolerance is no prior here "
                                 f"(normal or lognormal)")
        name = v.name
        if name.startswith(("actuator_1.", "actuator_2.")):
            name = "actuator." + name.split(".", 1)[1]  # each actuator drawn alike: one unit's prior
        if v.distribution == "lognormal":
            entry = ("lognormal", float(v.nominal), ("z", float(v.spread)), v.unit)
        else:
            entry = ("normal", float(v.nominal), ("si", float(v.sd)), v.unit)
        out.setdefault(name, entry)
    return out


def _prior(r, path: Path, where: str) -> dict:
    """path -> (distribution or None, centre in SI, spread: (kind, value), SI unit) from a fleet.json,
    a population.toml or a fit.json."""
    if path.suffix == ".toml" and path.is_file():
        return _population_toml(r, path, where)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise r.error(where, f"no such file {str(path)!r}") from None
    except (OSError, ValueError) as e:
        raise r.error(where, f"{path}: not a JSON file ({' '.join(str(e).split())})") from None
    out = {}
    if isinstance(doc, dict) and isinstance(doc.get("population"), dict):  # fcsjax fit-fleet's fleet.json
        for p, e in doc["population"].items():
            try:
                if e["distribution"] == "lognormal":
                    out[p] = ("lognormal", float(e["median"]), ("z", float(e["log_std"])), str(e["unit"]))
                else:
                    out[p] = ("normal", float(e["mean"]), ("z", float(e["std"])), str(e["unit"]))
            except (KeyError, TypeError, ValueError):
                raise r.error(where, f"{path}: population.{p}: not a fleet.json population entry") from None
    elif isinstance(doc, dict) and isinstance(doc.get("parameters"), dict):  # fcsjax fit's fit.json
        for p, e in doc["parameters"].items():
            try:
                out[p] = (None, float(e["estimate"]), ("si", float(e["std_error"])), str(e["unit"]))
            except (KeyError, TypeError, ValueError):
                raise r.error(where, f"{path}: parameters.{p}: not a fit.json parameter entry") from None
    else:
        raise r.error(where, f"{path}: neither a fleet.json (population) nor a fit.json (parameters)")
    return out


def load_track(path) -> Track:
    """A track file; TrackError (one line) where anything is wrong (a record's own errors are its
    experiment reader's, prefixed with the record)."""
    import tomllib

    from fcsjax.files import toml as toml_files
    from identification.experiment import ExperimentError, from_table

    path = Path(path)
    text = toml_files.read_text(path, TrackError, "a track file")
    r = toml_files.Reader(str(path), TrackError)
    try:
        doc = toml_files.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise TrackError(f"{path}: malformed TOML: {' '.join(str(e).split())}") from None
    r.table("", doc, ("track", "parameters", "record", "records"), ("track", "parameters", "record", "records"))
    head = r.table("track", doc["track"], ("description", "prior", "false_alarm"))
    description = r.string("track.description", head.get("description", ""))
    false_alarm = r.fraction("track.false_alarm", head.get("false_alarm", 0.01))
    template = r.table("record", doc["record"], tuple(k for k in doc["record"] if k not in ("csv", "name")))
    raw_params = r.table("parameters", doc["parameters"], tuple(doc["parameters"]))
    if not raw_params:
        raise r.error("parameters", 'nothing to track: add [parameters."path"] tables')
    own = {p for p, spec in raw_params.items() if isinstance(spec, dict) and "prior" in spec}
    if "prior" in head:
        prior_file = Path(r.string("track.prior", head["prior"]))
        prior_file = prior_file if prior_file.is_absolute() else path.parent / prior_file
        prior = _prior(r, prior_file, "track.prior")
    elif set(raw_params) - own:
        missing = ", ".join(sorted(set(raw_params) - own))
        raise r.error("track.prior", f"missing (required): the prior file, or a prior table for {missing}")
    else:
        prior_file, prior = None, {}
    entries = doc["records"]
    if not isinstance(entries, list) or not all(isinstance(e, dict) for e in entries) or not entries:
        raise r.error("records", "expected [[records]] tables (an array of tables), one per record")
    tracked_specs = []
    for p, spec in raw_params.items():
        key = f'parameters."{p}"'
        if not isinstance(spec, dict):
            raise r.error(key, 'expected a table (quote a dotted path: [parameters."actuator.x.y"])')
        r.table(key, spec, ("drift", "rate", "lower_limit", "upper_limit", "distribution", "prior", "trend",
                            "trend_change", "horizon"), ("drift",))
        if "prior" in spec:
            if "distribution" in spec:
                raise r.error(f"{key}.distribution", "give the distribution in its prior table")
            prior[p] = _own_prior(r, f"{key}.prior", spec["prior"], p, template)
        elif p not in prior:
            raise r.error(key, f"the prior {prior_file} does not name {p} (it has {', '.join(sorted(prior)) or 'none'}): "
                               "give it a prior table of its own")
        tracked_specs.append((p, spec))
    records, flights = [], []
    for k, e in enumerate(entries):
        where = f"records[{k + 1}]"
        r.table(where, e, ("csv", "flight"), ("csv", "flight"))
        flight = r.number(f"{where}.flight", e["flight"])
        if flights and not flight > flights[-1]:
            raise r.error(f"{where}.flight", f"{flight!r} is not after the record before it ({flights[-1]!r}): "
                                             "records must be in flight order")
        flights.append(flight)
        csv = r.string(f"{where}.csv", e["csv"])
        table = {"parameters": {}, "experiment": [dict(template, csv=csv, name=f"flight_{flight:g}")]}
        for p, _ in tracked_specs:  # the record's fitted parameters, only so that its reader checks the paths
            _, centre, _, unit = prior[p]
            lo, hi = (centre / 10, centre * 10) if centre > 0 else (centre - 1, centre + 1)
            table["parameters"][p] = {"initial": f"{centre!r} {unit}", "lower": f"{lo!r} {unit}",
                                      "upper": f"{hi!r} {unit}"}
        try:
            setup = from_table(table, f"{path}: {where}", path.parent)
        except ExperimentError as err:
            raise TrackError(str(err)) from None
        records.append(Record(flight=float(flight), csv=csv, experiments=tuple(setup.experiments)))
    params = []
    for p, spec in tracked_specs:
        key = f'parameters."{p}"'
        dist, centre, (kind, spread), unit = prior[p]
        if "distribution" in spec:
            dist = r.string(f"{key}.distribution", spec["distribution"], DISTRIBUTIONS)
        if dist is None:
            dist = "lognormal" if centre > 0 else "normal"
        if dist == "lognormal" and not centre > 0:
            raise r.error(key, f"lognormal needs a positive prior centre, the prior has {centre:g}")
        centre_z = math.log(centre) if dist == "lognormal" else centre
        spread_z = spread if kind == "z" else (spread / centre if dist == "lognormal" else spread)
        if not (math.isfinite(spread_z) and spread_z > 0):
            raise r.error("track.prior", f"{p}: the prior's spread {spread_z!r} is not a positive number")
        kind_d = r.string(f"{key}.drift", spec["drift"], ("random_walk", "constant", "trend"))

        def per_flight(name, optional=False):
            if optional and name not in spec:
                return 0.0
            raw = r.get(spec, name, key)
            return _percent(r, f"{key}.{name}", raw) if dist == "lognormal" else r.quantity(f"{key}.{name}", raw, unit)

        rate, trend, trend_change = 0.0, 0.0, 0.0
        if kind_d == "random_walk":
            rate = per_flight("rate")
        elif kind_d == "trend":
            rate = per_flight("rate", optional=True)
            trend = per_flight("trend")
            trend_change = per_flight("trend_change", optional=True)
            if not trend > 0:
                raise r.error(f"{key}.trend", "the trend's prior spread must be above 0")
        elif "rate" in spec:
            raise r.error(f"{key}.rate", "a constant parameter has no drift rate")
        for name in ("trend", "trend_change", "horizon"):
            if name in spec and kind_d != "trend":
                raise r.error(f"{key}.{name}", 'only a drift = "trend" parameter has it')
        limits = {}
        for side in ("lower_limit", "upper_limit"):
            if side in spec:
                v = r.quantity(f"{key}.{side}", spec[side], unit)
                if dist == "lognormal" and not v > 0:
                    raise r.error(f"{key}.{side}", "a lognormal parameter's limit must be positive")
                limits[side] = v
        horizon = None
        if "horizon" in spec:
            horizon = float(r.number(f"{key}.horizon", spec["horizon"], positive=True))
            if not limits:
                raise r.error(f"{key}.horizon", "a forecast needs a lower_limit or upper_limit to forecast against")
        params.append(Tracked(path=p, distribution=dist, centre=centre_z, spread=spread_z,
                              drift=Drift(kind_d, rate, trend, trend_change), lower_limit=limits.get("lower_limit"),
                              upper_limit=limits.get("upper_limit"), unit=unit, horizon=horizon))
    return Track(source=str(path), description=description, prior="" if prior_file is None else str(prior_file),
                 false_alarm=false_alarm,
                 parameters=tuple(params), records=tuple(records))


def _own_prior(r, key: str, raw, path: str, template: dict) -> tuple:
    """A tracked parameter's own prior (the prior file's entry's form): ``{ distribution = "lognormal",
    median = ..., log_std = ... }`` or ``{ distribution = "normal", mean = ..., std = ... }``, values in
    the parameter's unit."""
    from identification.experiment import ExperimentParameterError, parameter_unit

    if not isinstance(raw, dict):
        raise r.error(key, 'expected a table like { distribution = "lognormal", median = "1.2 GPa", log_std = 0.1 }')
    dist = r.string(f"{key}.distribution", r.get(raw, "distribution", key), DISTRIBUTIONS)
    rig = template.get("rig")
    try:
        unit = parameter_unit(rig if isinstance(rig, str) else "", path)
    except ExperimentParameterError as e:
        raise r.error(key, str(e)) from None
    if dist == "lognormal":
        r.table(key, raw, ("distribution", "median", "log_std"), ("distribution", "median", "log_std"))
        median = r.quantity(f"{key}.median", raw["median"], unit)
        if not median > 0:
            raise r.error(f"{key}.median", "a lognormal prior's median must be positive")
        return "lognormal", median, ("z", float(r.number(f"{key}.log_std", raw["log_std"], positive=True))), unit
    r.table(key, raw, ("distribution", "mean", "std"), ("distribution", "mean", "std"))
    std = r.quantity(f"{key}.std", raw["std"], unit)
    if not std > 0:
        raise r.error(f"{key}.std", "a prior's std must be positive")
    return "normal", r.quantity(f"{key}.mean", raw["mean"], unit), ("si", std), unit


def _percent(r, key: str, raw) -> float:
    """A relative rate per flight, ``"3 %"`` (as a fraction; the change of the log)."""
    if not (isinstance(raw, str) and raw.strip().endswith("%")):
        raise r.error(key, f"expected a percentage per flight like \"3 %\" (a lognormal parameter's drift is "
                           f"relative), got {raw!r}")
    try:
        v = float(raw.strip()[:-1])
    except ValueError:
        raise r.error(key, f"expected a percentage like \"3 %\", got {raw!r}") from None
    if not (math.isfinite(v) and v >= 0):
        raise r.error(key, f"{raw!r}: a finite percentage >= 0")
    return v / 100.0
