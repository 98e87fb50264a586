"""Analytic checks of the plant on its default parameters, each against an independent result.

- the pilot stage's natural frequency and damping (eq. 9, the paper's w_hp = 501.3 rad/s);
- the hydraulic natural frequency of the single-actuator rig against Merritt's formula;
- the no-load velocity at full valve opening and the stall force, against the steady flow balance of
  the four metering lands with their leakages, solved here with scipy from formulas written out below;
- the powered null: the whole steady state (supply, inlet, return, chambers, compensator) solved here
  with scipy from the same written-out formulas;
- mass conservation of one actuator's fluid volumes, pointwise at random states.

Independent formulas: the orifice law (eq. 5) with the model's documented laminar regularisation
``dp / (dp^2 + dp_t^2)^(1/4)``, the land area model ``w c softplus(opening / c)`` (leakage ``w c_r`` at null),
two orifices in series ``a1 a2 / sqrt(a1^2 + a2^2)``, eq. (1)-(4) for the line. They are written in
numpy here and not imported from fcsjax, so that an error in an fcsjax formula or in the assembly
(a sign, a missing flow, a wrong pairing of ports) shows up as a disagreement.

All simulations here share one compiled function (the Rig with a stepped current); the equilibrium
of a run is its state at ``ts[0]``, which ``simulate`` takes from ``fcsjax.solve.simulate.equilibrium``.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize as so
from jax.flatten_util import ravel_pytree

import fcsjax
from fcsjax import Rig, RigInputs, RigParams, Step, simulate
from fcsjax.physics.components import cylinder as cyl, ehsv as ehsv_mod, line
from fcsjax.physics.params import Actuator, as_arrays, replace
from fcsjax.physics.system import ActuatorState, Drive, Load, actuator_rates

PSI = 6894.757293168361
N_SAVE = 201  # one ts shape for every Rig run here, so that they share one compiled function
T_STEP = 1e-3  # s, current step time of the Rig runs


def rig_run(params: RigParams, current: float, t_end: float):
    """Rig from its powered null equilibrium at t = 0, current stepped to ``current`` (A) at T_STEP."""
    inputs = RigInputs(current=Step(time=T_STEP, after=current, before=0.0))
    ts = np.linspace(0.0, t_end, N_SAVE)
    tr = simulate(params, inputs, ts, system=Rig())
    out = {k: np.asarray(v) for k, v in tr.outputs.items()}
    states = jax.tree.map(np.asarray, tr.states)
    return ts, tr, out, states, inputs


def rig_params(mass, stiffness, lug=None) -> RigParams:
    p = RigParams(load=Load(mass=mass, damping=0.0, stiffness=stiffness))
    if lug is not None:
        p = replace(p, "actuator.attachment.lug_stiffness", lug)
    return p


def solve(residual, guess, tol=1e-10):
    """Root of ``residual`` (scaled to O(1) by the caller) by scipy's hybrid Powell method; asserts
    that the residual is down to ``tol`` (hybr may report "not making good progress" at round-off)."""
    sol = so.root(residual, guess, method="hybr", tol=1e-13)
    assert np.max(np.abs(residual(sol.x))) < tol, sol.message
    return sol.x


def state_at(states, k):
    return jax.tree.map(lambda x: jnp.asarray(x[k]), states)


# --------------------------------------------------------------------------------------------------
# Written-out component formulas (numpy), from docs/paper_model.md eq. (1)-(5) and the documented regularisations
# --------------------------------------------------------------------------------------------------


def ssqrt(dp, dpt):
    return dp / (dp * dp + dpt * dpt) ** 0.25


def orifice(cd, area, dp, rho, dpt):
    return cd * area * np.sqrt(2.0 / rho) * ssqrt(dp, dpt)


def smoothstep(u):
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def check_flow(cv, dp, rho, dpt):
    """Eq. (5) with Cd ramping from 0 at cracking to its full value at cracking + full_open."""
    opening = smoothstep((dp - float(cv.cracking)) / float(cv.full_open))
    return orifice(float(cv.cd) * opening, float(cv.area), dp, rho, dpt)


def land_area(e, opening):
    """Metering land: w c ln(1 + exp(opening / c)), c = c_r / ln 2 (floored at 1e-4 of the stroke)."""
    c = max(float(e.radial_clearance) / math.log(2.0), 1e-4 * float(e.spool_stroke))
    return float(e.area_gradient) * c * np.logaddexp(0.0, opening / c)


def series(a1, a2):
    return a1 * a2 / np.sqrt(a1 * a1 + a2 * a2)


class Lands:
    """The four metering paths P->A, A->T, P->B, B->T of a spool at x_v, each in series with the
    mode valve port (area m * open_area), for the flow balance of the chambers."""

    def __init__(self, a: Actuator, x_v, mode):
        e = a.ehsv
        self.cd, self.rho, self.dpt = float(e.cd), float(a.fluid.density), float(a.fluid.laminar_transition)
        port = float(mode) * float(a.mode_valve.open_area)
        lap = float(e.lap)
        self.a_pa = series(land_area(e, x_v - lap), port)
        self.a_at = series(land_area(e, -x_v - lap), port)
        self.a_pb = series(land_area(e, -x_v - lap), port)
        self.a_bt = series(land_area(e, x_v - lap), port)
        c = a.cylinder
        self.leak_cd, self.a_ip, self.a_ep = float(c.leak_cd), float(c.internal_leak_area), float(c.external_leak_area)
        self.ac = a.anticavitation

    def q(self, area, dp):
        return orifice(self.cd, area, dp, self.rho, self.dpt)

    def chamber_flows(self, p_in, p_r, p_a, p_b):
        """Net flow into chamber A and into chamber B (m^3/s), less the piston's displacement flow."""
        q_ip = orifice(self.leak_cd, self.a_ip, p_a - p_b, self.rho, self.dpt)
        q_ep_a = orifice(self.leak_cd, self.a_ep, p_a, self.rho, self.dpt)
        q_ep_b = orifice(self.leak_cd, self.a_ep, p_b, self.rho, self.dpt)
        q_ac_a = check_flow(self.ac, p_r - p_a, self.rho, self.dpt)
        q_ac_b = check_flow(self.ac, p_r - p_b, self.rho, self.dpt)
        net_a = self.q(self.a_pa, p_in - p_a) - self.q(self.a_at, p_a - p_r) - q_ip - q_ep_a + q_ac_a
        net_b = self.q(self.a_pb, p_in - p_b) - self.q(self.a_bt, p_b - p_r) + q_ip - q_ep_b + q_ac_b
        return net_a, net_b


