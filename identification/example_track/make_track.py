"""Make the in-service example: unit SN0004 of the example fleet flown over 40 records of a closed-loop
manoeuvre, its entrained air growing from record 25 and its piston's leak area growing slowly from the
first, each record made by ``fcsjax simulate`` (2 % sensor noise); and its no-drift twin.

    python identification/example_track/make_track.py

writes, beside this file, ``flight_NNN.csv`` (the records: the logged columns only) and ``track.toml``
(the track file: the unit's bulk modulus, leak area and entrained air), and the
twin's ``twin/flight_NNN.csv`` and ``twin/track.toml`` (the same unit, nothing drifting);
``truth.json`` holds every record's true values; ``prior.json`` the fleet's population as
``fcsjax fit-fleet`` writes it (its true centres and spreads, from the fleet's ``truth.json``) for the
bulk modulus and the leak; the air, which the fleet's fits did not have, is tracked from a prior of its
own in the track file.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
FLEET = HERE.parent / "example_fleet"
UNIT = "SN0004"
N_RECORDS = 40
ONSET = 25  # the first record with air in the oil
AIR_PER_RECORD = 0.1  # entrained air (volume fraction at atmospheric) added per record from ONSET
AIR_MAX = 0.5
LEAK_PER_RECORD = 0.01  # the leak area's growth per record (relative)
SEED = 39
LOGGED = ("theta_cmd", "external_force", "current_1", "xp_1", "p_a_1", "p_b_1")
TRACKED = ("actuator.fluid.bulk_modulus", "actuator.cylinder.internal_leak_area")


def truth_at(unit: dict, k: int, drifting: bool) -> dict:
    """Record ``k``'s (1-based) true values: the unit's, with its drift where ``drifting``."""
    air = min(AIR_MAX, AIR_PER_RECORD * max(0, k - ONSET + 1)) if drifting else 0.0
    leak = unit["actuator.cylinder.internal_leak_area"] * ((1 + LEAK_PER_RECORD) ** (k - 1) if drifting else 1.0)
    return {"actuator.fluid.bulk_modulus": unit["actuator.fluid.bulk_modulus"],
            "actuator.fluid.air_fraction": air,
            "actuator.cylinder.internal_leak_area": leak,
            "actuator.ehsv.area_gradient": unit["actuator.ehsv.area_gradient"]}


def scenario(k: int, truth: dict, seed: int) -> str:
    return f"""\
[simulation]
description = "flight {k}: a 2 deg command step and back under a 1 kN load, the unit's own lane"
rig = "single-actuator-closed-loop"
line_modes = 1
duration = "0.3 s"
sample_time = "1 ms"

[inputs.theta_cmd]
type = "sequence"
steps = [{{ time = "20 ms", value = "2 deg", ramp = "10 ms" }}, {{ time = "0.17 s", value = "0 deg", ramp = "10 ms" }}]

[inputs]
external_force = "-1 kN"

[parameters.actuator.fluid]
bulk_modulus = "{truth['actuator.fluid.bulk_modulus']!r} Pa"
air_fraction = {truth['actuator.fluid.air_fraction']!r}
[parameters.actuator.cylinder]
internal_leak_area = "{truth['actuator.cylinder.internal_leak_area']!r} m^2"
[parameters.actuator.ehsv]
area_gradient = "{truth['actuator.ehsv.area_gradient']!r} m"
[parameters.load]
stiffness = "2e6 N/m"
mass = "20 kg"

[noise]
seed = {seed}
xp_1 = "2 %"
p_a_1 = "2 %"
p_b_1 = "2 %"
current_1 = "2 %"
"""


def track_toml(description: str, area_gradient: float) -> str:
    records = "\n".join(f'[[records]]\ncsv = "flight_{k:03d}.csv"\nflight = {k}\n' for k in range(1, N_RECORDS + 1))
    return f"""\
