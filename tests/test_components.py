"""Component functions: values against independent formulas, and gradients at their hard spots.

Gradients are checked with ``jax.test_util.check_grads`` (forward and reverse mode against central
finite differences) at exactly the points where a naive hydraulic model has a kink or an infinite
slope: zero pressure drop across an orifice, check-valve cracking and full opening, hard-stop contact,
the mode valve's switch pressures, an empty compensator, near-vacuum with entrained air. Each function
is wrapped in dimensionless variables (a pressure in units of its transition width, a position in
units of the contact width) so that the finite-difference step and the default tolerances mean the
same thing everywhere.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from fcsjax.physics import smooth as _smooth
from fcsjax.physics.components import check_valves, cylinder, ehsv, fluid, mode_valve, reservoir, supply
from fcsjax.physics.params import Actuator, CheckValve, Fluid, ModeValve, Reservoir, Supply

PSI = 6894.757293168361
EPS = 1e-6  # finite-difference step in the dimensionless variables


def grads_ok(f, *args):
    """check_grads in both modes, and the gradient itself finite."""
    args = tuple(jnp.asarray(a, dtype=jnp.float64) for a in args)
    check_grads(f, args, order=1, modes=["fwd", "rev"], eps=EPS)
    g = jax.grad(lambda *a: jnp.sum(f(*a)), argnums=tuple(range(len(args))))(*args)
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in g)
    assert bool(jnp.all(jnp.isfinite(f(*args))))
    return g


# --------------------------------------------------------------------------------------------------
# Orifice law, signed square root
# --------------------------------------------------------------------------------------------------

FL = Fluid()
DPT = FL.laminar_transition


@pytest.mark.parametrize("u", [0.0, 1e-3, -1e-3, 0.3, -1.0, 1.0, 5.0, -40.0])
def test_signed_sqrt_grads(u):
    f = lambda u: _smooth.signed_sqrt(u * DPT, DPT) / math.sqrt(DPT)  # noqa: E731
    grads_ok(f, u)


@pytest.mark.parametrize("u", [0.0, 1e-4, -1e-4, 0.5, -2.0, 400.0])
def test_orifice_flow_grads(u):
    q_ref = 0.61 * 1e-6 * math.sqrt(2 * DPT / FL.density)
    f = lambda u: _smooth.orifice_flow(0.61, 1e-6, u * DPT, FL.density, DPT) / q_ref  # noqa: E731
    grads_ok(f, u)


def test_signed_sqrt_values():
    dpt = DPT
    # Laminar through zero: slope 1/sqrt(dp_t), odd.
    assert float(_smooth.signed_sqrt(0.0, dpt)) == 0.0
    assert float(jax.grad(_smooth.signed_sqrt)(0.0, dpt)) == pytest.approx(1.0 / math.sqrt(dpt), rel=1e-12)
    for dp in (1e3, 7e4, 3e6):
        assert float(_smooth.signed_sqrt(-dp, dpt)) == -float(_smooth.signed_sqrt(dp, dpt))
    # Turbulent far from zero: sqrt(dp) within (dp_t/dp)^2 / 4.
    for dp in (1e6, 1e7, 2e7):
        rel = float(_smooth.signed_sqrt(dp, dpt)) / math.sqrt(dp) - 1.0
        assert abs(rel) <= 0.25 * (dpt / dp) ** 2 * 1.0001
    q = float(_smooth.orifice_flow(0.61, 1e-6, 1e7, 850.0, dpt))
    assert q == pytest.approx(0.61 * 1e-6 * math.sqrt(2 * 1e7 / 850.0), rel=1e-4)


# --------------------------------------------------------------------------------------------------
# Check valves, eq. (5)
# --------------------------------------------------------------------------------------------------

CHECKS = {"inlet": CheckValve(), "return": Actuator().return_check, "anticavitation": Actuator().anticavitation}


@pytest.mark.parametrize("name", list(CHECKS))
@pytest.mark.parametrize("where", [-0.5, 0.0, 0.5, 1.0, 3.0])
def test_check_valve_grads(name, where):
    """Below cracking (-0.5), at cracking (0), half open (0.5), at full opening (1), beyond (3);
    ``where`` in units of full_open above cracking."""
    cv = CHECKS[name]
    q_ref = cv.cd * cv.area * math.sqrt(2 * (cv.cracking + cv.full_open) / FL.density)

    def f(u, p_down):
        dp = cv.cracking + u * cv.full_open
        return check_valves.flow(cv, FL, p_down * 1e6 + dp, p_down * 1e6) / q_ref

    grads_ok(f, where, 2.0)


@pytest.mark.parametrize("name", list(CHECKS))
def test_check_valve_values(name):
    cv = CHECKS[name]
    full = lambda dp: cv.cd * cv.area * math.sqrt(2 * dp / FL.density)  # noqa: E731
    # Downstream at gauge zero so that the pressure drop is exactly the one named.
    flow = lambda dp: float(check_valves.flow(cv, FL, dp, 0.0))  # noqa: E731
    slope = lambda dp: float(jax.grad(lambda d: check_valves.flow(cv, FL, d, 0.0))(dp))  # noqa: E731
    # Shut below cracking and in reverse, with zero slope: exactly no flow.
    for dp in (-1e6, -1.0, 0.0, 0.5 * cv.cracking, cv.cracking):
        assert flow(dp) == 0.0
        assert slope(dp) == 0.0
    # Full discharge coefficient from cracking + full_open on (laminar regularisation aside).
    for dp in (cv.cracking + cv.full_open, 1e6, 1e7):
        reg = (1 + (DPT / dp) ** 2) ** -0.25
        assert flow(dp) == pytest.approx(full(dp) * reg, rel=1e-12)
    # In between: the cubic ramp of Cd, C1 at both ends (zero slope of the ramp at each).
    u = 0.5
    dp = cv.cracking + u * cv.full_open
    reg = (1 + (DPT / dp) ** 2) ** -0.25
    assert flow(dp) == pytest.approx(full(dp) * reg * (3 * u**2 - 2 * u**3), rel=1e-12)
    dps = cv.cracking + np.linspace(0.0, 1.5, 31) * cv.full_open
    qs = np.array([flow(d) for d in dps])
    assert np.all(np.diff(qs) > 0)


# --------------------------------------------------------------------------------------------------
# Hard stops, contact depth
# --------------------------------------------------------------------------------------------------

W = 1e-4  # m, contact width


@pytest.mark.parametrize("u", [-2.0, -0.5, 0.0, 0.5, 1.0, 3.0])
def test_contact_depth_grads(u):
    grads_ok(lambda u: _smooth.contact_depth(u * W, W) / W, u)


def test_contact_depth_values():
    cd = lambda x: float(_smooth.contact_depth(x, W))  # noqa: E731
    assert cd(-1e-3) == 0.0 and cd(0.0) == 0.0
    assert cd(0.5 * W) == pytest.approx(0.125 * W, rel=1e-12)
    assert cd(W) == pytest.approx(0.5 * W, rel=1e-12)
    assert cd(5 * W) == pytest.approx(4.5 * W, rel=1e-12)
    # C1 at 0 and at W.
    g = jax.grad(_smooth.contact_depth)
    assert float(g(0.0, W)) == 0.0
    assert float(g(W * (1 - 1e-12), W)) == pytest.approx(1.0, abs=1e-9)
    assert float(g(W * (1 + 1e-12), W)) == 1.0


C = Actuator().cylinder
K_STOP, B_STOP, X_STOP = C.stop_stiffness, C.stop_damping, C.half_stroke


def stop_force(u, v):
    """Hard-stop force with the piston ``u`` contact widths beyond the upper stop, at ``v`` m/s, in units
    of the force at one width's penetration."""
    return _smooth.hard_stop_force(X_STOP + u * W, v, -X_STOP, X_STOP, K_STOP, B_STOP, W) / (K_STOP * W)