# --------------------------------------------------------------------------------------------------
# Shared runs
# --------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def null_run():
    """Default actuator on a 5 kg rig with a 1 N/m spring (so that the equilibrium is isolated), at null."""
    p = rig_params(5.0, 1.0)
    return (p, *rig_run(p, 0.0, 2e-3))


@pytest.fixture(scope="module")
def merritt_run():
    """50 kg load on a rigid lug (1e12 N/m), no load damping, valve at null. The load spring is 1 N/m
    rather than 0 (against a hydraulic stiffness of ~1e8 N/m it moves w_h by 1e-8): with none the
    equilibrium solve fails (see test_default_rig_equilibrium_converges)."""
    p = rig_params(50.0, 1.0, lug=1e12)
    return (p, *rig_run(p, 0.0, 2e-3))


@pytest.fixture(scope="module")
def no_load_run():
    """Rated current (10 mA -> 0.25 mm spool) on a 5 kg load, no spring to speak of: full-speed stroke."""
    p = rig_params(5.0, 1.0)
    return (p, *rig_run(p, 0.01, 0.2))


@pytest.fixture(scope="module")
def stall_run():
    """Rated current against a blocked load (1e10 N/m): the piston stalls."""
    p = rig_params(5.0, 1e10)
    return (p, *rig_run(p, 0.01, 0.2))


# --------------------------------------------------------------------------------------------------
# EHSV pilot stage, eq. (9): w_hp = 501.3 rad/s
# --------------------------------------------------------------------------------------------------


def test_pilot_natural_frequency_formula():
    e = Actuator().ehsv
    assert float(ehsv_mod.natural_frequency_pilot(e)) == pytest.approx(501.3, rel=1e-12)
    # K_h Av^2 / Mv = w_hp^2, computed by hand from the 6 mm spool and its 5.21 g.
    av = np.pi * 6e-3**2 / 4
    mv = 0.75 * 7850 * 0.030 * av + 0.5 * 2 * 0.25e-6 * 850
    assert np.sqrt(float(ehsv_mod.pilot_stiffness(e)) * av**2 / mv) == pytest.approx(501.3, rel=1e-12)
    assert float(ehsv_mod.damping_ratio_pilot(e)) == pytest.approx(0.5, rel=1e-9)


