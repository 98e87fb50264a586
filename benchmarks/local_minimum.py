"""The fit from a poor start on records whose cost has several minima (issue 35): a single-actuator
rig with 3 m hoses (three quarter-wave modes per line, the first near 85 Hz at the true 0.93 GPa),
a 5-150 Hz multisine at 2500 psi and a current-step programme at 3000 psi, 0.5 s each at 1 kHz, 0.5 %
noise, fitted from 0.5x the bulk modulus, 1.49x the leak area and 0.6x the area gradient.

    python benchmarks/local_minimum.py [--keep DIR]

makes the records with ``fcsjax simulate`` (the scenario files below), runs ``fcsjax fit`` on them
cold (a fresh process, no compilation cache) and prints its wall time, the bulk modulus it reached
against the truth, the status and what the global step did. Run it with ``PYTHONPATH`` at another
checkout to time that code on the same records.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

TRUTH_BULK_MODULUS = 0.93e9  # Pa; the leak area and the area gradient are the defaults (4e-8 m^2, 15 mm)

_BENCH = """\
[parameters.actuator.fluid]
bulk_modulus = "0.93 GPa"            # truth
[parameters.actuator.supply]
pressure = "{psi} psi"
line_length = "3 m"
return_line_length = "3 m"
[parameters.load]
stiffness = "2e6 N/m"

[noise]
seed = {seed}
xp_1 = "0.5 %"
p_a_1 = "0.5 %"
p_b_1 = "0.5 %"
"""

MULTISINE = """\
[simulation]
description = "multisine at 2500 psi"
rig = "single-actuator"
duration = "0.5 s"
sample_time = "1 ms"

[inputs.current_1]
type = "sum"
terms = [{ type = "sequence", steps = [{ time = "20 ms", value = "0.6 mA", ramp = "5 ms" }] },
         { type = "multisine", amplitude = "0.2 mA", f0 = "5 Hz", f1 = "150 Hz", components = 8, start = "0.05 s" }]

""" + _BENCH.format(psi=2500, seed=11)

STEPS = """\
[simulation]
description = "current steps at 3000 psi"
rig = "single-actuator"
duration = "0.5 s"
sample_time = "1 ms"

[inputs.current_1]
type = "sequence"
steps = [{ time = "50.5 ms", value = "1 mA" }, { time = "150.5 ms", value = "-0.5 mA" },
         { time = "250.5 ms", value = "1.5 mA" }, { time = "350.5 ms", value = "0 mA" }]

""" + _BENCH.format(psi=3000, seed=12)

_EXPERIMENT = """\
[[experiment]]
name = "{name}"
csv = "{name}.csv"
rig = "single-actuator"
inputs = {{ current_1 = "current_1" }}{interpolation}
fit = {{ xp_1 = "0.5 %", p_a_1 = "0.5 %", p_b_1 = "0.5 %" }}
[experiment.parameters]
actuator.supply.pressure = "{psi} psi"
actuator.supply.line_length = "3 m"
actuator.supply.return_line_length = "3 m"
load.stiffness = "2e6 N/m"
"""

EXPERIMENT = """\
[fit]
method = "lm"
max_iterations = 30

[parameters."actuator.fluid.bulk_modulus"]
initial = "0.465 GPa"
lower = "0.2 GPa"
upper = "5 GPa"

[parameters."actuator.cylinder.internal_leak_area"]
initial = "5.96e-8 m^2"
lower = "1e-9 m^2"
upper = "1e-6 m^2"

[parameters."actuator.ehsv.area_gradient"]
initial = "9 mm"
lower = "2 mm"
upper = "60 mm"

""" + _EXPERIMENT.format(name="ms_2500", psi=2500, interpolation="") + "\n" + _EXPERIMENT.format(
    name="steps_3000", psi=3000, interpolation='\ninterpolation = "linear"')


def fcsjax(*args, cwd: Path) -> float:
    env = dict(os.environ, FCSJAX_CACHE_DIR="")
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "fcsjax", *args], cwd=cwd, env=env, capture_output=True, text=True)
    if p.returncode != 0:
        raise SystemExit(f"fcsjax {' '.join(args)}: exit {p.returncode}: {p.stderr.strip()[-500:]}")
    return time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--keep", default=None, help="make the records and the fit in this folder and keep them")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(args.keep) if args.keep else Path(tmp)
        d.mkdir(parents=True, exist_ok=True)
        for name, text in (("ms_2500", MULTISINE), ("steps_3000", STEPS)):
            (d / f"{name}.toml").write_text(text)
            fcsjax("simulate", f"{name}.toml", "--csv", f"{name}.csv", cwd=d)
        (d / "experiment.toml").write_text(EXPERIMENT)
        wall = fcsjax("fit", "experiment.toml", "--out", "fit", cwd=d)
        doc = json.loads((d / "fit" / "fit.json").read_text())
    bm = doc["parameters"]["actuator.fluid.bulk_modulus"]["estimate"]
    print(f"fit cold: {wall:.1f} s; bulk modulus {bm / 1e9:.4f} GPa ({bm / TRUTH_BULK_MODULUS:.4f} of the truth); "
          f"status {doc.get('status', 'converged' if doc['converged'] else 'not converged')}; "
          f"residual variance {doc['residual_variance']:.3g}; global step: {doc.get('global_search')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
