"""The bench-real options of issue 38, each against an independent result (the defaults, which keep the
paper's model, are checked by the rest of the suite):

- the pump's spin-down and the gas-charged accumulator at its outlet (``Rig(accumulator=True)``): the
  accumulator's discharge against the polytropic gas law p V^n = const, the supply pressure's decay
  after a loss against ``spin_down_time``;
- the annular-clearance laminar leak of the piston (``cylinder.laminar_leak`` = 1) against
  Hagen-Poiseuille's formula, linear in dp where the orifice goes with sqrt(dp); records made with it
  fitted for the clearance (within 2 standard errors), and the bias of the orifice law fitted to them;
- Coulomb + Stribeck + viscous seal friction against the curve written out here, and its breakout on
  the rig under a slowly ramped current; a record with reversals made with Coulomb friction fitted
  for its level (within 2 standard errors), where the paper's viscous seal cannot follow it;
- finite derivatives of a rig simulation with respect to every new parameter.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate as si
import scipy.optimize as so

from fcsjax import Rig, RigInputs, RigParams, simulate
from fcsjax.physics.components import cylinder, supply
from fcsjax.physics.params import Cylinder, Fluid, Supply, as_arrays, get, replace
from fcsjax.physics.signals import NEVER, Failures, Sampled, Step
from fcsjax.solve.simulate import SolverConfig, simulate_arrays

PSI = 6894.757293168361
FL = Fluid()


# --------------------------------------------------------------------------------------------------
# Accumulator and pump spin-down
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("n", [1.4, 1.0], ids=["adiabatic", "isothermal"])
def test_accumulator_discharge_follows_the_polytropic_law(n):
    """The outlet node with a dead pump, drawn at a constant 10 L/min from 3000 psi down to 1600 psi,
    integrated by scipy on fcsjax's rate; expected: the gas law P V^n = P0 V0^n (absolute pressures)
    with the node's oil decompressing alongside: the drawn Q t = V_gas(p) - V_gas(p0) + V_oil (p0 - p) / beta,
    solved for p here."""
    s = Supply(polytropic_exponent=n)
    q = 10e-3 / 60
    rate = jax.jit(lambda p: supply.outlet_rate(s, FL, p, 0.0, q))
    p0 = 3000 * PSI
    pa, beta, v_oil = FL.atmospheric_pressure, FL.bulk_modulus, s.outlet_volume
    pre = s.precharge + pa

    def given(p):  # volume given up from p0 to p: the gas's expansion (p V^n = const) and the oil's
        return s.accumulator_volume * ((pre / (p + pa)) ** (1 / n) - (pre / (p0 + pa)) ** (1 / n)) + v_oil * (p0 - p) / beta

    t_end = given(1600 * PSI) / q
    ts = np.linspace(0.0, t_end, 41)
    sol = si.solve_ivp(lambda t, y: [float(rate(y[0]))], (0.0, t_end), [p0], t_eval=ts, rtol=1e-11, atol=1e-3)
    expected = [so.brentq(lambda p: given(p) - q * t, 1550 * PSI, 3100 * PSI, xtol=1e-6) for t in ts]
    err = np.max(np.abs(sol.y[0] - expected)) / p0
    print(f"n = {n}: {t_end:.2f} s to 1600 psi, max |p - p_gas law| = {err:.1e} of 3000 psi")
    assert err < 1e-7
    # and the oil it gave up is the gas's expansion: V0 (P0/P)^(1/n) with P0 the precharge
    v_gas = np.asarray(supply.gas_volume(s, FL, sol.y[0][-1]))
    assert v_gas == pytest.approx(s.accumulator_volume * (pre / (1600 * PSI + pa)) ** (1 / n), rel=1e-9)


def _loss_run(params, current, t_loss=0.05, t_end=1.6):
    """The rig with the accumulator supply, ``current`` (A) stepped in at 1 ms and its hydraulic system
    lost at ``t_loss``."""
    inputs = RigInputs(current=Step(time=1e-3, after=current), failures=Failures(hydraulic_loss=(t_loss, NEVER)))
    ts = np.linspace(0.0, t_end, 321)
    tr = simulate(params, inputs, ts, system=Rig(accumulator=True))
    assert bool(tr.ok), tr.message
    return ts, {k: np.asarray(v) for k, v in tr.outputs.items()}


def test_supply_decays_with_the_spin_down_time():
    """The accumulator model with an accumulator that holds no oil (precharged above the system
    pressure): after a loss, while the ram runs (2 mA) and draws q, the port pressure is the pump's
    setting p_r + (P - p_r) exp(-(t - t_loss) / tau) less the compensator's droop q / G and the line's
    laminar loss 128 mu L q / (pi D^4), written out here. Checked pointwise, and the time constant
    fitted to the simulation against the parameter, for two values. With the default accumulator
    (1500 psi precharge) the port, at rest, still holds above the precharge 1.5 s (3 tau) on."""
    t_loss = 0.05
    base = replace(RigParams(), "actuator.supply.precharge", 4000 * PSI)
    s, fl = base.actuator.supply, base.actuator.fluid
    p_r, g = float(s.return_pressure), float(s.pump_conductance)
    r_line = 128 * fl.viscosity * s.line_length / (math.pi * s.line_diameter**4)
    for tau in (0.5, 0.25):
        ts, o = _loss_run(replace(base, "actuator.supply.spin_down_time", tau), 2e-3)
        q, p = o["q_supply_1"], o["p_supply_1"]
        window = (ts > t_loss + 0.02) & (q > 1e-3 / 60)  # while the ram draws (until the mode valve shuts)
        setting = p_r + (s.pressure - p_r) * np.exp(-(ts[window] - t_loss) / tau)
        worst = np.max(np.abs(p[window] - (setting - q[window] * (1 / g + r_line))))
        slope, _ = np.polyfit(ts[window], np.log(p[window] + q[window] * (1 / g + r_line) - p_r), 1)
        print(f"tau {tau} s: {window.sum()} points to {ts[window][-1]:.2f} s, fitted {-1 / slope:.4f} s, "
              f"port against setting less droop and line loss within {worst / PSI:.2f} psi")
        assert ts[window][-1] - t_loss > tau  # the window spans the decay to below 40 %
        assert -1 / slope == pytest.approx(tau, rel=0.01)
        # The port lags the setting by the line's and the node's response, about 2 ms of the decay's
        # initial (P - p_r) / tau: 12 psi at tau = 0.5 s, 24 psi at 0.25 s.
        assert worst < 0.01 * s.pressure
    ts, o = _loss_run(RigParams(), 0.0)
    assert o["p_supply_1"][np.searchsorted(ts, t_loss + 1.5)] > 1500 * PSI


# --------------------------------------------------------------------------------------------------
# Laminar leak of the piston's annular clearance
# --------------------------------------------------------------------------------------------------


def test_annular_leak_against_hagen_poiseuille():
    rng = np.random.default_rng(3)
    for _ in range(5):
        d, c, e, length = rng.uniform(0.02, 0.1), rng.uniform(5e-6, 3e-5), rng.uniform(0.0, 1.0), rng.uniform(5e-3, 3e-2)
        mu, dp = rng.uniform(5e-3, 5e-2), rng.uniform(-2e7, 2e7)
        cyl = Cylinder(seal_diameter=d, clearance=c, eccentricity=e, land_length=length, laminar_leak=1.0)
        expected = math.pi * d * c**3 * (1 + 1.5 * e**2) * dp / (12 * mu * length)
        got = float(cylinder.internal_leak(cyl, Fluid(viscosity=mu), dp, 0.0))
        assert got == pytest.approx(expected, rel=1e-12)
    # the default geometry leaks A_ip's documented 0.19 L/min at 1000 psi
    lam = Cylinder(laminar_leak=1.0)
    assert float(cylinder.internal_leak(lam, FL, 1000 * PSI, 0.0)) * 60e3 == pytest.approx(0.19, rel=1e-9)
    # linear in dp; the orifice (the default) goes with sqrt(dp) far above its laminar transition
    orifice = Cylinder()
    for dp in (200 * PSI, 1000 * PSI):
        assert float(cylinder.internal_leak(lam, FL, 4 * dp, 0.0) / cylinder.internal_leak(lam, FL, dp, 0.0)) == pytest.approx(4.0, rel=1e-12)
        assert float(cylinder.internal_leak(orifice, FL, 4 * dp, 0.0) / cylinder.internal_leak(orifice, FL, dp, 0.0)) == pytest.approx(2.0, rel=0.01)


# Two fits of a 0.3 s rig record through the solver with its forward sensitivities: about 2 minutes.
@pytest.mark.slow
def test_records_of_a_laminar_leak_are_fitted_for_its_clearance_and_the_orifice_law_is_biased():
    """A held-out-style record of the rig (a step, an 8-tone 5-150 Hz multisine of valve current and a
    step back, 0.3 s, 0.5 % noise on the ram position and both chamber pressures) made with the
    laminar leak at a 20 um clearance (0.46 L/min at 1000 psi, 2.4 times the default's) and a 1.2 GPa
    bulk modulus. Fitted with the laminar law for the clearance and the bulk modulus: converged, each
    within 2 standard errors. Fitted with the orifice law (the default) for the leak area instead: the
    leak it implies at 1000 psi is off the truth by many of its own standard errors, the bias of the
    law, not the data (issue 38)."""
    from fcsjax.physics.signals import Multisine, Sum
    from identification.fit import CONVERGED, Experiment, FitParameter, fit, simulate_experiment

    def tree(**more):
        p = RigParams()
        for k, v in {"load.stiffness": 2e6, "actuator.cylinder.laminar_leak": 1.0, **more}.items():
            p = replace(p, k, v)
        return p

    truth = tree(**{"actuator.cylinder.clearance": 20e-6, "actuator.fluid.bulk_modulus": 1.2e9})
    ts = jnp.linspace(0.0, 0.3, 301)
    inputs = RigInputs(current=Sum((Step(0.0105, 0.6e-3), Multisine(0.2e-3, 5.0, 150.0, 8, 0.02), Step(0.1505, -0.8e-3))))
    tr = simulate_experiment(Experiment(Rig(), truth, inputs, ts, {}, {}), truth, SolverConfig(adjoint="forward"))
    assert bool(tr.ok)
    rng = np.random.default_rng(8)
    data, sigma = {}, {}
    for c in ("xp_1", "p_a_1", "p_b_1"):
        y = np.asarray(tr.outputs[c])
        sigma[c] = 0.005 * float(np.ptp(y))
        data[c] = y + sigma[c] * rng.normal(size=y.shape)
    beta = FitParameter("actuator.fluid.bulk_modulus", 0.8e9, 0.2e9, 5e9)
    laminar = fit([Experiment(Rig(), tree(), inputs, ts, data, sigma, name="rec")],
                  [FitParameter("actuator.cylinder.clearance", 10e-6, 1e-6, 1e-4), beta], max_iterations=40)
    print(laminar.status, laminar.reason, laminar.estimates, laminar.std_errors)
    assert laminar.status == CONVERGED, laminar.reason
    assert np.all(np.abs(laminar.estimates - np.array([20e-6, 1.2e9])) <= 2 * laminar.std_errors)

    orifice_tree = replace(tree(), "actuator.cylinder.laminar_leak", 0.0)
    orifice = fit([Experiment(Rig(), orifice_tree, inputs, ts, data, sigma, name="rec")],
                  [FitParameter("actuator.cylinder.internal_leak_area", 4e-8, 1e-10, 1e-5), beta], max_iterations=40,
                  global_search="off")
    area, se = orifice.estimates[0], orifice.std_errors[0]

    def leak_at_1000_psi(cyl):
        return float(cylinder.internal_leak(cyl, FL, 1000 * PSI, 0.0))

    true_leak = leak_at_1000_psi(Cylinder(laminar_leak=1.0, clearance=20e-6))
    fitted_leak = leak_at_1000_psi(Cylinder(internal_leak_area=area))
    leak_se = fitted_leak * se / area  # the orifice's flow is proportional to its area
    print(f"leak at 1000 psi: truth {true_leak * 60e3:.3f} L/min, the orifice law's fit {fitted_leak * 60e3:.3f} "
          f"+- {leak_se * 60e3:.4f} L/min; {orifice.status}: {orifice.reason}")
    assert abs(fitted_leak - true_leak) > 20 * leak_se


@pytest.mark.slow
def test_the_shipped_example_fitted_with_the_laminar_law_is_not_called_converged():
    """The shipped example's records (identification/example: made with the orifice law, at 3000 and
    2000 psi) fitted for the clearance of the laminar law instead of the leak area, the same file
    otherwise: the law's pressure scaling (linear in dp, the records' sqrt(dp)) cannot follow both
    pressures, and the verdict says so rather than ``converged``: residual variance many times what
    the noise allows, and the 2000 psi record alone disagreeing with the joint estimate. (Run in full,
    with its global step, ``fcsjax fit`` on this file ends ``model_error_suspected``: docs/model.md.)"""
    from pathlib import Path

    from identification.experiment import loads
    from identification.fit import CONVERGED

    folder = Path(__file__).resolve().parents[1] / "identification" / "example"
    text = (folder / "experiment.toml").read_text()
    for old, new in (('[parameters."actuator.cylinder.internal_leak_area"]\ninitial = "3.5e-8 m^2"          # truth - 30 %\n'
                      'lower = "1e-9 m^2"\nupper = "1e-6 m^2"',
                      '[parameters."actuator.cylinder.clearance"]\ninitial = "14.9 um"\nlower = "1 um"\nupper = "100 um"'),
                     ("actuator.supply.pressure", "actuator.cylinder.laminar_leak = 1\nactuator.supply.pressure"),
                     ('method = "lm"', 'method = "lm"\nglobal_search = "off"')):
        assert old in text
        text = text.replace(old, new)
    setup = loads(text, "laminar.toml", folder)
    res = setup.fit()
    print(res.status, res.reason, res.estimates, res.identifiability)
    assert res.status != CONVERGED
    assert res.residual_variance > 10 * res.noise["variance_limit"]
    assert any("sweep_2000psi alone" in line and "clearance" in line for line in res.identifiability)


# --------------------------------------------------------------------------------------------------
# Seal friction
# --------------------------------------------------------------------------------------------------


def test_stribeck_curve():
    fc, fs, vs, vw, bv = 800.0, 1200.0, 5e-3, 1e-4, 2000.0
    c = Cylinder(coulomb_friction=fc, static_friction=fs, stribeck_velocity=vs, friction_width=vw, friction=bv)
    v = np.concatenate([-np.logspace(-6, 0, 60), [0.0], np.logspace(-6, 0, 60)])
    got = np.asarray(cylinder.seal_friction(c, jnp.asarray(v)))
    expected = (fc + (fs - fc) * np.exp(-((v / vs) ** 2))) * np.tanh(v / vw) + bv * v
    np.testing.assert_allclose(got, expected, rtol=1e-13, atol=1e-10)
    # away from rest it is the (unsmoothed) Stribeck curve: the tanh is within 1e-8 of sign(v) beyond 10 v_w
    far = np.abs(v) > 10 * vw
    sharp = np.sign(v) * (fc + (fs - fc) * np.exp(-((v / vs) ** 2))) + bv * v
    np.testing.assert_allclose(got[far], sharp[far], rtol=1e-8)
    # the defaults are the paper's viscous friction, exactly
    v0 = jnp.asarray(v)
    assert np.array_equal(np.asarray(cylinder.seal_friction(Cylinder(), v0)), np.asarray(Cylinder().friction * v0))


def _breakout(fs):
    """The rig under a current ramped from 0 to 0.5 mA over 1 s: (ts, pressure force Ap (pA - pB), x_p, v_p)."""
    p = replace(replace(RigParams(), "actuator.cylinder.coulomb_friction", fs), "actuator.cylinder.static_friction", fs)
    inputs = RigInputs(current=Sampled(times=jnp.array([0.0, 1.0]), values=jnp.array([0.0, 0.5e-3])))
    ts = np.linspace(0.0, 1.0, 2001)
    tr = simulate(p, inputs, ts, system=Rig())
    assert bool(tr.ok), tr.message
    o = {k: np.asarray(v) for k, v in tr.outputs.items()}
    return ts, float(p.actuator.cylinder.piston_area) * (o["p_a_1"] - o["p_b_1"]), o["xp_1"], o["vp_1"]


def test_breakout_on_the_rig():
    """With a breakout force Fs = Fc = 1000 N (2 % of stall) the piston holds (creeps at under v_w)
    while the ramped current builds the pressure force, and moves once that force reaches Fs.

    Onset: the piston's speed first exceeds 5 v_w (0.5 mm/s). There the friction is Fs tanh(5) =
    0.9999 Fs plus the viscous Bp 5 v_w = 1 N, and the lug passes the load's damping force (1000 N s/m
    x 0.5 mm/s = 0.5 N) and the inertia of piston and load at the onset's small accelerations, so the
    pressure force at onset must be Fs within 1 % (10 N); without Coulomb friction the same ramp
    moves the piston at under 1 % of that force."""
    fs = 1000.0
    vw = float(Cylinder().friction_width)
    ts, force, x, v = _breakout(fs)
    on = int(np.argmax(v > 5 * vw))
    assert on > 0 and v[on] > 5 * vw
    print(f"onset at {ts[on]:.4f} s: pressure force {force[on]:.2f} N against Fs = {fs:g} N; "
          f"crept {x[on] * 1e3:.4f} mm before")
    assert force[on] == pytest.approx(fs, rel=0.01)
    assert np.max(np.abs(x[:on] - x[0])) < 0.05e-3  # held: a creep of under 50 um
    half = int(np.argmax(force > 0.5 * fs))  # the force was building while the piston held
    assert 0 < half < on and v[half] < vw
    assert x[-1] - x[on] > 1e-3  # and then it moves
    ts0, force0, _, v0 = _breakout(0.0)
    on0 = int(np.argmax(v0 > 5 * vw))
    assert abs(force0[on0]) < 0.01 * fs


# Two fits of a 0.6 s rig record through the solver with its forward sensitivities: about 70 s.
@pytest.mark.slow
def test_a_record_with_reversals_is_fitted_for_its_coulomb_friction():
    """A held-out-style record: the rig (2e6 N/m load) driven by two sines of valve current (3 Hz and
    11 Hz, six reversals of the ram in 0.6 s, 0.54 mm peak to peak) with Coulomb seal friction
    Fc = Fs = 1 kN (2 % of stall, no Stribeck peak) and the paper's viscous Bp = 2000 N s/m, 0.5 %
    noise on the ram position and both chamber pressures. Fitted from 0.3 kN and 5000 N s/m (Fc and
    Fs as one parameter: a Coulomb level), the fit ends converged with both within 2 standard errors
    of the truth. The paper's viscous seal (no Coulomb friction) fitted to the same record for its Bp
    alone cannot follow it: its residuals fail the noise test by far."""
    from fcsjax.physics.signals import Sine, Sum
    from identification.fit import CONVERGED, Experiment, FitParameter, fit, simulate_experiment

    def tree(**more):
        p = RigParams()
        for k, v in {"load.stiffness": 2e6, **more}.items():
            p = replace(p, k, v)
        return p

    truth = tree(**{"actuator.cylinder.coulomb_friction": 1000.0, "actuator.cylinder.static_friction": 1000.0})
    ts = jnp.linspace(0.0, 0.6, 601)
    inputs = RigInputs(current=Sum((Sine(0.4e-3, 3.0, start=0.01), Sine(0.15e-3, 11.0, start=0.01))))
    tr = simulate_experiment(Experiment(Rig(), truth, inputs, ts, {}, {}), truth, SolverConfig(adjoint="forward"))
    assert bool(tr.ok)
    v = np.asarray(tr.outputs["vp_1"])
    assert int(np.sum(np.diff(np.sign(v)) != 0)) >= 5  # the record reverses
    rng = np.random.default_rng(7)
    data, sigma = {}, {}
    for c in ("xp_1", "p_a_1", "p_b_1"):
        y = np.asarray(tr.outputs[c])
        sigma[c] = 0.005 * float(np.ptp(y))
        data[c] = y + sigma[c] * rng.normal(size=y.shape)
    record = Experiment(Rig(), tree(), inputs, ts, data, sigma, name="reversals")
    level = ("actuator.cylinder.coulomb_friction", "actuator.cylinder.static_friction")
    res = fit([record], [FitParameter(level, 300.0, 1.0, 2e4), FitParameter("actuator.cylinder.friction", 5000.0, 10.0, 1e5)],
              max_iterations=40)
    print(res.status, res.reason, res.estimates, res.std_errors)
    assert res.status == CONVERGED, (res.status, res.reason)
    assert np.all(np.abs(res.estimates - np.array([1000.0, 2000.0])) <= 2 * res.std_errors), (res.estimates, res.std_errors)
    viscous = fit([record], [FitParameter("actuator.cylinder.friction", 5000.0, 10.0, 1e5)], max_iterations=40,
                  global_search="off")
    print(viscous.status, viscous.reason)
    assert viscous.status != CONVERGED and viscous.residual_variance > 5 * viscous.noise["variance_limit"]


# --------------------------------------------------------------------------------------------------
# Gradients
# --------------------------------------------------------------------------------------------------

NEW = ("supply.spin_down_time", "supply.pump_conductance", "supply.outlet_volume", "supply.accumulator_volume",
       "supply.precharge", "supply.polytropic_exponent", "cylinder.seal_diameter", "cylinder.land_length",
       "cylinder.clearance", "cylinder.eccentricity", "cylinder.coulomb_friction", "cylinder.static_friction",
       "cylinder.stribeck_velocity", "cylinder.friction_width")


@pytest.mark.slow  # 33 s on 2 cores (2026-12-25 full run): the default run has gradients through the solver elsewhere
def test_rig_derivatives_with_respect_to_the_new_parameters_are_finite():
    """Every option on (accumulator, laminar leak at eccentricity 0.3, Coulomb 500 N / breakout 600 N),
    a current ramp and a hydraulic loss in 0.3 s: forward-mode derivatives of the ram's position and
    the supply pressure at the end with respect to each new parameter, finite, and most of them felt."""
    p = RigParams()
    for path, value in (("cylinder.laminar_leak", 1.0),
                        ("cylinder.eccentricity", 0.3), ("cylinder.coulomb_friction", 500.0),
                        ("cylinder.static_friction", 600.0)):
        p = replace(p, f"actuator.{path}", value)
    inputs = as_arrays(RigInputs(current=Sampled(times=jnp.array([0.0, 0.05]), values=jnp.array([0.0, 2e-3])),
                                 failures=Failures(hydraulic_loss=(0.1, NEVER))))
    ts = jnp.linspace(0.0, 0.3, 31)
    p = as_arrays(p)
    x0 = jnp.stack([get(p, f"actuator.{path}") for path in NEW])

    def ends(x):
        q = p
        for k, path in enumerate(NEW):
            q = replace(q, f"actuator.{path}", x[k])
        tr = simulate_arrays(Rig(accumulator=True), q, inputs, ts, None, SolverConfig(adjoint="forward"))
        return jnp.stack([tr.outputs["xp_1"][-1] / 0.05, tr.outputs["p_supply_1"][-1] / 2e7])

    jac = np.asarray(jax.jacfwd(ends)(x0)) * np.asarray(x0)  # per relative change of each parameter
    felt = np.abs(jac).max(axis=0)
    print("largest relative sensitivity:", {k: f"{v:.1e}" for k, v in zip(NEW, felt)})
    assert np.all(np.isfinite(jac))
    assert np.count_nonzero(felt > 1e-6) >= 12