def test_pilot_stage_linearised_eigenvalues(null_run):
    """Linearise the vector field in (x_v, v_v, p_pilot) at the powered null with the flapper held:
    the subsystem is s (s^2 + 2 d w s + w^2) (x_v is the integral of v_v and does not feed back
    inside it), so one eigenvalue is 0 and the complex pair has modulus w_hp and damping d_hp."""
    p, ts, tr, out, states, inputs = null_run
    assert bool(tr.equilibrium_ok)
    a = as_arrays(p.actuator)
    y0 = state_at(states, 0)
    s0 = y0.actuator
    d = fcsjax.physics.system.drive(a, as_arrays(inputs.failures), 0, 0.0, 0.0)

    def pilot(z):
        s = eqx.tree_at(lambda s: (s.x_v, s.v_v, s.p_pilot), s0, (z[0], z[1], z[2]))
        r, _ = actuator_rates(a, s, d, y0.x_load, y0.v_load)
        return jnp.stack([r.x_v, r.v_v, r.p_pilot])

    jac = np.asarray(jax.jit(jax.jacfwd(pilot))(jnp.stack([s0.x_v, s0.v_v, s0.p_pilot])))
    ev = np.linalg.eigvals(jac)
    pair = ev[np.abs(ev.imag) > 0]
    assert pair.size == 2
    w = np.abs(pair[0])
    zeta = -pair[0].real / w
    assert w == pytest.approx(501.3, rel=1e-3)
    assert zeta == pytest.approx(float(ehsv_mod.damping_ratio_pilot(a.ehsv)), rel=1e-6)
    assert np.min(np.abs(ev)) < 1e-6 * w  # the integrator x_v


# --------------------------------------------------------------------------------------------------
# Hydraulic natural frequency (Merritt)
# --------------------------------------------------------------------------------------------------


def test_hydraulic_natural_frequency_merritt(merritt_run):
    """w_h = sqrt(beta Ap^2 (1/V_a + 1/V_b) / M_total), Merritt (1967) sec. 6.3 (4 beta Ap^2 / (Vt M)
    at mid stroke). Linearising the whole rig, the complex pair nearest w_h matches it within 1 %:
    the land leakages give the chambers a flow-pressure coefficient (they are tied to the inlet and
    return volumes through conductances) and the piston has viscous friction; both damp the mode
    (zeta ~ 0.05) and shift its modulus by a fraction of a per cent (found: +0.08 %)."""
    p, ts, tr, out, states, inputs = merritt_run
    assert bool(tr.equilibrium_ok)
    pa, ia = as_arrays(p), as_arrays(inputs)
    y0 = state_at(states, 0)
    v0, unravel = ravel_pytree(y0)
    jac = jax.jit(jax.jacfwd(lambda v, pa, ia: ravel_pytree(Rig().rates(0.0, unravel(v), pa, ia))[0]))(v0, pa, ia)
    ev = np.linalg.eigvals(np.asarray(jac))

    c = p.actuator.cylinder
    v_a, v_b = (float(v) for v in cyl.volumes(c, y0.actuator.x_p))
    m_total = float(c.piston_mass) + float(p.load.mass)
    beta = float(p.actuator.fluid.bulk_modulus)
    w_h = np.sqrt(beta * float(c.piston_area) ** 2 * (1.0 / v_a + 1.0 / v_b) / m_total)
    vt = v_a + v_b
    assert abs(float(y0.actuator.x_p)) < 1e-6  # mid stroke: the two forms agree
    assert w_h == pytest.approx(np.sqrt(4.0 * beta * float(c.piston_area) ** 2 / (vt * m_total)), rel=1e-6)

    pairs = ev[ev.imag > 0]
    near = pairs[np.argmin(np.abs(np.abs(pairs) - w_h))]
    assert np.abs(near) == pytest.approx(w_h, rel=1e-2)
    zeta = -near.real / np.abs(near)
    assert 0.0 < zeta < 0.2  # lightly damped, as a hydraulic mode is
    # Friction alone gives Bp / (2 M w_h); the leakage adds to it.
    assert zeta > float(c.friction) / (2.0 * m_total * w_h)


