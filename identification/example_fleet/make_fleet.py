"""Make the example fleet: eight units (serial numbers) of one actuator design, each with its own
true bulk modulus, internal leak area and valve area gradient drawn from a known population, and each
with one bench record made by ``fcsjax simulate`` (2 % sensor noise).

    python identification/example_fleet/make_fleet.py

writes, beside this file, per unit ``SN<k>_bench.toml`` (the scenario that made the record: its
"truth" lines are the unit's true values), ``SN<k>.csv`` (the record: the logged columns only),
``SN<k>.toml`` (the unit's experiment file, started from the design's nominal values), and
``fleet.toml``; ``truth.json`` holds the population and every unit's true values. The population:
bulk modulus lognormal, median 1.3 GPa, 5 % spread; internal leak area lognormal, median 5e-8 m^2,
20 %; area gradient normal, mean 13.5 mm, spread 0.3 mm.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
N_UNITS = 8
SEED = 2026
POPULATION = {
    "actuator.fluid.bulk_modulus": dict(distribution="lognormal", centre=1.3e9, spread=0.05, unit="Pa"),
    "actuator.cylinder.internal_leak_area": dict(distribution="lognormal", centre=5e-8, spread=0.20, unit="m^2"),
    "actuator.ehsv.area_gradient": dict(distribution="normal", centre=13.5e-3, spread=0.3e-3, unit="m"),
}
NOMINAL = {"actuator.fluid.bulk_modulus": ("1.4 GPa", "0.3 GPa", "5 GPa"),
           "actuator.cylinder.internal_leak_area": ("3e-8 m^2", "1e-9 m^2", "1e-6 m^2"),
           "actuator.ehsv.area_gradient": ("13 mm", "2 mm", "60 mm")}
LOGGED = ("current_1", "xp_1", "p_a_1", "p_b_1")


def draw(rng):
    out = {}
    for path, p in POPULATION.items():
        z = rng.standard_normal()
        out[path] = float(p["centre"] * np.exp(p["spread"] * z) if p["distribution"] == "lognormal" else
                          p["centre"] + p["spread"] * z)
    return out


def scenario(serial: str, truth: dict, seed: int) -> str:
    return f"""\
# The bench record of unit {serial} of the example fleet (identification/example_fleet/make_fleet.py).
# Made by make_fleet.py as `fcsjax simulate {serial}_bench.toml --csv <record>` does, keeping the
# logged columns (current_1, xp_1, p_a_1, p_b_1).
# The unit's TRUE values are the three lines marked "truth".
[simulation]
description = "unit {serial}: a 0.8 mA current step and a 5-80 Hz multisine at 3000 psi"
rig = "single-actuator"
line_modes = 1                      # the bench's 2 m hoses
duration = "0.3 s"
sample_time = "1 ms"

[inputs.current_1]                  # a step to hold the load, then a multisine on top
type = "sum"
terms = [{{ type = "sequence", steps = [{{ time = "20 ms", value = "0.8 mA", ramp = "5 ms" }}] }},
         {{ type = "multisine", amplitude = "0.15 mA", f0 = "5 Hz", f1 = "80 Hz", components = 6, start = "0.1 s" }}]

[parameters.actuator.fluid]
bulk_modulus = "{truth['actuator.fluid.bulk_modulus']!r} Pa"            # truth
[parameters.actuator.cylinder]
internal_leak_area = "{truth['actuator.cylinder.internal_leak_area']!r} m^2"     # truth
[parameters.actuator.ehsv]
area_gradient = "{truth['actuator.ehsv.area_gradient']!r} m"           # truth
[parameters.actuator.supply]
pressure = "3000 psi"
line_length = "2 m"
return_line_length = "2 m"
[parameters.load]
stiffness = "2e6 N/m"

[noise]                             # 2 % of each logged channel's peak-to-peak
seed = {seed}
xp_1 = "2 %"
p_a_1 = "2 %"
p_b_1 = "2 %"
"""


def experiment(serial: str) -> str:
    params = "\n".join(f'[parameters."{p}"]\ninitial = "{v[0]}"                 # the design\'s nominal\n'
                       f'lower = "{v[1]}"\nupper = "{v[2]}"\n' for p, v in NOMINAL.items())
    return f"""\
# Unit {serial} of the example fleet: its bench record fitted from the design's nominal values.
[fit]
max_iterations = 30

{params}
[[experiment]]
name = "bench"
csv = "{serial}.csv"
rig = "single-actuator"
line_modes = 1
inputs = {{ current_1 = "current_1" }}
fit = {{ xp_1 = "2 %", p_a_1 = "2 %", p_b_1 = "2 %" }}
[experiment.parameters]
actuator.supply.pressure = "3000 psi"
actuator.supply.line_length = "2 m"
actuator.supply.return_line_length = "2 m"
load.stiffness = "2e6 N/m"
"""


def fleet(serials) -> str:
    units = "\n".join(f'[[unit]]\nserial = "{s}"\nexperiments = "{s}.toml"\n' for s in serials)
    pop = "\n".join(f'[population."{p}"]\ndistribution = "{v["distribution"]}"\n' for p, v in POPULATION.items())
    return f"""\
# The example fleet: eight units of one actuator design on the bench (made by make_fleet.py; their
# true values are in truth.json). Run:
#     fcsjax fit-fleet identification/example_fleet/fleet.toml --out fleet-example
[fleet]
description = "eight units of one actuator: bulk modulus, internal leakage and valve area gradient"

{pop}
{units}"""


def main() -> int:
    from fcsjax.files import records
    from fcsjax.scenario import load_scenario

    rng = np.random.default_rng(SEED)
    serials, truths = [], {}
    for k in range(1, N_UNITS + 1):
        serial = f"SN{k:04d}"
        truth = draw(rng)
        bench = HERE / f"{serial}_bench.toml"
        bench.write_text(scenario(serial, truth, SEED + k))
        sc = load_scenario(bench)  # as `fcsjax simulate` runs it: the motion, then the sensors' noise
        tr = sc.simulate()
        if not bool(np.all(np.asarray(tr.ok))):
            print(f"{bench}: the solver failed: {' '.join(tr.message.split())}", file=sys.stderr)
            return 1
        logged = sc.noise.apply({c: np.asarray(tr.outputs[c]) for c in LOGGED})
        records.write_csv(HERE / f"{serial}.csv", np.asarray(tr.ts), logged)
        (HERE / f"{serial}.toml").write_text(experiment(serial))
        serials.append(serial)
        truths[serial] = truth
    (HERE / "fleet.toml").write_text(fleet(serials))
    (HERE / "truth.json").write_text(json.dumps(dict(population=POPULATION, units=truths), indent=2) + "\n")
    print(f"wrote {N_UNITS} units to {HERE}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
