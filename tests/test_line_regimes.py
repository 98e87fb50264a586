"""The lines' options of issue 38 (each off by default: the paper's laminar line):

- ``Rig/ActiveActive(line_friction="blended")`` (``line.rates(..., turbulent=True)``): the steady
  friction follows the Reynolds number, laminar (64 / Re) up to Re 2000, Blasius (0.316 Re^-0.25)
  from Re 4000, a C1 cubic blend between. The line's steady drop, found here by solving its rates for
  rest (not from its closed-form steady state), against Hagen-Poiseuille and against Darcy-Weisbach
  with Blasius's factor, both written out here; continuous and differentiable across the transition;
- ``Rig/ActiveActive(line_modulus="local")`` (``line.rates(..., beta=supply.line_modulus(...))``): each
  line's capacitance from the oil's modulus with entrained air at the line's mean pressure, against
  the isothermal entrained-air law written out here, and the line's resonances against the exact
  laminar line's at that modulus (scipy's Bessel functions, tests/test_line.py); without air it
  changes nothing;
- a rig simulation with the options on runs, and its derivatives are finite.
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
from jax.test_util import check_grads
from test_line import exact

from fcsjax import Rig, RigInputs, RigParams, simulate
from fcsjax.physics.components import line, supply
from fcsjax.physics.params import Fluid, Supply, as_arrays, get, replace
from fcsjax.physics.signals import Step
from fcsjax.solve.simulate import SolverConfig, simulate_arrays

FL = Fluid()
PSI = 6894.757293168361

# (length, bore) of the pressure and the return line, from the defaults
LINES = {"pressure": (Supply().line_length, Supply().line_diameter),
         "return": (Supply().return_line_length, Supply().return_line_diameter)}


def _flow_at(re, diameter, fluid=FL):
    """The flow (m^3/s) at Reynolds number ``re``: Re = rho v D / mu, v = Q / (pi D^2 / 4)."""
    return re * fluid.viscosity * (math.pi * diameter**2 / 4) / (fluid.density * diameter)


def _coefficients(which, fluid=FL):
    s = Supply()
    return supply.pressure_line(s, fluid) if which == "pressure" else supply.return_line(s, fluid)


def _rest(k, p0, q, turbulent):
    """The line's state at rest with port flow ``q``: its rates solved for zero by scipy (hybrid Powell),
    from the laminar line's closed-form rest, on the O(1)-scaled state."""
    scale = np.asarray(line.scales(k, p0, 1e-4)).reshape(-1)
    shape = k["kap"].shape

    def residual(u):
        x = jnp.asarray(u * scale).reshape(3, *shape)
        return np.asarray(line.rates(k, x, p0, q, turbulent)).reshape(-1) / scale

    start = np.asarray(line.steady_state(k, p0, q)).reshape(-1) / scale
    sol = so.root(residual, start, method="hybr", tol=1e-14)  # may stop on "no further improvement":
    assert np.max(np.abs(residual(sol.x))) < 1e-9  # at rest to rounding (the rates in 1/s of each scale)
    return jnp.asarray(sol.x * scale).reshape(3, *shape)


@pytest.mark.parametrize("which", sorted(LINES))
@pytest.mark.parametrize("re", [1000.0, 1900.0, 4000.0, 8000.0, 30000.0])
def test_steady_drop_against_hagen_poiseuille_and_blasius(which, re):
    """Below Re 2000 the blended line's drop is Hagen-Poiseuille's 128 mu L Q / (pi D^4), from Re 4000
    Darcy-Weisbach's f (L / D) rho v^2 / 2 with Blasius's f = 0.316 Re^-0.25: the blend's weight is 0
    and 1 there exactly, so both hold to the solve's rounding (1e-9). The laminar default keeps
    Hagen-Poiseuille at every Re."""
    length, diameter = LINES[which]
    q = _flow_at(re, diameter)
    v = q / (math.pi * diameter**2 / 4)
    laminar = 128 * FL.viscosity * length * q / (math.pi * diameter**4)
    blasius = 0.316 * re**-0.25 * length / diameter * FL.density * v**2 / 2
    expected = laminar if re < 2000 else blasius
    p0 = 2e7
    k = _coefficients(which)
    for turbulent, want in ((True, expected), (False, laminar)):
        x = _rest(k, p0, q, turbulent)
        drop = p0 - float(line.port_pressure(k, x, p0))
        assert drop == pytest.approx(want, rel=1e-9), (turbulent, drop, want)
        assert float(line.source_flow(k, x)) == pytest.approx(q, rel=1e-9)
        # the closed-form rest is the same state
        gap = np.abs(np.asarray(line.steady_state(k, p0, q, turbulent)) - np.asarray(x)) / np.asarray(line.scales(k, p0, q))
        assert gap.max() < 1e-8
    if re >= 4000:  # the turbulent drop is the larger: the option is felt
        assert blasius > 1.3 * laminar