# --------------------------------------------------------------------------------------------------
# Powered null with the ports blocked
# --------------------------------------------------------------------------------------------------


def test_null_chamber_pressure_balances_land_leakage(null_run):
    """At null the critically lapped spool's lands leak P->A and A->T through equal areas; chamber A
    sits where that balance (less the rod-seal leak; no internal leak by symmetry) holds."""
    p, ts, tr, out, states, inputs = null_run
    assert bool(tr.equilibrium_ok)
    s = state_at(states, 0).actuator
    a = p.actuator
    p_in, p_r, p_a, p_b = (float(x) for x in (s.p_inlet, s.p_return, s.p_a, s.p_b))
    assert float(s.mode) == pytest.approx(1.0, abs=1e-12)
    assert p_a == pytest.approx(p_b, rel=1e-9)
    lands = Lands(a, float(s.x_v), float(s.mode))

    def balance(pa):
        return lands.chamber_flows(p_in, p_r, pa, pa)[0]

    p_a_indep = so.brentq(balance, p_r, p_in, xtol=1e-9, rtol=1e-15)
    assert p_a == pytest.approx(p_a_indep, rel=1e-6)
    # The rod-seal leak pulls it below the mean of inlet and return, but only just.
    assert p_r < p_a < 0.5 * (p_in + p_r)
    assert p_a == pytest.approx(0.5 * (p_in + p_r), rel=0.05)


def test_null_steady_state_whole_actuator(null_run):
    """The whole powered null solved independently: pump and line (eq. 1-4) -> inlet check valve ->
    land leakage and pilot path -> return check valve; the compensator at the return pressure."""
    p, ts, tr, out, states, inputs = null_run
    s = state_at(states, 0).actuator
    a = p.actuator
    fl, sup = a.fluid, a.supply
    rho, dpt, mu = float(fl.density), float(fl.laminar_transition), float(fl.viscosity)
    lands = Lands(a, 0.0, 1.0)
    area = np.pi * float(sup.line_diameter) ** 2 / 4

    def static_supply(q):  # eq. (1)-(4) by hand
        vel = q / area
        re = rho * abs(vel) * float(sup.line_diameter) / mu
        f = 64.0 / re if re > 0 else 0.0
        loss = rho * f * (float(sup.line_length) / float(sup.line_diameter)) * vel * abs(vel) / 2.0
        return float(sup.pressure) - 0.5 * rho * vel * abs(vel) - loss

    def residual(u):
        p_s, p_in, p_r, p_c = u * 1e6
        q_s = check_flow(a.inlet_check, p_s - p_in, rho, dpt)
        q_pt = orifice(float(a.ehsv.cd), float(a.ehsv.pilot_leak_area), p_in - p_r, rho, dpt)
        q_into = 2 * lands.q(lands.a_pa, p_in - p_c)
        q_outof = 2 * lands.q(lands.a_at, p_c - p_r)
        # The return line's steady state: its port sits above the system return by its laminar loss.
        q_back = q_outof + q_pt
        r_ret = 128 * mu * float(sup.return_line_length) / (np.pi * float(sup.return_line_diameter) ** 4)
        q_ret = check_flow(a.return_check, p_r - (float(sup.return_pressure) + r_ret * q_back), rho, dpt)
        net_a, _ = lands.chamber_flows(p_in, p_r, p_c, p_c)
        scale = 1e6  # m^3/s -> cm^3/s
        return [(p_s - static_supply(q_s)) / 1e6, (q_s - q_pt - q_into) * scale,
                (q_back - q_ret) * scale, net_a * scale]

    guess = np.array([float(sup.pressure), float(sup.pressure) - 5 * PSI, float(sup.return_pressure) + 105 * PSI,
                      0.5 * float(sup.pressure)]) / 1e6
    p_s, p_in, p_r, p_c = solve(residual, guess) * 1e6
    assert float(out["p_supply_1"][0]) == pytest.approx(p_s, rel=1e-7)
    assert float(s.p_inlet) == pytest.approx(p_in, rel=1e-7)
    assert float(s.p_return) == pytest.approx(p_r, rel=1e-6)
    assert float(s.p_a) == pytest.approx(p_c, rel=1e-6)
    # The return check valve holds the return line just above its cracking pressure (~150 psi gauge).
    assert 150 * PSI < p_r < 160 * PSI
    # Compensator: its spring pressure equals the return pressure.
    r = a.reservoir
    v_res = (p_r - float(r.precharge)) / (float(r.full_pressure) - float(r.precharge)) * float(r.capacity)
    assert float(s.v_reservoir) == pytest.approx(v_res, rel=1e-6)


