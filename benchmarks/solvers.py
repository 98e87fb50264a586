"""fcsjax's two Rosenbrock solvers side by side: steps, error and time on the closed loop and on the rig.

    python benchmarks/solvers.py --json PATH

Why ``SolverConfig(solver="auto")`` steps the sampled closed loop with Rodas3 and differentiates with the
W-method ROS34PW2, which it also takes for open-loop solves (docs/model.md, Numerics). For each of ``rodas3`` and ``ros34pw2``:
- ``closed_loop``: the paper's +15 deg closed-loop step (:func:`fcsjax.paper.step_case`, 1.5 s, both
  lanes at 1 kHz, rtol = atol = 1e-5): ``steps``, ``time_s`` (compiled, median of 3), ``err_theta_deg``
  (max |surface angle - reference|) and ``err_force_fight_n`` against Rodas3 at rtol = atol = 1e-9;
- ``rig``: the peer benchmark's step record (:func:`benchmarks.peers.rig_case`: the single-actuator rig,
  a 4 mA current step, 1 s at 1 kHz) at rtol = atol 1e-5, 1e-6, 1e-7: ``steps``, ``time_s``,
  ``err_xp`` (max |x_p - reference| over the full stroke) against Rodas3 at 1e-10.
The derivatives' costs are in benchmarks/peers.py (``--solver``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

import fcsjax  # noqa: F401  (float64)
from fcsjax.paper.job import CONFIG, step_case
from fcsjax.physics.params import Params
from fcsjax.solve.simulate import SolverConfig, simulate_arrays

sys.path.insert(0, str(Path(__file__).resolve().parent))
import peers

SOLVERS = ("rodas3", "ros34pw2")


def closed_loop(res):
    params = Params()
    ref, _ = step_case(params, 15.0, config=dataclasses.replace(CONFIG, solver="rodas3", rtol=1e-9, atol=1e-9,
                                                                max_steps_per_sample=4096))
    th_ref = np.rad2deg(np.asarray(ref.outputs["theta_s"]))
    ff_ref = np.asarray(ref.outputs["force_fight"])
    for s in SOLVERS:
        cfg = dataclasses.replace(CONFIG, solver=s)
        tr, _ = step_case(params, 15.0, config=cfg)
        t = peers._timed(lambda cfg=cfg: step_case(params, 15.0, config=cfg)[0].outputs["theta_s"], repeats=3)
        th = np.rad2deg(np.asarray(tr.outputs["theta_s"]))
        ff = np.asarray(tr.outputs["force_fight"])
        res[s]["closed_loop"] = {"steps": int(tr.num_steps), "time_s": t, "err_theta_deg": float(np.abs(th - th_ref).max()),
                                  "err_force_fight_n": float(np.abs(ff - ff_ref).max())}
        print(f"closed loop, {s}: {int(tr.num_steps)} steps, {t * 1e3:.0f} ms, "
              f"error {res[s]['closed_loop']['err_theta_deg']:.2e} deg")


def rig(res):
    system, params, inputs, ts = peers.rig_case()
    stroke = 2.0 * float(params.actuator.cylinder.half_stroke)

    def run(s, tol):
        return simulate_arrays(system, params, inputs, ts, None,
                               SolverConfig(solver=s, rtol=tol, atol=tol, max_steps=400_000))

    ref = np.asarray(run("rodas3", 1e-10).outputs["xp_1"])
    for s in SOLVERS:
        res[s]["rig"] = {}
        for tol in (1e-5, 1e-6, 1e-7):
            tr = run(s, tol)
            t = peers._timed(lambda s=s, tol=tol: run(s, tol).outputs["xp_1"], repeats=5)
            err = float(np.abs(np.asarray(tr.outputs["xp_1"]) - ref).max()) / stroke
            res[s]["rig"][f"{tol:g}"] = {"steps": int(tr.num_steps), "time_s": t, "err_xp": err}
            print(f"rig, {s}, tol {tol:g}: {int(tr.num_steps)} steps, {t * 1e3:.1f} ms, error {err:.2e} of the stroke")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", help="write the figures to this JSON file")
    args = ap.parse_args(argv)
    res = {s: {} for s in SOLVERS}
    closed_loop(res)
    rig(res)
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
