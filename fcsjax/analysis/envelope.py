"""The operating envelope: does the model solve, and how does it behave, over the fluid and the supply?

A map over effective bulk modulus x entrained air x supply pressure (both actuators alike), where each
point runs
- the closed-loop +15 deg step (the paper's Fig. 4-2 case) with actuator 1's LVDT rigged 0.1 mm off
  (a typical rigging tolerance, so that the pair fights), from which the 2 % settling time and the
  force-fight peak are read; and
- an open-loop sweep of the single-actuator rig, a 2 mA current chirp from 1 to 100 Hz, sampled at
  1 kHz.
Every point of a map is one batch: one vmapped program per experiment, compiled once.

``python benchmarks/envelope.py --out DIR`` writes the full map (``envelope.json``, ``envelope.png``);
``tests/test_envelope.py`` runs its corners.
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import diffrax
import jax
import jax.numpy as jnp
import numpy as np

from fcsjax.analysis.response import step_metrics
from fcsjax.files.cache import jit
from fcsjax.physics import units
from fcsjax.physics.params import Params, as_arrays, replace, stack
from fcsjax.physics.signals import Chirp, Step
from fcsjax.physics.system import Rig, RigInputs, RigParams
from fcsjax.solve.closed_loop import ClosedLoop, ClosedLoopInputs, samples
from fcsjax.solve.simulate import SolverConfig, simulate_arrays

#: The full map of ``benchmarks/envelope.py``: 5 x 4 x 4 points.
GRID = dict(
    bulk_modulus=(0.2e9, 0.5e9, 1.0e9, 1.4e9, 2.0e9),
    air_fraction=(0.0, 0.02, 0.05, 0.10),
    supply_pressure=tuple(p * units.PSI for p in (500, 1000, 2000, 3000)),
)

STEP_ANGLE = 15.0 * units.DEG
STEP_TIME = 0.05  # s
STEP_DURATION = 1.2  # s: the rate-limited 15 deg take 0.375 s, the paper's settling 0.437 s
LVDT_OFFSET = 0.1e-3  # m, actuator 1 only
SWEEP = Chirp(amplitude=0.002, f0=1.0, f1=100.0, duration=1.0, start=0.0)
SWEEP_RATE = 1000.0  # Hz


def points(grid: dict | None = None) -> list[tuple[float, float, float]]:
    """Every ``(bulk_modulus, air_fraction, supply_pressure)`` of ``grid`` (SI), in row-major order."""
    g = GRID if grid is None else grid
    return list(itertools.product(g["bulk_modulus"], g["air_fraction"], g["supply_pressure"]))


def _fluid_and_supply(tree, prefix: str, beta: float, air: float, supply: float):
    tree = replace(tree, f"{prefix}.fluid.bulk_modulus", beta)
    tree = replace(tree, f"{prefix}.fluid.air_fraction", air)
    return replace(tree, f"{prefix}.supply.pressure", supply)


def pair_params(beta: float, air: float, supply: float, base: Params | None = None) -> Params:
    """The active-active set at one point (both actuators), actuator 1's LVDT :data:`LVDT_OFFSET` off."""
    p = Params() if base is None else base
    for k in ("actuator_1", "actuator_2"):
        p = _fluid_and_supply(p, k, beta, air, supply)
    return replace(p, "actuator_1.lvdt.offset", LVDT_OFFSET)


def rig_params(beta: float, air: float, supply: float, base: RigParams | None = None) -> RigParams:
    return _fluid_and_supply(RigParams() if base is None else base, "actuator", beta, air, supply)


@jit
def _closed_batch(loop, batch, inputs, n, config):
    config = dataclasses.replace(config, batched=True)  # vmapped: W by the sparse LU

    def one(p):
        _, _, out, result, steps, trim_ok = loop.run(p, inputs, n, config)
        return dict(theta_s=out["theta_s"], force_fight=out["force_fight"]), result, steps, trim_ok

    return jax.vmap(one)(batch)