def test_default_rig_equilibrium_converges():
    """The default rig (50 kg, 1000 N s/m, no spring) at rest at null is an equilibrium (a continuum of
    them along x_p); the equilibrium solve should find one."""
    ts, tr, out, states, inputs = rig_run(RigParams(), 0.0, 2e-3)
    assert bool(tr.equilibrium_ok)
    # Started at rest, it stays there: no start-up transient in the piston or the chambers.
    assert np.max(np.abs(np.asarray(out["vp_1"]))) < 1e-9
    assert np.ptp(np.asarray(out["p_a_1"])) < 1.0  # Pa


# --------------------------------------------------------------------------------------------------
# No-load velocity and stall force at full valve opening
# --------------------------------------------------------------------------------------------------


def test_rated_spool_opening(no_load_run):
    """Static gain of the torque-motor/feedback-spring loop: x_v = Kt i / ((r + b) Kf) = 0.25 mm at 10 mA."""
    p, ts, tr, out, states, inputs = no_load_run
    e = p.actuator.ehsv
    gain = float(e.torque_constant) / ((float(e.flapper_length) + float(e.feedback_length)) * float(e.feedback_spring))
    assert gain * 0.01 == pytest.approx(0.25e-3, rel=1e-12)
    # The spool loop rings down (its closed-loop pair, ~420 rad/s, zeta ~0.2) and settles there.
    np.testing.assert_allclose(out["xv_1"][ts > 0.1], 0.25e-3, rtol=1e-3)
    np.testing.assert_allclose(out["xv_1"][-20:], 0.25e-3, rtol=2e-5)


def test_no_load_velocity(no_load_run):
    """Piston speed at rated opening with no load, against
    (a) the steady flow balance of both chambers with every leakage, solved here (scipy) at the
        simulated inlet/return node pressures and spool position;
    (b) the ideal critically-lapped valve v = Cd w x_v sqrt((P_s - P_t)/rho) / Ap, then corrected by
        hand: the mode-valve port in series with each open land, the friction load Bp v taking
        Bp v / Ap of the valve drop, and the leakage: the open lands carry Ap v plus the flow that the
        piston seal bypasses (the covered lands A->T, P->B have sealed, exp(-x_v / c) ~ 1e-30, and
        the rod-seal leaks of A and B cancel to first order)."""
    p, ts, tr, out, states, inputs = no_load_run
    assert bool(tr.ok) and bool(tr.equilibrium_ok)
    a = p.actuator
    c, e = a.cylinder, a.ehsv
    rho, dpt = float(a.fluid.density), float(a.fluid.laminar_transition)
    ap, bp, k_load = float(c.piston_area), float(c.friction), float(p.load.stiffness)
    cd, w = float(e.cd), float(e.area_gradient)
    idx = np.flatnonzero(ts >= 0.12)
    v_sim = out["vp_1"][idx]
    assert np.all(np.abs(out["xp_1"][idx]) < float(c.half_stroke) - 0.01)  # away from the stops

    v_pred, v_ideal, v_hand = [], [], []
    for k, v in zip(idx, v_sim):
        p_in, p_r, x_v, mode = out["p_inlet_1"][k], out["p_return_1"][k], out["xv_1"][k], out["mode_1"][k]
        lands = Lands(a, x_v, mode)
        f_load = k_load * states.x_load[k]

        def residual(u):
            p_a, p_b, v = u[0] * 1e6, u[1] * 1e6, u[2]
            net_a, net_b = lands.chamber_flows(p_in, p_r, p_a, p_b)
            return [(net_a - ap * v) * 1e4, (net_b + ap * v) * 1e4, (ap * (p_a - p_b) - bp * v - f_load) / 1e3]

        sol = solve(residual, [0.5 * (p_in + p_r) / 1e6 + 0.05, 0.5 * (p_in + p_r) / 1e6 - 0.05, 0.1])
        v_pred.append(sol[2])

        drop = p_in - p_r
        v_ideal.append(cd * w * x_v * np.sqrt(drop / rho) / ap)
        port = float(a.mode_valve.open_area) * mode
        dp_friction = bp * v / ap
        q_open = cd * series(w * x_v, port) * np.sqrt((drop - dp_friction) / rho)
        q_seal = orifice(float(c.leak_cd), float(c.internal_leak_area), dp_friction, rho, dpt)
        v_hand.append((q_open - q_seal) / ap)
    v_pred, v_ideal, v_hand = map(np.asarray, (v_pred, v_ideal, v_hand))

    # (a) quasi-static: only the chambers' compressibility as the inlet pressure drifts down with the
    # supply line's settling (V/beta dp/dt ~ 1e-4 of the flow) separates it from the simulation.
    np.testing.assert_allclose(v_sim, v_pred, rtol=3e-4)
    # (b) the ideal valve is 1 % fast (series port 0.44 %, friction 0.28 %, seal bypass 0.3 %); with the
    # hand corrections it is within the second-order terms and the drift above.
    assert np.all((v_ideal > v_sim) & (v_ideal < 1.015 * v_sim))
    np.testing.assert_allclose(v_sim, v_hand, rtol=5e-4)