@pytest.mark.parametrize("u", [-10.0, -0.5, 0.0, 0.5, 1.0, 3.0])
@pytest.mark.parametrize("v", [0.0, 0.1, -0.1])
def test_hard_stop_grads(u, v):
    """Away (-10), approaching (-0.5), exactly at the stop (0), inside the rounded contact (0.5),
    at its end (1) and in full contact (3)."""
    grads_ok(stop_force, u, v)


def test_hard_stop_values():
    f = lambda x, v: float(_smooth.hard_stop_force(x, v, -X_STOP, X_STOP, K_STOP, B_STOP, W))  # noqa: E731
    # No force at all away from the stops, whatever the velocity.
    for x in (-0.9 * X_STOP, 0.0, X_STOP - 1e-9, X_STOP):
        assert f(x, 0.3) == 0.0 and f(x, -0.3) == 0.0
    # Deep contact: linear spring on (penetration - W/2), damping gated by pen/(pen + W).
    pen = 20 * W
    depth = pen - 0.5 * W
    gate = depth / (depth + W)
    assert f(X_STOP + pen, 0.0) == pytest.approx(-K_STOP * depth, rel=1e-12)
    assert f(X_STOP + pen, 0.2) == pytest.approx(-K_STOP * depth - B_STOP * 0.2 * gate, rel=1e-12)
    # The lower stop mirrors the upper one.
    assert f(-X_STOP - pen, 0.0) == pytest.approx(K_STOP * depth, rel=1e-12)
    assert f(-X_STOP - pen, -0.2) == pytest.approx(K_STOP * depth + B_STOP * 0.2 * gate, rel=1e-12)