@jit
def _sweep_batch(batch, inputs, ts, config):
    config = dataclasses.replace(config, batched=True)  # vmapped: W by the sparse LU
    return jax.vmap(lambda p: simulate_arrays(Rig(), p, inputs, ts, None, config))(batch)


def closed_loop_step(pts, config: SolverConfig = SolverConfig()) -> dict:
    """The closed-loop +15 deg step at every point: per point ``ok`` (solved), ``trim_ok``, ``steps``,
    ``settling_s`` (2 % band, from the command step; NaN where the response does not settle within the
    record or ends more than 2 % off the command: below about 1000 psi the mode valves drop to damped
    and the surface does not follow),
    ``force_fight_peak_N`` and ``final_error_deg``."""
    loop = ClosedLoop()
    n = samples(loop, STEP_DURATION)
    batch = stack([as_arrays(pair_params(*pt)) for pt in pts])
    inputs = as_arrays(ClosedLoopInputs(theta_cmd=Step(STEP_TIME, STEP_ANGLE)))
    out, result, steps, trim_ok = _closed_batch(loop, batch, inputs, n, config)
    ts = np.arange(n) * loop.period
    theta = np.rad2deg(np.asarray(out["theta_s"]))
    ff = np.asarray(out["force_fight"])
    # Solved: the run completed with finite outputs. Where the trim has no solution (a pair rigged
    # apart whose mode valves are part open at a low supply cannot hold its static fight within the
    # integrators' clamp) the run starts from the trim's initial guess instead, and says so.
    ok = np.asarray(result == diffrax.RESULTS.successful) & np.all(np.isfinite(theta), axis=1)
    settling, final_error = [], []
    for i in range(len(pts)):
        final_error.append(float(theta[i, -1] - math.degrees(STEP_ANGLE)) if ok[i] else math.nan)
        reached = ok[i] and abs(final_error[-1]) <= 0.02 * math.degrees(STEP_ANGLE)
        try:
            m = step_metrics(ts, theta[i], t_step=STEP_TIME, command=math.degrees(STEP_ANGLE))
            settling.append(float(m.ts_s) if reached else math.nan)
        except ValueError:  # no rise to 90 % or no settling within the record (a damped actuator)
            settling.append(math.nan)
    return dict(ok=ok, trim_ok=np.asarray(trim_ok), steps=np.asarray(steps), settling_s=np.asarray(settling),
                force_fight_peak_N=np.where(ok, np.max(np.abs(ff), axis=1), np.nan),
                final_error_deg=np.asarray(final_error))


def open_loop_sweep(pts, config: SolverConfig = SolverConfig()) -> dict:
    """The rig's 1-100 Hz current chirp sampled at 1 kHz at every point: per point ``ok``, ``steps``
    and ``ram_peak_mm`` (the ram's largest excursion from its start)."""
    ts = jnp.arange(int(SWEEP.duration * SWEEP_RATE) + 1) / SWEEP_RATE
    batch = stack([as_arrays(rig_params(*pt)) for pt in pts])
    tr = _sweep_batch(batch, as_arrays(RigInputs(current=SWEEP)), ts, config)
    xp = np.asarray(tr.outputs["xp_1"])
    ok = np.asarray(tr.ok) & np.all(np.isfinite(xp), axis=1)
    return dict(ok=ok, steps=np.asarray(tr.num_steps),
                ram_peak_mm=np.where(ok, 1e3 * np.max(np.abs(xp - xp[:, :1]), axis=1), np.nan))


def run(grid: dict | None = None, config: SolverConfig = SolverConfig()) -> dict:
    """Both experiments over the map: ``points`` and, per experiment, its per-point arrays."""
    pts = points(grid)
    return dict(points=np.asarray(pts), step=closed_loop_step(pts, config), sweep=open_loop_sweep(pts, config))