def test_stall_force(stall_run):
    """Blocked piston at rated opening: Ap (p_a - p_b) -> Ap (P_s - P_t) at the simulated inlet and
    return node pressures, short of it by the leakage correction (land leakage out of A, into B, and
    across the piston) that the chamber balance solved here gives."""
    p, ts, tr, out, states, inputs = stall_run
    assert bool(tr.ok) and bool(tr.equilibrium_ok)
    a = p.actuator
    ap = float(a.cylinder.piston_area)
    c, beta = a.cylinder, float(a.fluid.bulk_modulus)
    # The valve's opening stops the pressure line's flow at once: the surge (water hammer) rings in
    # the line's first mode (52 Hz, damping ratio about 0.03) for a few tenths of a second, and the
    # chambers' compressibility V / beta dp/dt (about 1e-4 of the force) takes its share; dp/dt from
    # central differences of the simulated pressures.
    dpa, dpb = np.gradient(out["p_a_1"], ts), np.gradient(out["p_b_1"], ts)
    idx = np.flatnonzero(ts >= 0.1)
    for k in idx[::20]:
        p_in, p_r, x_v, mode = out["p_inlet_1"][k], out["p_return_1"][k], out["xv_1"][k], out["mode_1"][k]
        lands = Lands(a, x_v, mode)
        v = out["vp_1"][k]
        x = out["xp_1"][k]
        cap_a = (float(c.dead_volume_a) + ap * (float(c.half_stroke) + x)) / beta
        cap_b = (float(c.dead_volume_b) + ap * (float(c.half_stroke) - x)) / beta

        def residual(u):
            net_a, net_b = lands.chamber_flows(p_in, p_r, u[0] * 1e6, u[1] * 1e6)
            return [(net_a - ap * v - cap_a * dpa[k]) * 1e6, (net_b + ap * v - cap_b * dpb[k]) * 1e6]

        sol = solve(residual, [p_in / 1e6 - 0.1, p_r / 1e6 + 0.1])
        f_pred = ap * (sol[0] - sol[1]) * 1e6
        f_sim = ap * (out["p_a_1"][k] - out["p_b_1"][k])
        f_ideal = ap * (p_in - p_r)
        assert f_sim == pytest.approx(f_pred, rel=1e-5)
        assert 0.0 < (f_ideal - f_sim) / f_ideal < 5e-3  # leakage correction, ~0.2 %
        # The lug carries it all (the piston is at rest).
        assert out["force_1"][k] == pytest.approx(f_sim, rel=1e-4)
    # At rest but for the ringing: the lug stretches with the force's swing, at the line's 52 Hz.
    swing = 0.5 * ap * np.ptp((out["p_a_1"] - out["p_b_1"])[idx])
    bound = 2 * np.pi * 52.0 * swing / float(a.attachment.lug_stiffness)
    assert np.max(np.abs(out["vp_1"][idx])) < 1.5 * bound