# --------------------------------------------------------------------------------------------------
# Effective bulk modulus with entrained air
# --------------------------------------------------------------------------------------------------


def test_bulk_modulus_without_air_is_constant():
    fl = Fluid()
    assert fl.air_fraction == 0.0
    for p in (-9e4, 0.0, 1e5, 3e6, 2.1e7, 4e7):
        assert float(fluid.bulk_modulus(fl, p)) == fl.bulk_modulus


def independent_bulk_modulus(fl: Fluid, p):
    """beta = -V dp/dV of one unit of liquid (at atmospheric pressure) with a0 of free air: liquid
    V_L(p) = exp(-p / beta_f) (constant tangent modulus), air V_air = a0 pa / P_abs (Boyle, isothermal);
    dV/dp by a central difference."""
    pa, a0, bf = fl.atmospheric_pressure, fl.air_fraction, fl.bulk_modulus

    def volume(p):
        return math.exp(-p / bf) + a0 * pa / (p + pa)

    h = 1e-5 * (p + pa)
    dvdp = (volume(p + h) - volume(p - h)) / (2 * h)
    return -volume(p) / dvdp


@pytest.mark.parametrize("a0", [0.005, 0.02, 0.1])
@pytest.mark.parametrize("p", [-5e4, 0.0, 2e5, 1e6, 5e6, 2.07e7])
def test_bulk_modulus_with_air_against_isothermal_model(a0, p):
    fl = Fluid(air_fraction=a0)
    beta = float(fluid.bulk_modulus(fl, p))
    # The model takes the air-to-liquid volume ratio with the liquid at its atmospheric volume, so the
    # air's share of the compliance is off by the liquid's own strain p / beta_f: a relative error of
    # at most (p / beta_f) * (air share of 1/beta). The smooth 1 kPa floor on P_abs adds ~1e-4 at most
    # at these pressures.
    bf, p_abs = fl.bulk_modulus, p + fl.atmospheric_pressure
    x = a0 * fl.atmospheric_pressure / p_abs
    air_share = (x / p_abs) / (1.0 / bf + x / p_abs)
    bound = abs(p) / bf * air_share + 2e-4
    assert beta == pytest.approx(independent_bulk_modulus(fl, p), rel=bound)
    assert beta < fl.bulk_modulus


def test_bulk_modulus_with_air_limits():
    fl = Fluid(air_fraction=0.01)
    # At atmospheric pressure 1 % of air dominates: beta ~ P_abs (1 + a0) / a0 (~10 MPa, not 1.4 GPa).
    assert float(fluid.bulk_modulus(fl, 0.0)) == pytest.approx(fl.atmospheric_pressure * 1.01 / 0.01, rel=0.01)
    # At 3000 psi the air is squeezed to a0 pa / P ~ 5e-5 and beta is within 1.5 % of the liquid's.
    assert float(fluid.bulk_modulus(fl, 3000 * PSI)) == pytest.approx(fl.bulk_modulus, rel=0.015)
    ps = np.linspace(0.0, 2e7, 50)
    betas = np.array([float(fluid.bulk_modulus(fl, p)) for p in ps])
    assert np.all(np.diff(betas) > 0)