def test_static_pressure_takes_the_blend():
    """supply.static_pressure (the pump less the line's loss) with the option on is the line's rest,
    and at 20 L/min (Re 3800) the drop is between the laminar and the Blasius one."""
    s, q = Supply(), 20e-3 / 60
    k = supply.pressure_line(s, FL)
    p_pump = float(supply.pump_pressure(s, FL, q, s.pressure))
    x = _rest(k, p_pump, q, True)
    port = float(supply.static_pressure(s, FL, q, s.pressure, "blended"))
    assert port == pytest.approx(float(line.port_pressure(k, x, p_pump)), rel=1e-12)
    d, length = s.line_diameter, s.line_length
    re = FL.density * q / (math.pi * d**2 / 4) * d / FL.viscosity
    v = q / (math.pi * d**2 / 4)
    drop = p_pump - port
    laminar = 128 * FL.viscosity * length * q / (math.pi * d**4)
    blasius = 0.316 * re**-0.25 * length / d * FL.density * v**2 / 2
    assert 3700 < re < 3900 and laminar < drop < blasius


def test_friction_factor_is_continuous_and_differentiable_across_the_transition():
    """The Darcy factor from Re 100 to 1e5: equal to 64 / Re and to Blasius outside the transition,
    between them inside; continuous (no step between neighbours at 1e-4 spacing in log Re larger than
    the slope allows); the line's drop differentiable in the flow, its derivative finite at zero flow
    and continuous at the blend's ends (left and right derivatives agree), checked against finite
    differences in forward and reverse mode inside the transition."""
    re = np.logspace(2, 5, 30001)
    f = np.asarray(line.friction_factor(jnp.asarray(re)))
    lam, bla = 64 / re, 0.316 * re**-0.25
    np.testing.assert_allclose(f[re <= 2000], lam[re <= 2000], rtol=1e-13)
    np.testing.assert_allclose(f[re >= 4000], bla[re >= 4000], rtol=1e-13)
    mid = (re > 2000) & (re < 4000)
    assert np.all((f[mid] > np.minimum(lam, bla)[mid]) & (f[mid] < np.maximum(lam, bla)[mid]))
    slope = np.abs(np.diff(np.log(f)) / np.diff(np.log(re)))
    assert slope.max() < 3.0  # a jump would show as a slope of hundreds at this spacing
    for r in (2000.0, 4000.0):  # the blend's ends: the two sides meet
        below, above = (float(line.friction_factor(r * (1 + e))) for e in (-1e-12, 1e-12))
        assert below == pytest.approx(above, rel=1e-10)
    k = _coefficients("pressure")

    def drop(q):
        return line.steady_resistance(k, q, True) * q * LINES["pressure"][0]

    grad = jax.grad(drop)
    for q in (0.0, 1e-9, *(_flow_at(r, LINES["pressure"][1]) for r in (2000.0, 3000.0, 4000.0))):
        assert np.isfinite(float(grad(q)))
        assert np.isfinite(float(grad(-q)))
    for r in (2000.0, 4000.0):
        q = _flow_at(r, LINES["pressure"][1])
        left, right = float(grad(q * (1 - 1e-9))), float(grad(q * (1 + 1e-9)))
        assert left == pytest.approx(right, rel=1e-6)
    for r in (2500.0, 3000.0, 3500.0):
        q = _flow_at(r, LINES["pressure"][1])
        check_grads(lambda u: drop(u * q) / 1e5, (1.0,), order=1, modes=["fwd", "rev"])
    # the laminar default: the same linear loss at every flow
    for r in (500.0, 3000.0, 30000.0):
        q = _flow_at(r, LINES["pressure"][1])
        assert float(line.steady_resistance(k, q)) == float(k["r_steady"])


# --------------------------------------------------------------------------------------------------
# On the rig
# --------------------------------------------------------------------------------------------------

PATHS = ("fluid.viscosity", "fluid.density", "fluid.air_fraction", "supply.line_diameter", "supply.line_length")


