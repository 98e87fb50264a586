"""``fcsjax fit-valve``: fit the servovalve to its static bench curves (:mod:`identification.valve`)::

    fcsjax fit-valve [--flow-gain F.csv] [--pressure-gain P.csv] [--leakage L.csv] [--flow-vs-dp D.csv]
                     [--frequency-response FR.csv] --supply-psi 2980 --rated-current-ma 25 [--flow-gain-dp-psi 1000]
                     [--tare-leakage-lpm 0.64] [--return-psi 0] --out DIR

Every input is checked before any compiling; the outputs are moved into DIR together. Ctrl-C (or
SIGTERM), compile included, ends it with status 130 and nothing written.
"""

from __future__ import annotations

import sys
import threading

import numpy as np

from fcsjax.cli.common import PROG, exit_now, in_worker
from fcsjax.files.cache import enable_compilation_cache
from fcsjax.files.output import check_output_folder
from fcsjax.files.parameters import load
from fcsjax.physics.params import Params
from fcsjax.physics.units import LPM, MA, PSI
from identification.valve import (
    DYNAMIC_PARAMETER_UNITS,
    FLOW_GAIN,
    FLOW_VS_DP,
    LEAKAGE,
    PRESSURE_GAIN,
    Conditions,
    ValveDataError,
    check_curves,
    fit_valve,
    read_curve,
    read_frequency_response,
    write_outputs,
)

_OPTIONS = ((FLOW_GAIN, "flow_gain"), (PRESSURE_GAIN, "pressure_gain"), (LEAKAGE, "leakage"), (FLOW_VS_DP, "flow_vs_dp"))
_FIGURES = (("flow_gain_lpm_per_ma", "flow gain", "L/min/mA"), ("rated_flow_lpm", "rated flow", "L/min"),
            ("null_leakage_lpm", "null leakage", "L/min"), ("pressure_gain_bar_per_ma", "pressure gain", "bar/mA"))


def add_parser(sub, common) -> None:
    """Register ``fit-valve`` on the argparse subparsers ``sub`` (``common``: the parent with --traceback)."""
    p = sub.add_parser(
        "fit-valve", parents=[common], help="fit the EHSV to its static bench curves (ARP490 acceptance tests)",
        description="Fit the servovalve's second-stage and pilot parameters to its static test curves (any subset), "
                    "its pilot stage's dynamics to its frequency response, and write DIR/valve_fit.json, the model curves (CSV), overlays (PNG) and valve_parameters.toml.",
    )
    p.add_argument("--flow-gain", metavar="F.csv", help="no-load flow versus current (columns current, flow)")
    p.add_argument("--pressure-gain", metavar="P.csv", help="blocked-port load pressure versus current")
    p.add_argument("--leakage", metavar="L.csv", help="blocked-port internal leakage versus current (tare included)")
    p.add_argument("--flow-vs-dp", metavar="D.csv", help="no-load flow at rated current versus valve pressure drop")
    p.add_argument("--frequency-response", metavar="FR.csv",
                   help="current-to-spool (or no-load flow) frequency response: frequency [Hz], amplitude [dB] "
                        "relative to the static value, phase [deg]; fits the pilot stage's dynamics")
    p.add_argument("--supply-psi", type=float, required=True, help="supply pressure of the tests (psi)")
    p.add_argument("--return-psi", type=float, default=0.0, help="return pressure (psi, default 0)")
    p.add_argument("--flow-gain-dp-psi", type=float, default=1000.0,
                   help="valve pressure drop of the flow-gain test (psi, default 1000)")
    p.add_argument("--rated-current-ma", type=float, required=True, help="rated current (mA)")
    p.add_argument("--tare-leakage-lpm", type=float, default=0.0,
                   help="the bench's constant tare flow in the leakage curve (L/min, default 0)")
    p.add_argument("--linear-range-pct", type=float, default=50.0,
                   help="flow gain: the range about null, in %% of rated current (default 50)")
    p.add_argument("--rated-opening-mm", type=float, default=0.25,
                   help="spool opening at rated current, which fixes the static gain (mm, default 0.25)")
    p.add_argument("--fit-static-gain", action="store_true",
                   help="also fit the torque constant (only where the flow curve saturates at the spool stroke)")
    p.add_argument("--no-hysteresis", action="store_true", help="fit without the per-sweep hysteresis offset")
    p.add_argument("--parameters", metavar="P.toml", help="base parameter file (fixed EHSV values, fluid)")
    p.add_argument("--max-iterations", type=int, default=100, help="Levenberg-Marquardt iterations per pass")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created; files in it replaced)")
    p.set_defaults(func=run)


def conditions_from_args(args) -> Conditions:
    """The test conditions the options give (SI)."""
    return Conditions(
        supply=args.supply_psi * PSI, rated_current=args.rated_current_ma * MA, flow_gain_dp=args.flow_gain_dp_psi * PSI,
        return_pressure=args.return_psi * PSI, tare=args.tare_leakage_lpm * LPM, linear_range=args.linear_range_pct / 100,
        rated_opening=args.rated_opening_mm * 1e-3, fit_static_gain=bool(args.fit_static_gain),
        hysteresis=not args.no_hysteresis)