# {description} (made by make_track.py; the true values are in truth.json). Run:
#     fcsjax track identification/example_track/track.toml --out track-example
[track]
description = "{description}"
prior = "{'../' if 'twin' in description else ''}prior.json"   # the fleet's population
false_alarm = 0.001   # per record and test: over 40 records at most 4 % for a test on a unit that has not drifted

[parameters."actuator.fluid.bulk_modulus"]
drift = "random_walk"
rate = "2 %"
lower_limit = "1.2 GPa"

# Seal wear: the leak moves at a rate the filter estimates, so that it can forecast the limit.
[parameters."actuator.cylinder.internal_leak_area"]
drift = "trend"
trend = "2 %"     # the rate's prior spread, per flight
rate = "0.5 %"    # and a random walk about the trend
upper_limit = "1.5e-7 m^2"
horizon = 50      # flights: an alarm once the limit is forecast within them

# The fleet's fits took the oil as bled (no air): the air's prior is an engineering one, 0.1 % free air
# at atmospheric pressure within a factor of 4.5 (one standard deviation: log_std 1.5); air can come in fast (50 % a flight).
[parameters."actuator.fluid.air_fraction"]
prior = {{ distribution = "lognormal", median = "0.001", log_std = 1.5 }}
drift = "random_walk"
rate = "50 %"
upper_limit = "0.02"

[record]
rig = "single-actuator-closed-loop"
line_modes = 1
interpolation = "linear"
# The records' solves at 1e-4: the estimates those at the default 1e-6 give (within 0.03 standard errors), in half the time
# (docs/identification.md, tracking).
solver = {{ rtol = 1e-4, atol = 1e-4 }}
inputs = {{ theta_cmd = "theta_cmd", external_force = "external_force" }}
fit = {{ xp_1 = "2 %", p_a_1 = "2 %", p_b_1 = "2 %", current_1 = "2 %" }}
[record.parameters]
actuator.ehsv.area_gradient = "{area_gradient!r} m"   # the unit's, from its bench fit
load.stiffness = "2e6 N/m"
load.mass = "20 kg"

{records}"""


def main() -> int:
    from fcsjax.files import records
    from fcsjax.scenario import loads as load_scenario  # a scenario from its text, as `fcsjax simulate` reads it

    fleet_truth = json.loads((FLEET / "truth.json").read_text())
    unit = fleet_truth["units"][UNIT]
    prior = {"population": {}}
    for p in TRACKED:
        e = fleet_truth["population"][p]
        prior["population"][p] = ({"distribution": "lognormal", "median": e["centre"], "log_std": e["spread"],
                                   "unit": e["unit"]})
    (HERE / "prior.json").write_text(json.dumps(prior, indent=2) + "\n")
    truths = {"drifting": [], "twin": []}
    for name, folder, drifting in (("drifting", HERE, True), ("twin", HERE / "twin", False)):
        folder.mkdir(exist_ok=True)
        for k in range(1, N_RECORDS + 1):
            truth = truth_at(unit, k, drifting)
            sc = load_scenario(scenario(k, truth, SEED * 1000 + k + (0 if drifting else 500)))
            tr = sc.simulate()
            if not bool(np.all(np.asarray(tr.ok))):
                print(f"flight {k}: the solver failed: {' '.join(tr.message.split())}", file=sys.stderr)
                return 1
            logged = sc.noise.apply({c: np.asarray(tr.outputs[c]) for c in LOGGED})
            records.write_csv(folder / f"flight_{k:03d}.csv", np.asarray(tr.ts), logged)
            truths[name].append(truth)
            print(f"{name} flight {k}", flush=True)
        what = (f"unit {UNIT} in service, its air growing from flight {ONSET} and its leak throughout" if drifting
                else f"unit {UNIT}'s no-drift twin")
        (folder / "track.toml").write_text(track_toml(what, unit["actuator.ehsv.area_gradient"]))
    (HERE / "truth.json").write_text(json.dumps(dict(unit=UNIT, onset=ONSET, **truths), indent=2) + "\n")
    print(f"wrote {N_RECORDS} records and their twin's to {HERE}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