# 49 s of a 2-core default run (a rig solve with both options and its forward derivatives): slow. The
# default run checks each option against its formula above and the default field unchanged.
@pytest.mark.slow
def test_rig_with_the_options_runs_and_its_derivatives_are_finite():
    """The rig under rated current (10 mA) for 50 ms, its pressure line with the blended friction:
    the run succeeds; while the ram draws its full flow (Re above 4000 at its peak), from 15 ms (the
flow's rise and a round trip of the line's waves) on, the port sits lower
    than with the laminar line by the turbulent drop's excess (more than 100 kPa, where the laminar
    line's whole drop is about 250 kPa). With both options on and 5 % air in the oil, forward-mode
    derivatives of the ram's position and the port pressure with respect to the oil's and the line's
    parameters are finite and felt."""
    inputs = RigInputs(current=Step(time=1e-3, after=10e-3))
    ts = np.linspace(0.0, 0.05, 51)
    runs = {}
    for name in line.FRICTIONS:
        tr = simulate(RigParams(), inputs, ts, system=Rig(line_friction=name))
        assert bool(tr.ok), tr.message
        runs[name] = {k: np.asarray(v) for k, v in tr.outputs.items()}
    s = RigParams().actuator.supply
    q = runs["blended"]["q_supply_1"]
    re = FL.density * q.max() * s.line_diameter / (FL.viscosity * math.pi * s.line_diameter**2 / 4)
    assert re > 4000
    drawing = (q > _flow_at(3000.0, s.line_diameter)) & (ts > 0.015)  # once the flow has run a round trip
    assert drawing.sum() > 10
    excess = runs["laminar"]["p_supply_1"][drawing] - runs["blended"]["p_supply_1"][drawing]
    print(f"peak Re {re:.0f}; the blended line's port lower by {excess.min() / 1e3:.0f}-{excess.max() / 1e3:.0f} kPa")
    assert excess.min() > 1e5

    p = as_arrays(replace(RigParams(), "actuator.fluid.air_fraction", 0.05))
    x0 = jnp.stack([get(p, f"actuator.{path}") for path in PATHS])
    arrays = as_arrays(inputs)

    def ends(x):
        q = p
        for k, path in enumerate(PATHS):
            q = replace(q, f"actuator.{path}", x[k])
        tr = simulate_arrays(Rig(line_friction="blended", line_modulus="local"), q, arrays, jnp.asarray(ts), None,
                             SolverConfig(adjoint="forward"))
        return jnp.stack([tr.outputs["xp_1"][-1] / 0.05, tr.outputs["p_supply_1"][-1] / 2e7])

    jac = np.asarray(jax.jacfwd(ends)(x0)) * np.asarray(x0)  # per relative change
    print("relative sensitivities:", dict(zip(PATHS, np.abs(jac).max(axis=0))))
    assert np.all(np.isfinite(jac))
    assert np.all(np.abs(jac).max(axis=0) > 1e-6)


def test_an_unknown_line_option_is_refused():
    with pytest.raises((ValueError, eqx.EquinoxRuntimeError)):
        Rig(line_friction="turbulent")
    with pytest.raises((ValueError, eqx.EquinoxRuntimeError)):
        Rig(line_modulus="mean")


# --------------------------------------------------------------------------------------------------
# The lines' modulus at their own pressure
# --------------------------------------------------------------------------------------------------

AIR = Fluid(air_fraction=0.1)


def _aerated(p_gauge, fluid=AIR):
    """The isothermal entrained-air modulus (Merritt sec. 2.5), written out: a volume a0 of free air at
    atmospheric pressure pa per unit of liquid, at absolute pressure P: (1 + a0 pa / P) / (1 / beta_f +
    a0 pa / P^2)."""
    pa = fluid.atmospheric_pressure
    big_p = p_gauge + pa
    x = fluid.air_fraction * pa / big_p
    return (1 + x) / (1 / fluid.bulk_modulus + x / big_p)


@pytest.mark.parametrize("psi", [20.0, 200.0, 500.0, 3000.0])
def test_the_return_lines_modulus_and_capacitance_follow_its_pressure(psi):
    """The return line (nominal modulus at its 50 psi: 0.02 GPa with 10 % air) at rest at another
    pressure, carrying 10 L/min back: its modulus is the aerated oil's at its mean pressure, the source's
    less half the laminar drop, and the capacitance in its rates is A / that modulus (the port flow's
    entry in the modal pressures' rates is -beta h / A)."""
    s = Supply()
    k = supply.return_line(s, AIR)
    # fluid.bulk_modulus floors the absolute pressure smoothly at 1 kPa, over 1 kPa: P rises by
    # (1 kPa)^2 / (4 P), under 1.1 Pa here, and the modulus by twice that relative, under 1e-5
    assert float(k["beta"]) == pytest.approx(_aerated(s.return_pressure), rel=1e-5)
    p0, q = psi * PSI, 10e-3 / 60
    x = line.steady_state(k, p0, q)
    mean = p0 - 0.5 * 128 * AIR.viscosity * s.return_line_length * q / (math.pi * s.return_line_diameter**4)
    beta = float(supply.line_modulus(AIR, k, x, p0))
    assert beta == pytest.approx(_aerated(mean), rel=1e-5)
    if psi != 50.0:
        assert abs(beta / float(k["beta"]) - 1) > 0.3  # far from the nominal modulus

    def da(qq):
        return line.rates(k, x, p0, qq, False, supply.line_modulus(AIR, k, x, p0))[0]

    entry = np.asarray(jax.jacfwd(da)(q))
    np.testing.assert_allclose(entry, -beta * np.asarray(k["h"]) / float(k["area"]), rtol=1e-12)