def run(args) -> int:
    """``fcsjax fit-valve``: every input checked before any compiling; outputs written atomically."""
    out = check_output_folder(args.out)
    if args.max_iterations < 1:
        raise ValveDataError(f"--max-iterations must be at least 1, got {args.max_iterations}")
    base = load(args.parameters) if args.parameters else Params()
    cond = conditions_from_args(args)
    cond.check(float(base.actuator_1.ehsv.spool_stroke))
    files = {k: getattr(args, a) for k, a in _OPTIONS if getattr(args, a) is not None}
    if not files and args.frequency_response is None:
        raise ValveDataError("no curve given: name at least one of --flow-gain, --pressure-gain, --leakage, "
                             "--flow-vs-dp, --frequency-response")
    if not files and args.fit_static_gain:
        raise ValveDataError("--fit-static-gain needs a static curve (--flow-gain, --pressure-gain, --leakage or "
                             "--flow-vs-dp): the normalised frequency response does not see the static gain")
    curves = {k: read_curve(f, k) for k, f in files.items()}
    fr = read_frequency_response(args.frequency_response) if args.frequency_response is not None else None
    for warning in check_curves(curves, cond, float(base.actuator_1.ehsv.lap)):  # refuses a useless curve
        print(f"{PROG}: warning: {warning}", file=sys.stderr, flush=True)
    n = sum(c.n for c in curves.values())
    if curves:
        print(f"{PROG}: fit-valve: {len(curves)} curve(s) ({', '.join(curves)}), {n} points", flush=True)
    if fr is not None:
        print(f"{PROG}: fit-valve: frequency response, {fr.n} points from {fr.frequency_hz[0]:.4g} to "
              f"{fr.frequency_hz[-1]:.4g} Hz", flush=True)

    enable_compilation_cache()
    progress = lambda it, cost: print(f"{PROG}: fit-valve: iteration {it} cost {cost:.4e}", flush=True)  # noqa: E731
    try:  # in a worker thread, so that Ctrl-C is seen while XLA compiles or solves
        res = in_worker(lambda: fit_valve(curves, cond, ehsv=base.actuator_1.ehsv, fluid=base.actuator_1.fluid,
                                          max_iterations=args.max_iterations, progress=progress,
                                          frequency_response=fr), threading.Event())
    except KeyboardInterrupt:
        print(f"{PROG}: fit-valve: interrupted; nothing written", file=sys.stderr)
        print(f"{PROG}: interrupted", file=sys.stderr)
        return exit_now(130) if in_worker.abandoned else 130
    if not (np.all(np.isfinite(res.estimates)) and np.isfinite(res.cost_final)):
        raise RuntimeError(f"the valve fit failed: {res.stopped} (final cost {res.cost_final:g})")
    names = write_outputs(out, res, base)
    f = res.figures
    shown = [f"{label} {f[k]:.4g} {unit}" for k, label, unit in _FIGURES if f[k] is not None]
    if shown:
        print(f"{PROG}: fit-valve: {', '.join(shown)}")
    for k, label, _ in _FIGURES:
        if f[k] is None:
            print(f"{PROG}: fit-valve: {label} not determined: {res.not_determined[k]}")
    for name, entry in res.parameters().items():
        print(f"{PROG}: fit-valve: {name} = {entry['estimate']:.6g} +- {entry['std_error']:.3g} {entry['unit']}")
    for k, v in res.rms.items():
        print(f"{PROG}: fit-valve: rms {k} {v:.4g} {res.curves[k].y_unit}")
    if curves:
        state = "converged" if res.converged else "NOT converged"
        print(f"{PROG}: fit-valve: {state} after {res.iterations} iterations ({res.stopped}), {res.wall_s:.1f} s")
    for line in res.identifiability:
        print(f"{PROG}: fit-valve: identifiability: {line}")
    if res.dynamic is not None:
        _print_dynamic(res.dynamic)
    print(f"{PROG}: wrote {out}/{', '.join(names)}")
    return 0


def _print_dynamic(d) -> None:
    """The frequency-response fit's lines."""
    for name, entry in d.parameters().items():
        print(f"{PROG}: fit-valve: {name} = {entry['estimate']:.6g} +- {entry['std_error']:.3g} "
              f"{DYNAMIC_PARAMETER_UNITS[name]}")
    f, s = d.figures, d.figure_std_errors
    hz = f["pilot_natural_frequency_hz"]
    print(f"{PROG}: fit-valve: pilot natural frequency {hz:.5g} +- {s['pilot_natural_frequency_hz']:.3g} Hz, "
          f"spool loop {f['spool_loop_rad_s']:.4g} rad/s")
    shown = [f"peak {f['peak_db']:.3g} dB at {f['peak_hz']:.4g} Hz" if f["peak_hz"] is not None else "no peak above 0 dB"]
    for key, label in (("bandwidth_3db_hz", "-3 dB at"), ("phase_90_hz", "-90 deg at")):
        shown.append(f"{label} {f[key]:.4g} Hz" if f[key] is not None else f"{label} beyond the data")
    print(f"{PROG}: fit-valve: model response: {', '.join(shown)}")
    print(f"{PROG}: fit-valve: rms frequency response {d.rms_db:.3g} dB, {d.rms_deg:.3g} deg")
    state = "converged" if d.converged else "NOT converged"
    print(f"{PROG}: fit-valve: frequency response {state} after {d.iterations} iterations ({d.stopped}), "
          f"{d.wall_s:.1f} s")
    for line in d.identifiability:
        print(f"{PROG}: fit-valve: identifiability: {line}")
