"""The paper's Section 4 reproduced: step responses, frequency responses, margins, the EHSV, and beyond.

``run(out)`` is ``fcsjax paper --out DIR``: it simulates every case on the default parameters,
compares each figure with the paper's (the table of ``docs/paper_model.md``) and writes
``metrics.json``, ``report.md`` and the figures. The pieces are functions of their own, for the
notebook and the tests: :func:`step_case`, :func:`sine_sweep`, :func:`frequency_analysis`,
:func:`force_fight`, :func:`failure_case`.

Load cases: the hinge moment steps with the command, at 90 % of ``surface.design_hinge_moment``;
``+`` opposes a positive deflection (an opposing load for the +15 deg step), ``-`` aids it.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from fcsjax import analysis
from fcsjax.files.cache import jit
from fcsjax.files.output import check_output_folder, output_folder, write_json
from fcsjax.physics import units
from fcsjax.physics.params import Params, as_arrays, get, replace
from fcsjax.physics.signals import NEVER, Failures, Sine, Step
from fcsjax.solve.closed_loop import ClosedLoop, ClosedLoopInputs, samples, simulate_closed_loop
from fcsjax.solve.linear import linearise
from fcsjax.solve.simulate import SolverConfig

PSI = units.PSI
DEG = units.DEG

# The closed loop's solver tolerance: against rtol 1e-8 on the 1.5 s +15 deg step, 2e-4 deg of surface,
# 7 N of lug force and 0.2 psi (a tolerance sweep on that step); 1e-6 takes 3.3x the steps for 1e-4 deg.
CONFIG = SolverConfig(rtol=1e-5, atol=1e-5)

T_STEP = 0.1  # s, the command steps here (the loop sits at its trim before)
DURATION = 1.5  # s

# docs/paper_model.md, "Published results": Td, Tr1, Tr2, Tp, Ts (s), Mp (%), Ess (deg), 10-90 % rate (deg/s).
PAPER_STEPS = {
    "step_+15": dict(td_s=0.208, tr1_s=0.061, tr2_s=0.358, tp_s=0.434, ts_s=0.437, mp_percent=2.1, ess_deg=None,
                     rate_deg_s=40.4),
    "step_-25": dict(td_s=0.334, tr1_s=0.084, tr2_s=0.583, tp_s=0.684, ts_s=0.633, mp_percent=1.3, ess_deg=None,
                     rate_deg_s=40.1),
    "step_+15_opposing": dict(td_s=0.230, tr1_s=0.075, tr2_s=0.382, tp_s=0.532, ts_s=0.434, mp_percent=-0.2,
                              ess_deg=0.106, rate_deg_s=None),
    "step_+15_aiding": dict(td_s=0.195, tr1_s=0.055, tr2_s=0.344, tp_s=0.430, ts_s=0.525, mp_percent=3.9,
                            ess_deg=0.109, rate_deg_s=None),
}
PAPER = dict(delay_s=0.022, gain_margin_db=14.37, phase_margin_deg=105.57, bandwidth_hz=8.28,
             ehsv_natural_frequency_hz=79.8)
# The acceptance tolerances of the issue.
TOLERANCE = dict(td_s=0.010, tr1_s=0.010, tr2_s=0.010, tp_s=0.05, ts_s=0.05, mp_percent=1.0, ess_deg=0.03,
                 rate_deg_s=1.0, delay_s=0.005, gain_margin_db=1.5, phase_margin_deg=10.0, bandwidth_hz=0.5,
                 ehsv_natural_frequency_hz=1.0)
# name: (angle deg, load as a fraction of the design hinge moment, + opposing a positive deflection)
CASES = {"step_+15": (15.0, 0.0), "step_-25": (-25.0, 0.0), "step_+15_opposing": (15.0, 0.9),
         "step_+15_aiding": (15.0, -0.9)}
TITLES = {"step_+15": "step 0 -> +15 deg, no load (paper Fig. 4-2)",
          "step_-25": "step 0 -> -25 deg, no load (paper Fig. 4-3)",
          "step_+15_opposing": "step 0 -> +15 deg, opposing hinge moment 90 % of max (paper Fig. 4-4)",
          "step_+15_aiding": "step 0 -> +15 deg, aiding hinge moment 90 % of max (paper Fig. 4-5)"}

# Mismatch of the two actuators for the force-fight analysis: typical acceptance-test spreads.
MISMATCH = {
    "actuator_1.lvdt.offset": (1e-4, "0.1 mm", "LVDT null offset of actuator 1"),
    "actuator_2.ehsv.null_bias": (1e-4, "0.1 mA", "valve null bias of actuator 2 (1 % of rated)"),
    "actuator_2.ehsv.area_gradient": (None, "+10 %", "flow gain of actuator 2's valve 10 % high"),
}


# --------------------------------------------------------------------------------------------------
# Step responses
# --------------------------------------------------------------------------------------------------


def _checked(tr):
    """The trajectory, or a RuntimeError if its solve failed or its start was not a closed-loop trim."""
    tr.check()
    if not bool(np.all(np.asarray(tr.equilibrium_ok))):
        raise RuntimeError("the closed-loop trim did not converge (an integrator beyond its clamp, or no steady state)")
    return tr


def step_inputs(params: Params, angle_deg: float, load_fraction: float) -> ClosedLoopInputs:
    hm = load_fraction * float(params.surface.design_hinge_moment)
    return ClosedLoopInputs(theta_cmd=Step(T_STEP, angle_deg * DEG), hinge_moment=Step(T_STEP, hm))


def step_case(params: Params, angle_deg: float, load_fraction: float = 0.0, *, loop: ClosedLoop | None = None,
              config: SolverConfig = CONFIG, duration: float = DURATION):
    """Closed-loop step of ``angle_deg`` at ``T_STEP`` with a hinge moment step of ``load_fraction`` of the
    design maximum; returns ``(trajectory, StepMetrics)`` (metrics on the surface angle in deg)."""
    tr = _checked(simulate_closed_loop(params, step_inputs(params, angle_deg, load_fraction), duration, loop=loop,
                                       config=config))
    theta = np.rad2deg(np.asarray(tr.outputs["theta_s"]))
    return tr, analysis.step_metrics(np.asarray(tr.ts), theta, t_step=T_STEP, command=angle_deg)


# --------------------------------------------------------------------------------------------------
# Frequency responses
# --------------------------------------------------------------------------------------------------


@jit
def _sweep(loop, params, inputs, n, config):
    def one(inp):
        ts, _, outputs, result, steps, ok = loop.run(params, inp, n, config)
        return outputs, result, ok

    return jax.vmap(one)(inputs)


SWEEP_GROUP = 6
"""Frequencies per vmapped batch of :func:`sine_sweep`. A vmapped closed loop steps until its busiest
sample is done, so the sweep runs in groups of neighbouring frequencies. Measured (2026-12-25, 2
cores, warm, the paper's 12 frequencies 1-100 Hz for 2 s, `python benchmarks/sweep_groups.py`, two
runs): one batch of 12 12.3-13.6 s, batches of 6 9.7-11.5 s, of 4 11.2-13.8 s, of 3 12.7 s, one at a
time 16.1 s; batches of 12, 6, 4 and 3 give the same samples to the bit (one at a time, a program
without a batch, differs in the last bits)."""


def sine_sweep(params: Params, freqs_hz, amplitude_deg: float, duration: float, *, loop: ClosedLoop | None = None,
               config: SolverConfig = CONFIG, outputs=("theta_s",)):
    """Sine commands of ``amplitude_deg`` at each frequency, simulated in vmapped batches of the full
    nonlinear loop for ``duration`` s, neighbouring frequencies together (:data:`SWEEP_GROUP` a batch,
    every batch one compiled program). Returns ``(ts, {output: array (n_freq, n_samples)}, theta_cmd,
    ok)``, the rows in the order of ``freqs_hz``."""
    loop = ClosedLoop() if loop is None else loop
    freqs = np.asarray(freqs_hz, dtype=float)
    nf = freqs.shape[0]
    order = np.argsort(freqs, kind="stable")
    groups = -(-nf // SWEEP_GROUP)
    size = -(-nf // groups)
    padded = np.concatenate([order, np.full(groups * size - nf, order[-1])])  # the last group filled up
    n = samples(loop, duration)
    keys = ("theta_cmd", *outputs)
    rows = {k: [] for k in keys}
    good = []
    for g in range(groups):
        fs = jnp.asarray(freqs[padded[g * size:(g + 1) * size]])
        inputs = ClosedLoopInputs(theta_cmd=Sine(amplitude=amplitude_deg * DEG, frequency=1.0))
        inputs = jax.tree.map(lambda x: jnp.broadcast_to(jnp.asarray(x, dtype=float), (size,)), as_arrays(inputs))
        inputs = eqx.tree_at(lambda i: i.theta_cmd.frequency, inputs, fs)
        out, result, ok = _sweep(loop, as_arrays(params), inputs, n, config)
        for k in keys:
            rows[k].append(np.asarray(out[k]))
        good.append(np.asarray(result._value == 0) & np.asarray(ok))
    back = np.empty(nf, dtype=int)
    back[order] = np.arange(nf)  # row of each frequency in the sorted, padded stack
    stacked = {k: np.concatenate(v)[back] for k, v in rows.items()}
    ts = np.arange(n) * loop.period
    return ts, {k: stacked[k] for k in outputs}, stacked["theta_cmd"], np.concatenate(good)[back]


def fit_window(f_hz: float, duration: float) -> tuple[float, float]:
    """The last whole periods of a record covering at least 40 % of it (the start's transient excluded)."""
    period = 1.0 / f_hz
    cycles = max(1, math.floor(0.4 * duration / period))
    return duration - cycles * period, duration


def sine_responses(ts, y, u, freqs_hz, duration):
    """Complex response of ``y`` to ``u`` per frequency (rows), by sine fits over :func:`fit_window`."""
    return np.array([analysis.frequency_response_from_sines(ts, u[k], y[k], f, window=fit_window(f, duration))
                     for k, f in enumerate(freqs_hz)])


def frequency_analysis(params: Params, f_hz, *, loop: ClosedLoop | None = None) -> dict:
    """Linearised closed loop, loop broken at the currents, margins, bandwidth, EHSV response."""
    lin = linearise(params, loop=loop)
    f = np.asarray(f_hz, dtype=float)
    # The loop broken at lane 1's current with lane 2 closed: what one actuator's loop sees with the
    # other holding the surface, the usual way to give margins per actuator of a redundant surface.
    closed, open_loop = lin.closed_loop(f), lin.loop(f, lane=0)
    mg = analysis.margins(f, open_loop)
    sym = analysis.margins(f, lin.loop(f))
    ehsv = lin.plant(f, "xv_1", lane=0)
    ehsv = ehsv / ehsv[0]
    peak_hz, peak_db = analysis.resonance(f, ehsv)
    return dict(lin=lin, f_hz=f, closed_loop=closed, loop=open_loop, gain_margin_db=mg.gain_margin_db,
                phase_crossover_hz=mg.phase_crossover_hz, phase_margin_deg=mg.phase_margin_deg,
                gain_crossover_hz=mg.gain_crossover_hz, bandwidth_hz=analysis.bandwidth(f, closed),
                symmetric_gain_margin_db=sym.gain_margin_db, symmetric_phase_margin_deg=sym.phase_margin_deg,
                ehsv=dict(f_hz=f, response=ehsv, pilot_hz=lin.pilot_natural_frequency_hz(), peak_hz=peak_hz,
                          peak_db=peak_db))


# --------------------------------------------------------------------------------------------------
# Force fight and failure
# --------------------------------------------------------------------------------------------------


def mismatched(params: Params) -> Params:
    """``params`` with the two actuators mismatched as in :data:`MISMATCH`."""
    for path, (value, _, _) in MISMATCH.items():
        if value is None:  # relative: +10 %
            value = 1.10 * float(get(params, path))
        params = replace(params, path, value)
    return params


def force_fight(params: Params, f_hz, sine_f_hz, amplitude_deg: float, duration: float, *,
                loop: ClosedLoop | None = None) -> dict:
    """Force fight of the mismatched pair: linearised amplitude per deg of command over ``f_hz``, the same
    from nonlinear sine sims at ``sine_f_hz``, and the static force fight at the trim."""
    p = mismatched(params)
    lin = linearise(p, loop=loop)
    linear = np.abs(lin.closed_loop(np.asarray(f_hz, dtype=float), output="force_fight")) * DEG
    ts, out, cmd, ok = sine_sweep(p, sine_f_hz, amplitude_deg, duration, loop=loop, outputs=("force_fight", "theta_s"))
    resp = sine_responses(ts, out["force_fight"], cmd, sine_f_hz, duration)
    static = float(np.mean(out["force_fight"][0, : max(2, int(0.001 * len(ts)))]))
    return dict(f_hz=np.asarray(f_hz), linear_n_per_deg=linear, sine_f_hz=np.asarray(sine_f_hz),
                sine_n_per_deg=np.abs(resp) * DEG, static_n=static, ok=ok,
                mismatch={k: v[1] for k, v in MISMATCH.items()})


def _first(t, mask, t0):
    """The first time (s after ``t0``) where ``mask`` holds, NaN if never."""
    return float(t[np.argmax(mask)] - t0) if np.any(mask) else float("nan")


def failure_case(params: Params, *, loop: ClosedLoop | None = None, duration: float = 2.0,
                 failure_time: float = 0.75, amplitude_deg: float = 5.0, frequency_hz: float = 1.0) -> dict:
    """Hydraulic loss of system 1 at ``failure_time`` during a sine command: actuator 1 goes to damped
    mode, actuator 2 holds the surface. Returns the histories, a summary and
    ``outputs``, all the closed loop's outputs at its samples (SI)."""
    inputs = ClosedLoopInputs(theta_cmd=Sine(amplitude=amplitude_deg * DEG, frequency=frequency_hz),
                              failures=Failures(hydraulic_loss=(failure_time, NEVER)))
    tr = _checked(simulate_closed_loop(params, inputs, duration, loop=loop, config=CONFIG))
    o = {k: np.asarray(v) for k, v in tr.outputs.items()}
    t = np.asarray(tr.ts)
    ref, theta = np.rad2deg(o["theta_ref"]), np.rad2deg(o["theta_s"])
    err = np.abs(ref - theta)
    before, after = t < failure_time, t >= failure_time
    settled = t >= failure_time + 0.5
    summary = {
        "surface_error_before_deg": float(np.max(err[before & (t > 0.25)])),
        "surface_error_after_deg": float(np.max(err[after])),
        "surface_error_settled_deg": float(np.max(err[settled])) if settled.any() else float("nan"),
        "force_1_max_after_n": float(np.max(np.abs(o["force_1"][after]))),
        "force_2_max_after_n": float(np.max(np.abs(o["force_2"][after]))),
        "force_2_max_before_n": float(np.max(np.abs(o["force_2"][before]))),
        "mode_1_final": float(o["mode_1"][-1]),
        "time_to_damped_s": _first(t, after & (o["mode_1"] < 0.1), failure_time),
        # How it gets there: the inlet check valve shuts (its port below the inlet manifold), the
        # mode valve starts to move, and how low the pressure line's port goes (its vapour floor).
        "inlet_check_shut_s": _first(t, after & (o["p_supply_1"] < o["p_inlet_1"]), failure_time),
        "mode_1_moving_s": _first(t, after & (o["mode_1"] < 0.9), failure_time),
        "p_supply_1_min_psi": float(np.min(o["p_supply_1"][after]) / PSI),
        "p_return_1_final_psi": float(o["p_return_1"][-1] / PSI),
    }
    return dict(t=t, reference_deg=ref, theta_deg=theta, force_1=o["force_1"], force_2=o["force_2"],
                p_a_1=o["p_a_1"] / PSI, p_b_1=o["p_b_1"] / PSI, p_a_2=o["p_a_2"] / PSI, p_b_2=o["p_b_2"] / PSI,
                mode_1=o["mode_1"], failure_time=failure_time, summary=summary, outputs=o,
                description=f"hydraulic loss of system 1 at {failure_time:g} s during a {amplitude_deg:g} deg, "
                            f"{frequency_hz:g} Hz sine command")


# --------------------------------------------------------------------------------------------------
# The job
# --------------------------------------------------------------------------------------------------


def _all_ok(ok, freqs, what):
    if not np.all(ok):
        bad = ", ".join(f"{f:g}" for f in np.asarray(freqs)[~np.asarray(ok)])
        raise RuntimeError(f"{what}: the solver or the trim failed at {bad} Hz")


def _check(rows, figure, paper, model, key, unit):
    if paper is None:
        return
    tol = TOLERANCE[key]
    diff = model - paper
    rows.append(dict(figure=figure, paper=paper, model=model, difference=diff, tolerance=tol, unit=unit,
                     ok=bool(abs(diff) <= tol)))


UNITS = dict(td_s="s", tr1_s="s", tr2_s="s", tp_s="s", ts_s="s", mp_percent="%", ess_deg="deg", rate_deg_s="deg/s",
             delay_s="s")


# The models the job can run: the paper's (the defaults, which its figures were calibrated on), or
# with the bench-real blocks of docs/model.md's "Bench options" switched on.
PHYSICS = ("paper", "bench")
BENCH_PHYSICS = ("each pump spins down into its accumulator after a loss; the lines' friction blended across "
                 "laminar, transitional and turbulent flow, their oil modulus at their own pressure, their "
                 "ports' vapour cavities as volumes that collapse; the piston's internal leak the laminar flow "
                 "of its clearance (the same 0.19 L/min at 1000 psi)")


def bench_model(params: Params) -> tuple[Params, ClosedLoop]:
    """``params`` with both pistons' internal leak laminar (``cylinder.laminar_leak`` = 1, at the
    clearance that leaks as the orifice does at 1000 psi), and the closed loop whose plant has every
    bench option on (:data:`BENCH_PHYSICS`). Seal friction stays the paper's viscous one: a Coulomb
    level is a unit's, fitted to its bench (docs/model.md)."""
    from fcsjax.physics.system import ActiveActive
    from fcsjax.solve.closed_loop import HeldPlant

    for k in (1, 2):
        params = replace(params, f"actuator_{k}.cylinder.laminar_leak", 1.0)
    plant = ActiveActive(accumulator=True, line_friction="blended", line_modulus="local", line_cavity="volume")
    return params, ClosedLoop(held=HeldPlant(plant))


def compute(params: Params | None = None, *, quick: bool = False, progress=print, physics: str = "paper",
            loop: ClosedLoop | None = None) -> dict:
    """Every analysis of the paper job; ``quick`` uses fewer frequencies and shorter sine records;
    ``physics`` (:data:`PHYSICS`): the paper's model, or the bench model of :func:`bench_model`;
    ``loop``: another closed loop to run them on (the paper's model's, ``ClosedLoop()``, by default)."""
    params = Params() if params is None else params
    if physics not in PHYSICS:
        raise ValueError(f"physics must be one of {PHYSICS}, not {physics!r}")
    if physics == "bench":
        if loop is not None:
            raise ValueError("physics='bench' builds its own loop: give one or the other")
        params, loop = bench_model(params)
    elif loop is None:
        loop = ClosedLoop()
    results: dict = {"steps": {}, "checks": [], "notes": [], "physics": physics}
    metrics: dict = {}
    n_tasks = 5
    t_job = time.perf_counter()

    def tick(k, what):
        progress(f"[{k}/{n_tasks}] {what} ({time.perf_counter() - t_job:.0f} s)")

    tick(1, "closed-loop steps: +15 deg, -25 deg, +15 deg opposing and aiding")
    for name, (deg, load) in CASES.items():
        tr, m = step_case(params, deg, load, loop=loop)
        md = m.to_dict()
        metrics[name] = {k: md[k] for k in ("td_s", "tr1_s", "tr2_s", "tp_s", "ts_s", "mp_percent", "ess_deg",
                                            "rate_deg_s", "delay_s")}
        t = np.asarray(tr.ts) - T_STEP
        results["steps"][name] = dict(
            title=TITLES[name], t=t, theta_deg=np.rad2deg(np.asarray(tr.outputs["theta_s"])),
            reference_deg=np.rad2deg(np.asarray(tr.outputs["theta_ref"])), command_deg=deg,
            hinge_moment=load * float(params.surface.design_hinge_moment), metrics=md, paper=PAPER_STEPS[name])
        for key, paper in PAPER_STEPS[name].items():
            _check(results["checks"], f"{name} {key}", paper, md[key], key, UNITS[key])
    metrics["delay_s"] = 0.5 * (metrics["step_+15"]["delay_s"] + metrics["step_-25"]["delay_s"])
    for name in ("step_+15", "step_-25"):
        _check(results["checks"], f"{name} delay_s", PAPER["delay_s"], metrics[name]["delay_s"], "delay_s", "s")

    tick(2, "linearised sampled-data loop: margins, bandwidth, EHSV")
    f = np.logspace(-1, math.log10(0.499 * loop.sample_rate), 160 if quick else 400)
    fa = frequency_analysis(params, f, loop=loop)
    for key in ("gain_margin_db", "phase_margin_deg", "bandwidth_hz"):
        metrics[key] = fa[key]
    metrics["phase_crossover_hz"], metrics["gain_crossover_hz"] = fa["phase_crossover_hz"], fa["gain_crossover_hz"]
    metrics["symmetric_gain_margin_db"] = fa["symmetric_gain_margin_db"]  # both lanes broken at once
    metrics["symmetric_phase_margin_deg"] = fa["symmetric_phase_margin_deg"]
    metrics["ehsv_natural_frequency_hz"] = fa["ehsv"]["pilot_hz"]
    metrics["ehsv_peak_hz"], metrics["ehsv_peak_db"] = fa["ehsv"]["peak_hz"], fa["ehsv"]["peak_db"]
    for key, unit in (("gain_margin_db", "dB"), ("phase_margin_deg", "deg"), ("bandwidth_hz", "Hz"),
                      ("ehsv_natural_frequency_hz", "Hz")):
        _check(results["checks"], key, PAPER[key], metrics[key], key, unit)

    tick(3, "nonlinear sine sweep (vmapped over frequencies)")
    amp = 0.05  # deg: below the 40 deg/s rate limit up to 127 Hz
    f_sine = np.array([1.0, 3.0, 8.0, 20.0]) if quick else np.array([1.0, 2.0, 4.0, 6.0, 8.0, 10.0, 15.0, 20.0, 30.0,
                                                                     50.0, 70.0, 100.0])
    dur = 1.0 if quick else 2.0
    ts, out, cmd, ok = sine_sweep(params, f_sine, amp, dur, loop=loop)
    _all_ok(ok, f_sine, "sine sweep")
    sine = sine_responses(ts, out["theta_s"], cmd, f_sine, dur)
    lin_at = fa["lin"].closed_loop(f_sine)
    below = f_sine <= 30.0
    metrics["sine_vs_linear_max_db"] = float(np.max(np.abs(20 * np.log10(np.abs(sine[below] / lin_at[below])))))
    metrics["sine_vs_linear_max_deg"] = float(np.max(np.abs(np.rad2deg(np.angle(sine[below] / lin_at[below])))))
    results["frequency"] = {k: fa[k] for k in ("f_hz", "closed_loop", "loop", "gain_margin_db", "phase_crossover_hz",
                                              "phase_margin_deg", "gain_crossover_hz", "bandwidth_hz")}
    results["frequency"].update(sine_f_hz=f_sine, sine_closed_loop=sine)
    results["ehsv"] = fa["ehsv"]

    tick(4, "force fight of a mismatched pair, 0.1 Hz to 100 Hz")
    ff = force_fight(params, f[f <= 100.0], f_sine, amp, dur, loop=loop)
    _all_ok(ff["ok"], f_sine, "force-fight sine sweep")
    metrics["force_fight_static_n"] = ff["static_n"]
    metrics["force_fight_n_per_deg"] = {f"{fr:g}_hz": float(v) for fr, v in zip(ff["sine_f_hz"], ff["sine_n_per_deg"])}
    results["force_fight"] = ff

    tick(5, "failure case: hydraulic loss of system 1 during a sine command")
    fail = failure_case(params, loop=loop)
    metrics["failure_hydraulic_loss_1"] = fail["summary"]
    results["failure"] = fail

    results["notes"] = _notes(metrics, fa, loop)
    if physics == "bench":
        results["notes"].insert(0, f"The bench model, not the paper's: {BENCH_PHYSICS}. The paper's figures were "
                                   "reproduced with the paper's model (`fcsjax paper` without `--physics`); a figure "
                                   "outside its tolerance here is what the bench physics moves (docs/paper.md).")
    metrics["physics"] = physics
    n_ok = sum(r["ok"] for r in results["checks"])
    metrics["acceptance"] = {r["figure"]: r["ok"] for r in results["checks"]}
    metrics["acceptance_passed"], metrics["acceptance_total"] = n_ok, len(results["checks"])
    metrics["wall_s"] = time.perf_counter() - t_job
    results["metrics"] = metrics
    return results


def _notes(m: dict, fa: dict, loop: ClosedLoop) -> list[str]:
    """What a reader of the report must know to read its figures right."""
    return [
        "Calibration: the lanes' gains (kp, ki, kd, derivative filter), the integrator clamp, the lug stiffness "
        "and the design hinge moment were fitted together, by a Nelder-Mead search on the tolerance-weighted "
        "misses of every figure here, then rounded; each value and its reason is in fcsjax/physics/params.py. Every "
        "other parameter is a physical default of the plant.",
        f"Margins are those of the loop broken at lane 1's valve current with lane 2's loop closed (what one "
        f"actuator's loop sees while the other holds the surface). Broken at both currents at once (the pair's "
        f"symmetric mode) they are GM {m['symmetric_gain_margin_db']:.2f} dB and PM "
        f"{m['symmetric_phase_margin_deg']:.1f} deg; the paper does not say where it broke its loop.",
        f"EHSV: {m['ehsv_natural_frequency_hz']:.2f} Hz is the pilot stage's natural frequency (eq. 9), the "
        f"modulus of the oscillatory eigenvalues of the linearised pilot block (x_v, v_v, P_Lp with the flapper "
        f"held). The whole valve's current-to-spool response peaks lower, at {m['ehsv_peak_hz']:.1f} Hz "
        f"(+{m['ehsv_peak_db']:.1f} dB), because the spool position loop closes around the pilot stage.",
        "Ts of the +15 deg step jumps with Mp across 2 %: below, the response enters the 2 % band on the ramp "
        "(0.38 s); above, it leaves it at the peak and Ts is the re-entry. The paper's Mp of 2.1 % with Ts just "
        f"after Tp puts it in the second regime; so is the model, with Mp {m['step_+15']['mp_percent']:.2f} %.",
        "Load cases: the hinge moment steps with the command, at 90 % of surface.design_hinge_moment. Ess is "
        "the surface's lag behind the rams, the lugs' compliance: the integrators null the ram error.",
        f"Frequency responses at the {loop.sample_rate:g} Hz sample instants; the sine sweep is 0.05 deg, inside "
        f"the rate limit up to 127 Hz; linear and nonlinear agree within {m['sine_vs_linear_max_db']:.3f} dB and "
        f"{m['sine_vs_linear_max_deg']:.2f} deg up to 30 Hz.",
        f"Force fight: the 0.1 mm LVDT offset is held by both integrators, so the lugs carry it: "
        f"{abs(m['force_fight_static_n']) / 1e3:.1f} kN static. A real installation would equalise it (force or "
        "pressure feedback); the model shows why.",
    ]


def run(out: str | Path, *, params: Params | None = None, quick: bool = False, progress=print,
        physics: str = "paper") -> dict:
    """Compute everything and write ``out/metrics.json``, ``out/report.md`` and the figures.

    Everything is written into a temporary folder first and moved into ``out`` at the end, so a run
    that fails leaves nothing half-written.
    """
    from fcsjax.paper import figures, report

    check_output_folder(out)
    results = compute(params, quick=quick, progress=progress, physics=physics)
    with output_folder(out) as tmp:
        names = figures.write_figures(results, tmp)
        report.write_report(results, tmp, names)
        write_json(tmp / "metrics.json", results["metrics"])
    return results