@pytest.mark.parametrize("p", [-1.2e5, -1.0e5, -9e4, 0.0, 1e5, 2e7])
def test_bulk_modulus_with_air_grads(p):
    """From below vacuum (the smooth 1 kPa floor) to system pressure; p in units of 1 bar."""
    fl = Fluid(air_fraction=0.02)
    grads_ok(lambda u: fluid.bulk_modulus(fl, u * 1e5) / fl.bulk_modulus, p / 1e5)


# --------------------------------------------------------------------------------------------------
# Mode valve, reservoir
# --------------------------------------------------------------------------------------------------

MV = ModeValve()


@pytest.mark.parametrize("where", [-0.2, 0.0, 0.5, 1.0, 1.5])
@pytest.mark.parametrize("solenoid", [0.0, 0.5, 1.0])
def test_mode_valve_target_grads(where, solenoid):
    """Pilot pressure at ``where`` (units of switch_high - switch_low above switch_low)."""
    span = MV.switch_high - MV.switch_low
    p_r = 1e6

    def f(u, sol):
        return mode_valve.target(MV, sol, p_r + MV.switch_low + u * span, p_r)

    grads_ok(f, where, solenoid)


def test_mode_valve_target_values():
    p_r = 1e6
    t = lambda sol, pilot: float(mode_valve.target(MV, sol, p_r + pilot, p_r))  # noqa: E731
    assert t(1.0, MV.switch_low) == 0.0
    assert t(1.0, MV.switch_high) == 1.0
    assert t(1.0, 0.5 * (MV.switch_low + MV.switch_high)) == pytest.approx(0.5, abs=1e-12)
    assert t(1.0, 3000 * PSI) == 1.0
    # Electrical loss (solenoid off) or hydraulic loss (no pilot pressure): damped.
    assert t(0.0, 3000 * PSI) == 0.0
    assert t(1.0, 0.0) == 0.0
    # Areas: ports open and no interconnection when active; damping orifice or bypass when not.
    port, inter = mode_valve.areas(MV, 1.0)
    assert float(port) == MV.open_area and float(inter) == 0.0
    port, inter = mode_valve.areas(MV, 0.0)
    assert float(port) == 0.0 and float(inter) == MV.damping_area
    port, inter = mode_valve.areas(ModeValve(bypass=1.0), 0.0)
    assert float(inter) == MV.bypass_area


R = Reservoir()


@pytest.mark.parametrize("frac", [0.0, 0.005, 0.01, 0.02, 0.03, 0.5])
def test_reservoir_pressure_grads(frac):
    """Near empty (the pressure falls to 0 over the last 2 % of capacity) and half full; the volume in
    units of that 2 % band."""
    band = 0.02 * R.capacity
    grads_ok(lambda u: reservoir.pressure(R, u * band) / R.full_pressure, frac * R.capacity / band)


def test_reservoir_pressure_values():
    p = lambda frac: float(reservoir.pressure(R, frac * R.capacity))  # noqa: E731
    assert p(0.0) == 0.0
    assert p(1.0) == pytest.approx(R.full_pressure, rel=1e-12)
    assert p(0.5) == pytest.approx(0.5 * (R.precharge + R.full_pressure), rel=1e-12)
    assert p(0.02) == pytest.approx(R.precharge + 0.02 * (R.full_pressure - R.precharge), rel=1e-12)
    assert 0.0 < p(0.01) < p(0.02)
    assert float(reservoir.flow(R, p(0.3), 0.3 * R.capacity)) == 0.0


# --------------------------------------------------------------------------------------------------
# Hydraulic system, eq. (1)-(4)
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("lpm", [0.0, 1.0, 10.0, 30.0])
def test_supply_static_pressure_by_hand(lpm):
    """p = p0 - rho V^2/2 - rho h_l, h_l = f (L/D) V^2/2, f = 64/Re, Re = rho V D / mu (eq. 1-4)."""
    s, fl = Supply(), Fluid()
    q = lpm * 1e-3 / 60.0
    area = math.pi * s.line_diameter**2 / 4.0
    vel = q / area
    if q > 0:
        re = fl.density * vel * s.line_diameter / fl.viscosity
        f = 64.0 / re
        h_l = f * (s.line_length / s.line_diameter) * vel**2 / 2.0
    else:
        h_l = 0.0
    expected = s.pressure - 0.5 * fl.density * vel**2 - fl.density * h_l
    assert float(supply.static_pressure(s, fl, q, s.pressure)) == pytest.approx(expected, rel=1e-12, abs=1e-6)