def _peaks(f, z):
    m = np.abs(z)
    i = np.flatnonzero((m[1:-1] > m[:-2]) & (m[1:-1] > m[2:])) + 1
    return f[i][:3]


@pytest.mark.parametrize("psi", [200.0, 500.0, 3000.0])
def test_the_resonances_follow_the_local_modulus(psi):
    """The return line with 10 % air, nominal at 50 psi, held at a higher pressure: the first three peaks
    of its input impedance (the linearised rates, as tests/test_line.py takes them) against the exact
    laminar line's at the aerated modulus of that pressure, within 4 %: the modes' inertance and
    friction stay those tuned at the nominal modulus's lower frequencies, which puts each peak 0.6 to 2.9 %
    low here. At the nominal modulus the peaks are 3 to 9 times too low."""
    s = Supply()
    k = supply.return_line(s, AIR)
    p0 = psi * PSI
    x0 = line.steady_state(k, p0).reshape(-1)
    f = np.linspace(1.0, 300.0, 6000)

    def model(local):
        def field(x, q):
            st = x.reshape(3, -1)
            return line.rates(k, st, p0, q, False, supply.line_modulus(AIR, k, st, p0) if local else None).reshape(-1)

        a, b = (np.asarray(m) for m in jax.jacfwd(field, (0, 1))(x0, 0.0))
        c = np.zeros(x0.size)
        c[: x0.size // 3] = 1.0
        return np.array([-(c @ np.linalg.solve(2j * np.pi * fi * np.eye(x0.size) - a, b)) for fi in f])

    ref = _peaks(f, exact(f, rho=AIR.density, mu=AIR.viscosity, beta=_aerated(p0), length=s.return_line_length,
                          diameter=s.return_line_diameter)[0])
    local, nominal = _peaks(f, model(True)), _peaks(f, model(False))
    print(f"{psi:g} psi: exact {ref.round(1)}, local {local.round(1)}, nominal {nominal.round(1)} Hz")
    assert len(ref) == 3 and len(local) == 3
    np.testing.assert_allclose(local, ref, rtol=0.04)
    assert np.all(nominal < ref / 2.5)


def test_without_air_the_local_modulus_changes_nothing():
    """With no entrained air the modulus is the same at every pressure: the plant's field with each line's
    modulus at its local pressure equals the default's to rounding, at random states about the
    equilibrium's guess (pressures from vacuum to above the supply's)."""
    p, inputs = RigParams(), RigInputs(current=Step(time=1e-3, after=5e-3))
    base = Rig().prepare(p)
    y0 = base.guess(0.0, p, inputs)
    z0, unravel = ravel_pytree(y0)
    scale, _ = ravel_pytree(base.scales(p))
    local = Rig(line_modulus="local").prepare(p)
    rng = np.random.default_rng(5)
    for _ in range(5):
        y = unravel(z0 + 0.3 * np.asarray(scale) * rng.normal(size=z0.size))
        r0, _ = ravel_pytree(base.rates(0.01, y, p, inputs))
        r1, _ = ravel_pytree(local.rates(0.01, y, p, inputs))
        np.testing.assert_allclose(np.asarray(r1), np.asarray(r0), rtol=1e-13, atol=1e-13 * np.abs(np.asarray(r0)).max())
    # and with air it does change the field (the lines' rates at these states)
    pa = replace(p, "actuator.fluid.air_fraction", 0.1)
    y = unravel(z0 + 0.3 * np.asarray(scale) * rng.normal(size=z0.size))
    r0, _ = ravel_pytree(Rig().prepare(pa).rates(0.01, y, pa, inputs))
    r1, _ = ravel_pytree(Rig(line_modulus="local").prepare(pa).rates(0.01, y, pa, inputs))
    assert not np.allclose(np.asarray(r1), np.asarray(r0), rtol=1e-3)