# --------------------------------------------------------------------------------------------------
# Mass conservation
# --------------------------------------------------------------------------------------------------


def _random_states(rng, a: Actuator, n):
    ps = float(a.supply.pressure)
    u = lambda lo, hi: jnp.asarray(rng.uniform(lo, hi, n))  # noqa: E731
    e, c = a.ehsv, a.cylinder
    lines = lambda: jnp.asarray(rng.uniform(-1.0, 1.0, (n, 3, line.N_MODES + 1))) * jnp.array([ps, 1e-4, 1e-4])[:, None]  # noqa: E731
    return ActuatorState(
        supply_line=lines(), return_line=lines(), p_inlet=u(0.0, 1.05 * ps), p_return=u(0.0, 0.2 * ps),
        v_reservoir=u(0.0, float(a.reservoir.capacity)), p_a=u(0.0, ps), p_b=u(0.0, ps),
        x_p=u(-0.99 * float(c.half_stroke), 0.99 * float(c.half_stroke)), v_p=u(-0.2, 0.2),
        theta=u(-1e-3, 1e-3), omega=u(-1.0, 1.0), x_v=u(-float(e.spool_stroke), float(e.spool_stroke)),
        v_v=u(-0.05, 0.05), p_pilot=u(-2e6, 2e6), mode=u(0.0, 1.0),
    )


@pytest.mark.parametrize("air_fraction", [0.0, 0.02])
def test_mass_conservation_pointwise(air_fraction):
    """sum_k (V_k / beta_k) dp_k/dt + dV_k/dt over inlet line, return line, chambers A and B (their
    volumes change by +-Ap v_p) and the compensator equals q_supply - q_return - q_external."""
    rng = np.random.default_rng(1)
    a = as_arrays(replace(Actuator(), "fluid.air_fraction", air_fraction))
    n = 200
    states = _random_states(rng, a, n)
    drives = Drive(current=jnp.asarray(rng.uniform(-0.01, 0.01, n)),
                   stagnation=jnp.asarray(rng.uniform(0.0, 1.0, n)) * a.supply.pressure,
                   solenoid=jnp.asarray(rng.uniform(0.0, 1.0, n)), jam=jnp.zeros(n))
    x_att, v_att = jnp.asarray(rng.uniform(-0.05, 0.05, n)), jnp.asarray(rng.uniform(-0.2, 0.2, n))
    rates, aux = jax.jit(jax.vmap(actuator_rates, (None, 0, 0, 0, 0)))(a, states, drives, x_att, v_att)

    beta = lambda p: np.asarray(fcsjax.physics.components.fluid.bulk_modulus(a.fluid, p))  # noqa: E731
    c = a.cylinder
    ap = float(c.piston_area)
    # Chamber volumes written out (x_p from mid stroke, + extends into B), not taken from fcsjax, so that
    # the geometry has to agree with the displacement flow +-Ap v_p in the rates.
    x_p, vp = np.asarray(states.x_p), np.asarray(states.v_p)
    v_a = float(c.dead_volume_a) + ap * (float(c.half_stroke) + x_p)
    v_b = float(c.dead_volume_b) + ap * (float(c.half_stroke) - x_p)
    terms = [
        float(a.lines.inlet_volume) / beta(states.p_inlet) * np.asarray(rates.p_inlet),
        float(a.lines.return_volume) / beta(states.p_return) * np.asarray(rates.p_return),
        v_a / beta(states.p_a) * np.asarray(rates.p_a) + ap * vp,
        v_b / beta(states.p_b) * np.asarray(rates.p_b) - ap * vp,
        np.asarray(rates.v_reservoir),
    ]
    stored = sum(terms)
    net_in = np.asarray(aux["q_supply"]) - np.asarray(aux["q_return"]) - np.asarray(aux["q_external"])
    # Rounding: relative to the largest flow in the balance (piston displacement up to 5e-4 m^3/s).
    scale = np.max(np.abs(np.stack(terms)), axis=0) + np.abs(net_in) + ap * np.abs(vp)
    np.testing.assert_array_less(np.abs(stored - net_in), 1e-11 * scale)
    # The check is not vacuous: the states are far from steady.
    assert np.median(np.abs(terms[0])) > 1e-6
