"""The paper's hydraulic-loss failure case with the fixed-pressure pump and with the accumulator supply.

    python benchmarks/supply_loss.py [--duration 10] [--failure-time 0.75]

Runs ``fcsjax.paper.job.failure_case`` (system 1 lost during a 5 deg, 1 Hz sine command) four times: on
the default parameters and system (the paper's pump, its pressure ramped out over ``supply.loss_time``),
with ``ActiveActive(accumulator=True)``: on both hydraulic systems the pump spins down over
``supply.spin_down_time`` and a gas-charged accumulator at its outlet feeds the line, and each of the
two with ``line_cavity="volume"``: the vapour cavity at each line's port a volume state, which the
line refills and whose collapse is a water hammer (components/line.py). Prints the time from the
loss to damped mode, the post-loss lug peaks and the other figures of the case's summary, one row
each, and for the cavity's run the largest cavity at system 1's pressure-line port and the highest
port pressure after it first collapses (at the loop's 1 kHz samples). The accumulator holds actuator 1
active for seconds, so the run is longer than the paper's 2 s.
"""

from __future__ import annotations

import argparse
import time

ROWS = (
    ("time_to_damped_s", "time from the loss to damped mode (mode < 0.1)", "s", 3),
    ("mode_1_moving_s", "time from the loss to the mode valve moving (mode < 0.9)", "s", 3),
    ("inlet_check_shut_s", "time from the loss to the inlet check valve shutting", "s", 3),
    ("force_1_max_after_n", "peak |lug force| of actuator 1 after the loss", "N", 0),
    ("force_2_max_after_n", "peak |lug force| of actuator 2 after the loss", "N", 0),
    ("force_1_peak_s", "time from the loss to actuator 1's peak", "s", 3),
    ("force_2_peak_s", "time from the loss to actuator 2's peak", "s", 3),
    ("force_2_max_before_n", "peak |lug force| of actuator 2 before the loss", "N", 0),
    ("surface_error_after_deg", "peak surface error after the loss", "deg", 3),
    ("p_supply_1_min_psi", "lowest supply-port pressure of system 1 after the loss", "psi", 1),
    ("mode_1_final", "actuator 1's mode valve at the end (1 active, 0 damped)", "1", 3),
)
# Only where the cavity's volume is a state (line_cavity="volume").
CAVITY_ROWS = (
    ("cavity_1_max_ml", "largest cavity at system 1's pressure-line port", "mL", 3),
    ("cavity_1_born_s", "time from the loss to the cavity opening (over 1 mm^3)", "s", 3),
    ("cavity_1_collapse_s", "time from the loss to its first collapse after its largest", "s", 3),
    ("p_supply_1_after_collapse_psi", "highest supply-port pressure of system 1 from then on (1 kHz samples)", "psi", 1),
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=10.0, help="simulated time (s), default 10")
    ap.add_argument("--failure-time", type=float, default=0.75, help="time of the loss (s), default 0.75 (the paper's)")
    args = ap.parse_args()

    import numpy as np

    from fcsjax.paper.job import failure_case
    from fcsjax.physics.params import Params
    from fcsjax.physics.system import ActiveActive
    from fcsjax.solve.closed_loop import ClosedLoop, HeldPlant

    params = Params()
    results = {}
    variants = (("fixed pump", ActiveActive()), ("accumulator", ActiveActive(accumulator=True)),
                ("fixed pump, cavity volume", ActiveActive(line_cavity="volume")),
                ("accumulator, cavity volume", ActiveActive(accumulator=True, line_cavity="volume")))
    for name, plant in variants:
        t0 = time.perf_counter()
        loop = ClosedLoop(held=HeldPlant(plant))
        fail = failure_case(params, loop=loop, duration=args.duration, failure_time=args.failure_time)
        results[name] = dict(fail["summary"])
        t, after = np.asarray(fail["t"]), np.asarray(fail["t"]) >= args.failure_time
        o = fail["outputs"]
        if "cavity_supply_1" in o and np.max(o["cavity_supply_1"]) > 1e-9:
            cav = np.asarray(o["cavity_supply_1"])
            results[name]["cavity_1_max_ml"] = float(cav.max() * 1e6)
            results[name]["cavity_1_born_s"] = _first(t, cav > 1e-9) - args.failure_time
            gone = (t > t[np.argmax(cav)]) & (cav <= 0.0)  # first collapse: its empty after its largest
            results[name]["cavity_1_collapse_s"] = _first(t, gone) - args.failure_time
            p = np.asarray(o["p_supply_1"]) / PSI
            results[name]["p_supply_1_after_collapse_psi"] = float(p[gone].max()) if gone.any() else float("nan")
        for k in (1, 2):  # when each post-loss lug peak comes, from the loss
            f = np.abs(np.asarray(fail[f"force_{k}"]))
            results[name][f"force_{k}_peak_s"] = float(t[after][np.argmax(f[after])] - args.failure_time)
        print(f"{name}: {time.perf_counter() - t0:.1f} s wall")
    s = params.actuator_1.supply
    print(f"\nhydraulic loss of system 1 at {args.failure_time:g} s, {args.duration:g} s simulated; accumulator: "
          f"{float(s.accumulator_volume) * 1e3:g} L at {float(s.precharge) / 6894.757293168361:g} psi precharge, "
          f"n = {float(s.polytropic_exponent):g}, spin-down {float(s.spin_down_time):g} s\n")
    names = [name for name, _ in variants]
    print("| figure | unit | " + " | ".join(names) + " |\n| --- | --- |" + " --- |" * len(names))
    for key, what, unit, digits in ROWS + CAVITY_ROWS:
        cells = [f"{results[n][key]:.{digits}f}" if key in results[n] else "" for n in names]
        print(f"| {what} | {unit} | " + " | ".join(cells) + " |")


PSI = 6894.757293168361


def _first(t, mask):
    """The first time where ``mask`` holds (nan where it never does)."""
    i = mask.nonzero()[0]
    return float(t[i[0]]) if i.size else float("nan")


if __name__ == "__main__":
    main()
