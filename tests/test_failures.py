"""Failure injection in the active-active system: each failure produces the expected mode.

One short open-loop run per case (0.5 s, both valves driven by 2 Hz sines of different amplitude, so
that the two actuators fight and the chambers carry a real pressure difference before the failure),
all sharing one compiled simulation (same input structure; failures and parameters are values):

- hydraulic loss / electrical loss of one actuator: its mode valve goes to damped (the solenoid valve
  loses its supply or its command), its chambers are tied together through the damping orifice and
  the pressure difference collapses to what that orifice needs to pass Ap v; the other stays active;
- with ``mode_valve.bypass = 1`` the interconnection is the large bypass area: the actuator is free;
- spool jam: the spool position freezes and the actuator stays active;
- after a hydraulic loss the return check valve and the compensator hold the actuator's return side
  near the check valve's cracking pressure (about 100 psi above return) instead of letting it empty.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest
import scipy.optimize as so

from fcsjax import NEVER, Failures, Params, PlantInputs, Sine, simulate
from fcsjax.physics.params import replace

PSI = 6894.757293168361
TS = np.linspace(0.0, 0.5, 251)
T_FAIL = 0.05  # s
AMPLITUDE = (1e-3, 0.5e-3)  # A: 10 % and 5 % of rated current


def inputs(failures: Failures) -> PlantInputs:
    current = (Sine(amplitude=AMPLITUDE[0], frequency=2.0), Sine(amplitude=AMPLITUDE[1], frequency=2.0))
    return PlantInputs(current=current, failures=failures)


def failures_of(kind: str, k: int) -> Failures:
    times = [NEVER, NEVER]
    times[k] = T_FAIL
    return Failures(**{kind: tuple(times)})


def bypass_params(k: int) -> Params:
    return replace(Params(), f"actuator_{k + 1}.mode_valve.bypass", 1.0)


CASES = {
    "none": (Params(), Failures()),
    "hydraulic_1": (Params(), failures_of("hydraulic_loss", 0)),
    "hydraulic_2": (Params(), failures_of("hydraulic_loss", 1)),
    "electrical_1": (Params(), failures_of("electrical_loss", 0)),
    "electrical_2": (Params(), failures_of("electrical_loss", 1)),
    "jam_1": (Params(), failures_of("spool_jam", 0)),
    "bypass_electrical_1": (bypass_params(0), failures_of("electrical_loss", 0)),
    "bypass_hydraulic_1": (bypass_params(0), failures_of("hydraulic_loss", 0)),
}


@pytest.fixture(scope="module")
def runs():
    out = {}
    for name, (params, failures) in CASES.items():
        tr = simulate(params, inputs(failures), TS)
        out[name] = (tr, {k: np.asarray(v) for k, v in tr.outputs.items()})
    return out


def dp(o, k):
    return o[f"p_a_{k}"] - o[f"p_b_{k}"]


@pytest.mark.parametrize("name", list(CASES))
def test_runs_are_sound(runs, name):
    """Every failure is survivable by the solver: trajectory ok, equilibrium found, nothing non-finite."""
    tr, o = runs[name]
    assert bool(tr.ok), tr.message
    assert bool(tr.equilibrium_ok)
    for leaf in jax.tree.leaves((tr.states, tr.outputs)):
        assert np.all(np.isfinite(np.asarray(leaf)))


def test_baseline_fights(runs):
    """Without a failure both stay active, and the unequal commands make them fight: the chambers of
    both carry MPa of pressure difference in the window the failure tests look at."""
    _, o = runs["none"]
    assert np.all(o["mode_1"] > 1 - 1e-9) and np.all(o["mode_2"] > 1 - 1e-9)
    w = TS >= 0.4
    assert np.max(np.abs(dp(o, 1)[w])) > 1e6 and np.max(np.abs(dp(o, 2)[w])) > 1e6


def damped_dp(params: Params, k: int, q):
    """Pressure difference p_a - p_b that passes ``q`` (m^3/s, A -> B) through the damping orifice and
    the piston seal in parallel (eq. 5, with the model's laminar regularisation at small drops)."""
    a = getattr(params, f"actuator_{k}")
    mv, fl = a.mode_valve, a.fluid
    area = mv.damping_area + mv.bypass * (mv.bypass_area - mv.damping_area)
    conductance = (a.ehsv.cd * area + a.cylinder.leak_cd * a.cylinder.internal_leak_area) * np.sqrt(2.0 / fl.density)
    g, dpt = q / conductance, fl.laminar_transition
    return so.brentq(lambda d: d / (d * d + dpt * dpt) ** 0.25 - g, -1e9, 1e9, xtol=1e-6)


@pytest.mark.parametrize("kind", ["hydraulic", "electrical"])
@pytest.mark.parametrize("k", [1, 2])
def test_loss_goes_damped(runs, kind, k):
    name = f"{kind}_{k}"
    params, _ = CASES[name]
    _, o = runs[name]
    _, base = runs["none"]
    other = 3 - k
    before = TS < T_FAIL
    late = TS >= 0.4
    # Identical to the baseline before the failure.
    np.testing.assert_allclose(o[f"xp_{k}"][before], base[f"xp_{k}"][before], rtol=1e-6, atol=1e-9)
    # The failed actuator ends damped, the other stays active throughout.
    assert np.all(o[f"mode_{k}"][late] < 1e-2)
    assert np.all(o[f"mode_{other}"] > 1 - 1e-6)
    # Its chambers are interconnected: the pressure difference is a small fraction of what the
    # same (fighting) actuator carries without the failure, and of what it carried just before.
    assert np.max(np.abs(dp(o, k)[late])) < 0.05 * np.max(np.abs(dp(base, k)[late]))
    # ... and it is what the damping orifice (with the piston seal) needs to pass Ap v.
    ap = getattr(params, f"actuator_{k}").cylinder.piston_area
    sel = np.flatnonzero((o[f"mode_{k}"] < 1e-4) & (np.abs(o[f"vp_{k}"]) > 1e-3))
    assert sel.size > 20
    pred = np.array([damped_dp(params, k, -ap * o[f"vp_{k}"][i]) for i in sel])
    np.testing.assert_allclose(dp(o, k)[sel], pred, rtol=3e-2)
    # The force it puts on the surface is now a damper's, not a fight: hundreds of N, not tens of kN.
    assert np.max(np.abs(ap * dp(o, k)[late])) < 500.0
    # The healthy actuator's hydraulic system is its own: its inlet pressure moves only with its own
    # flow, through its line, by less than the Joukowsky surge rho c / A of the largest change of that
    # flow (28 kPa against 98 kPa after a loss of system 2).
    a = getattr(params, f"actuator_{other}")
    rho, line_area = float(a.fluid.density), np.pi * float(a.supply.line_diameter) ** 2 / 4
    surge = rho * np.sqrt(float(a.fluid.bulk_modulus) / rho) / line_area
    dq = np.max(np.abs(o[f"q_supply_{other}"] - base[f"q_supply_{other}"]))
    assert np.max(np.abs(o[f"p_inlet_{other}"] - base[f"p_inlet_{other}"])) < surge * dq


def test_electrical_loss_mode_valve_lag(runs):
    """Once the solenoid is off the mode valve's target is exactly 0 and its spool follows a first-order
    lag with the mode valve's time constant; the valve current is cut."""
    params, _ = CASES["electrical_1"]
    _, o = runs["electrical_1"]
    tau = params.actuator_1.mode_valve.time_constant
    i1, i2 = np.searchsorted(TS, 0.06), np.searchsorted(TS, 0.1)
    assert o["mode_1"][i2] / o["mode_1"][i1] == pytest.approx(np.exp(-(TS[i2] - TS[i1]) / tau), rel=1e-4)
    assert np.all(o["current_1"][TS >= T_FAIL + 0.01] == 0.0)
    assert np.max(np.abs(o["xv_1"][TS >= 0.2])) < 1e-8  # the spool is back at null


def test_hydraulic_loss_pressures(runs):
    """The inlet decays with the system pressure; the mode valve holds active while its pilot pressure
    (inlet - return) is above switch_high and goes damped below switch_low; the return side stays
    near the return check valve's cracking pressure above the system return (~150 psi gauge), held by
    the check valve and the compensator, rather than collapsing to zero."""
    params, _ = CASES["hydraulic_1"]
    _, o = runs["hydraulic_1"]
    a = params.actuator_1
    assert o["p_inlet_1"][-1] < 0.1 * o["p_inlet_1"][0]
    pilot = o["p_inlet_1"] - o["p_return_1"]
    assert np.all(o["mode_1"][pilot > a.mode_valve.switch_high + 50 * PSI] > 1 - 1e-6)
    assert np.all(o["mode_1"][(pilot < a.mode_valve.switch_low) & (TS > 0.4)] < 1e-2)
    held = a.supply.return_pressure + a.return_check.cracking
    assert np.all(o["p_return_1"] > 100 * PSI)
    assert np.all(np.abs(o["p_return_1"] - held) < 10 * PSI)
    # The chambers, shut off by the mode valve, keep a positive pressure too (no cavitation).
    assert np.all(o["p_a_1"] > 0.5 * held) and np.all(o["p_b_1"] > 0.5 * held)


@pytest.mark.parametrize("kind", ["electrical", "hydraulic"])
def test_bypass_is_free(runs, kind):
    """With the valve failing to bypass, the interconnection is the bypass area: the pressure
    difference is that orifice's (laminar here, about a kPa) and the actuator is free."""
    name = f"bypass_{kind}_1"
    params, _ = CASES[name]
    _, o = runs[name]
    _, damped = runs[f"{kind}_1"]
    late = TS >= 0.4
    assert np.all(o["mode_1"][late] < 1e-2) and np.all(o["mode_2"] > 1 - 1e-6)
    assert np.max(np.abs(dp(o, 1)[late])) < 0.1 * np.max(np.abs(dp(damped, 1)[late]))
    assert np.max(np.abs(params.actuator_1.cylinder.piston_area * dp(o, 1)[late])) < 20.0  # N
    ap = params.actuator_1.cylinder.piston_area
    sel = np.flatnonzero((o["mode_1"] < 1e-4) & (np.abs(o["vp_1"]) > 2e-3))
    assert sel.size > 10
    pred = np.array([damped_dp(params, 1, -ap * o["vp_1"][i]) for i in sel])
    # The prediction is quasi-static: it leaves out the flow the chambers' compressibility takes while the
    # drop changes, largest just after the valve bypasses (measured 1.45e-3 there for the hydraulic loss).
    np.testing.assert_allclose(dp(o, 1)[sel], pred, rtol=3e-3)


def test_spool_jam_freezes_spool(runs):
    """After the jam (ramped in over Failures.transition) the spool does not move although its
    current keeps changing; the actuator stays active and keeps driving through the frozen opening."""
    _, o = runs["jam_1"]
    _, base = runs["none"]
    before = TS < T_FAIL
    after = TS >= T_FAIL + 0.01
    np.testing.assert_allclose(o["xv_1"][before], base["xv_1"][before], rtol=1e-6, atol=1e-12)
    frozen = o["xv_1"][after]
    assert np.ptp(frozen) < 1e-12 * max(abs(frozen[0]), 1e-9) + 1e-15
    assert abs(frozen[0]) > 5e-6  # it froze open (the sine was at 59 % of its 25 um peak)
    assert np.ptp(base["xv_1"][after]) > 2e-5  # without the jam it would have swept +-25 um
    assert np.ptp(o["current_1"][after]) > 1.5e-3
    assert np.all(o["mode_1"] > 1 - 1e-6) and np.all(o["mode_2"] > 1 - 1e-6)
    # The other spool is unaffected by the jam.
    np.testing.assert_allclose(o["current_2"], base["current_2"], rtol=1e-12)