def test_supply_line_constants_by_hand():
    s, fl = Supply(), Fluid()
    # Hagen-Poiseuille: the laminar loss is linear in the flow, 128 mu L / (pi D^4) per unit flow.
    r = 128 * fl.viscosity * s.line_length / (math.pi * s.line_diameter**4)
    assert float(supply.line_resistance(s, fl)) == pytest.approx(r, rel=1e-12)
    # The pressure line's steady state is the static pressure (eq. 1-4), exactly.
    from fcsjax.physics.components import line

    q = 2e-4
    k = supply.pressure_line(s, fl)
    p_pump = float(supply.pump_pressure(s, fl, q, s.pressure))
    x = line.steady_state(k, p_pump, q)
    ps = float(supply.static_pressure(s, fl, q, s.pressure))
    assert float(line.port_pressure(k, x, p_pump)) == pytest.approx(ps, rel=1e-12)


@pytest.mark.parametrize("lpm", [0.0, 0.01, 5.0, -1.0])
def test_supply_static_pressure_grads(lpm):
    s, fl = Supply(), Fluid()
    grads_ok(lambda u: supply.static_pressure(s, fl, u * 1e-3 / 60.0, s.pressure) / s.pressure, lpm)


# --------------------------------------------------------------------------------------------------
# Servovalve second stage, cylinder geometry
# --------------------------------------------------------------------------------------------------


def test_metering_areas():
    e = Actuator().ehsv
    leak = e.area_gradient * e.radial_clearance
    # At null the four lands leak equally (critically lapped, radial clearance only).
    areas = [float(a) for a in ehsv.metering_areas(e, 0.0)]
    assert np.allclose(areas, areas[0], rtol=1e-12)
    assert areas[0] == pytest.approx(leak, rel=5e-3)
    # At rated opening P->A and B->T are open by w x_v, the covered P->B and A->T have sealed.
    x = float(ehsv.static_gain(e)) * e.rated_current
    a_pa, a_at, a_pb, a_bt = (float(a) for a in ehsv.metering_areas(e, x))
    assert a_pa == pytest.approx(e.area_gradient * x, rel=1e-9)
    assert a_bt == a_pa
    assert a_at < 1e-6 * leak and a_pb == a_at
    # Each land's area grows at w / 2 at null, so the load flow gain there is the nominal w.
    slope = jax.grad(lambda x: ehsv.metering_areas(e, x)[0] - ehsv.metering_areas(e, x)[1])(0.0)
    assert float(slope) == pytest.approx(e.area_gradient, rel=1e-9)
    # The documented rating: about 12 L/min at 1000 psi valve drop.
    assert float(ehsv.rated_flow(e, Fluid(), 1000 * PSI)) * 6e4 == pytest.approx(12.0, rel=0.05)


@pytest.mark.parametrize("u", [-1.0, 0.0, 1e-3, 1.0])
def test_metering_area_grads(u):
    e = Actuator().ehsv
    grads_ok(lambda u: jnp.stack(ehsv.metering_areas(e, u * e.spool_stroke)) / (e.area_gradient * e.spool_stroke), u)


def test_cylinder_volumes():
    c = Actuator().cylinder
    for x in (-c.half_stroke, 0.0, 0.013, c.half_stroke):
        v_a, v_b = (float(v) for v in cylinder.volumes(c, x))
        total = c.dead_volume_a + c.dead_volume_b + 2 * c.piston_area * c.half_stroke
        assert v_a + v_b == pytest.approx(total, rel=1e-12)
    v_a, v_b = cylinder.volumes(c, -c.half_stroke)
    assert float(v_a) == pytest.approx(c.dead_volume_a, rel=1e-9)
    # Chamber A fills as the piston extends.
    assert float(jax.grad(lambda x: cylinder.volumes(c, x)[0])(0.0)) == c.piston_area

