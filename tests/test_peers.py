"""The CasADi transcription of the rig's vector field used by the peer benchmark (benchmarks/peers.py).

benchmarks/casadi_jaxpr.py rebuilds fcsjax's scaled, flat rig field in ``casadi.SX`` by interpreting its jaxpr,
so that CVODES integrates exactly the model fcsjax does. Checked here:

* the transcribed field and its CasADi Jacobian (``casadi.jacobian``) against the JAX field and
  ``jax.jacfwd`` to 1e-12 (relative to the largest entry of the vector, of each Jacobian row), at scaled
  states chosen to visit every branch of the model: the piston in both hard stops (in the rounded
  corner and beyond it), the spool past its end stop, and the inlet, return and anti-cavitation check
  valves shut, part open (in the smoothstep of the discharge coefficient) and fully open; the states'
  coverage of those regimes is asserted too, so the comparison cannot silently stop visiting them;
* the field with the step input (its ``select_n`` on time) on both sides of the step, the parameters
  off nominal;
* that a primitive with no rule is refused by name;
* CasADi's equilibrium against fcsjax's, and a short CVODES run (0.05 s, a 4 mA current step at 10 ms)
  against fcsjax's trajectory at the same tolerance, both against a tight CVODES run: tolerance-level
  errors (default 1e-6 on the scaled state: 1e-6 of the 50 mm half stroke is 5e-5 mm, of the supply
  20.7 kPa), and a response large against them.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

ca = pytest.importorskip("casadi")

from benchmarks import peers  # noqa: E402 - after the skip: peers needs casadi
from benchmarks.casadi_jaxpr import to_casadi  # noqa: E402
from fcsjax.physics.components import check_valves, fluid, line, supply  # noqa: E402
from fcsjax.solve.simulate import SolverConfig, simulate_arrays  # noqa: E402

T1 = 0.05
STEP = 0.01


@pytest.fixture(scope="module")
def case():
    system, params, inputs, ts = peers.rig_case(n_ts=51, t1=T1, step_time=STEP)
    field = peers.Field(system, params, inputs)
    return system, params, inputs, ts, field, peers.CasadiRig(field, ts)


def ports(field, z):
    """The pressure and return lines' port pressures (Pa) at scaled state ``z``."""
    y = jax.tree.map(jnp.multiply, field.unravel(jnp.asarray(z)), field.scale).actuator
    a = field.params.actuator
    ks = supply.pressure_line(a.supply, a.fluid, y.supply_line)
    kr = supply.return_line(a.supply, a.fluid, y.return_line)
    p_pump = supply.pump_pressure(a.supply, a.fluid, line.source_flow(ks, y.supply_line), a.supply.pressure)
    return (float(line.port_pressure(ks, y.supply_line, p_pump)),
            float(line.port_pressure(kr, y.return_line, a.supply.return_pressure)))


def states(field, z_eq):
    """Scaled states visiting every branch: (label, z, current, s)."""
    i = field.index
    rng = np.random.default_rng(3)
    lines = np.array([n.startswith(("actuator.supply_line[", "actuator.return_line[")) for n in field.names])
    scale = float(field.params.actuator.supply.pressure)
    ps = ports(field, z_eq)[0] / scale  # the pressure line's port, held at equilibrium below
    r_ret = 50 / 3000  # return pressure / supply (the scale of every pressure)
    out = []

    def make(label, current=0.004, line_states=None, **kw):
        z = z_eq * (1 + 0.05 * rng.standard_normal(z_eq.size)) + 0.05 * rng.standard_normal(z_eq.size)
        z[lines] = z_eq[lines]  # the lines at equilibrium: the check valves' pressure drops are set against them
        if line_states is not None:
            line_states(z)
        z[i("actuator.mode")] = 1.0
        for k, v in kw.items():
            z[i("actuator." + k if k not in ("x_load", "v_load") else k)] = v
        s = 1.0 + 0.2 * rng.uniform(-1, 1, 3)
        out.append((label, z, current, s))

    def cavitating(name):
        def set_(z):  # every modal pressure of the line far negative: its port below vacuum
            first = field.names.index(name + "[0]")
            z[first:first + 4] = -0.3  # row a of the (3, M + 1) modal states
        return set_

    make("near equilibrium", current=0.0, x_p=0.2, p_inlet=ps - 0.02, p_return=0.05)
    # Check valves shut: inlet reversed, return below its cracking (100 psi), chambers above the return line.
    make("check valves shut", p_inlet=ps + 0.01, p_return=r_ret + 0.01, p_a=0.5, p_b=0.4)
    # Part open: inside the smoothstep of each valve's Cd (cracking .. cracking + full_open).
    make("check valves part open", p_inlet=ps - 0.0025, p_return=r_ret + 100 / 3000 + 0.005,
         p_a=r_ret + 100 / 3000 + 0.005 - 6 / 3000, p_b=r_ret + 100 / 3000 + 0.005 - 5 / 3000)
    # Fully open: the return line well above its system, both chambers below the return line (cavitating).
    make("check valves open", p_inlet=ps - 0.05, p_return=0.1, p_a=-0.02, p_b=0.01, mode=0.5)
    # The piston in the hard stops: in the rounded corner (0.05 mm in, stop width 0.1 mm) and beyond it.
    make("piston at + stop, corner", x_p=1.001, v_p=0.3)
    make("piston beyond + stop", x_p=1.05, v_p=0.5, current=0.01)
    make("piston beyond - stop", x_p=-1.3, v_p=-0.4, current=-0.006)
    # The spool past its end stop, the armature deflected.
    make("spool past its stop", x_v=1.02, v_v=0.5, theta=2.0, current=0.012)
    # Each line's port below the oil's vapour pressure: its cavity lets flow in.
    make("pressure line cavitating", line_states=cavitating("actuator.supply_line"))
    make("return line cavitating", line_states=cavitating("actuator.return_line"))
    return out


def valve_openings(field, z):
    """Fractions of full Cd (0..1) of the inlet, return and anti-cavitation (A, B) check valves at z,
    and whether a line's port is below the vapour pressure."""
    y = jax.tree.map(jnp.multiply, field.unravel(jnp.asarray(z)), field.scale).actuator
    a = field.params.actuator
    p_port, p_return_port = ports(field, z)
    floor = float(fluid.vapour_pressure(a.fluid))
    return {
        "inlet": float(check_valves.opening(a.inlet_check, p_port - y.p_inlet)),
        "return": float(check_valves.opening(a.return_check, y.p_return - p_return_port)),
        "anticavitation": max(float(check_valves.opening(a.anticavitation, y.p_return - y.p_a)),
                              float(check_valves.opening(a.anticavitation, y.p_return - y.p_b))),
        "cavity": float(min(p_port, p_return_port) < floor),
    }


def test_field_and_jacobian_match_jax(case):
    _, params, _, _, field, crig = case
    z_eq = np.asarray(crig.equilibrium(np.ones(3))).ravel()
    u0 = field.u_nominal
    g = jax.jit(field.g_current)
    jac = jax.jit(jax.jacfwd(field.g_current, argnums=1))
    cjac = ca.Function("J", [crig.t, crig.z, crig.s, crig.c], [ca.jacobian(crig.rhs, crig.z)])
    seen = {k: set() for k in ("inlet", "return", "anticavitation", "cavity")}
    half, i_xp = float(params.actuator.cylinder.half_stroke), field.index("actuator.x_p")
    x_ps = []
    for label, z, current, s in states(field, z_eq):
        t = 0.02
        a = np.asarray(g(t, z, s * u0, current))
        b = np.asarray(crig.f(t, z, s, current)).ravel()
        assert np.all(np.isfinite(a)) and np.max(np.abs(a)) > 0
        assert np.max(np.abs(a - b)) <= 1e-12 * np.max(np.abs(a)), (label, np.max(np.abs(a - b)), np.max(np.abs(a)))
        A = np.asarray(jac(t, z, s * u0, current))
        B = np.asarray(cjac(t, z, s, current))
        for r in range(A.shape[0]):
            scale = np.max(np.abs(A[r]))
            assert np.max(np.abs(A[r] - B[r])) <= 1e-12 * scale, (label, field.names[r], A[r], B[r])
        for k, v in valve_openings(field, z).items():
            seen[k].add("shut" if v == 0.0 else "open" if v == 1.0 else "part")
        x_ps.append(z[i_xp] * float(field.scale.actuator.x_p))
    # the states visited every regime of every check valve, and both hard stops
    cavity = seen.pop("cavity")
    assert all(v == {"shut", "part", "open"} for v in seen.values()), seen
    assert cavity == {"shut", "open"}  # a port above its vapour pressure, and one below
    x_ps = np.asarray(x_ps)
    assert np.sum(x_ps > half) == 2 and np.sum(x_ps < -half) == 1 and np.sum(np.abs(x_ps) < half) >= 3


def test_step_input_field_matches_jax(case):
    """The field with the Step input traced as is (time enters through select_n), either side of the step."""
    _, _, _, _, field, crig = case
    u0 = field.u_nominal
    (t, z, u), (rhs,) = to_casadi(field.g, 0.0, field.z_guess, u0)
    f = ca.Function("g", [t, z, u], [rhs])
    g = jax.jit(field.g)
    z_eq = np.asarray(crig.equilibrium(np.ones(3))).ravel()
    rng = np.random.default_rng(5)
    for tk in (0.5 * STEP, 2 * STEP):
        zk = z_eq + 0.01 * rng.standard_normal(z_eq.size)
        uk = u0 * (1 + 0.1 * rng.standard_normal(3))
        a, b = np.asarray(g(tk, zk, uk)), np.asarray(f(tk, zk, uk)).ravel()
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-12 * np.max(np.abs(a)))
    # and the step is there: the spool's first stage feels the current after it, not before
    i = field.index("actuator.omega")
    before, after = (np.asarray(f(tk, z_eq, u0)).ravel()[i] for tk in (0.5 * STEP, 2 * STEP))
    assert abs(before) < 1e-6 < abs(after)


def test_unhandled_primitive_is_named():
    with pytest.raises(NotImplementedError, match="cumsum"):
        to_casadi(lambda x: jnp.cumsum(x), np.ones(3))


def test_short_cvodes_run_matches_fcsjax(case):
    system, params, inputs, ts, field, crig = case
    tr = simulate_arrays(system, params, inputs, ts, None, SolverConfig())
    assert bool(tr.ok) and bool(tr.equilibrium_ok)
    ones = np.ones(3)
    # the same starting state: CasADi's rootfinder and fcsjax's Newton on the same field
    z0_fx = np.asarray(ravel_pytree(jax.tree.map(lambda x, s: x[0] / s, tr.states, field.scale))[0])
    np.testing.assert_allclose(np.asarray(crig.equilibrium(ones)).ravel(), z0_fx, rtol=0, atol=1e-12)

    Xc, steps = crig.run(ones, 1e-6)
    Xr, steps_ref = crig.run(ones, 1e-10, max_order=None)
    assert Xc.shape == (ts.size, field.n) and steps > 50 and steps_ref > steps
    ref = field.quantities(Xr)
    ours = {k: np.asarray(tr.outputs[k]) for k in peers.OUTPUTS}
    stroke = 2 * float(params.actuator.cylinder.half_stroke)
    supply = float(params.actuator.supply.pressure)
    e_fx = peers.errors(ours, ref, stroke, supply)
    e_cv = peers.errors(field.quantities(Xc), ref, stroke, supply)
    print(f"errors against CVODES at 1e-10 (x_p / stroke, p / supply): fcsjax {e_fx}, CVODES BDF-2 {e_cv}; "
          f"CVODES steps {steps}, reference {steps_ref}")
    for e in (e_fx, e_cv):
        assert e[0] < 2e-5 and e[1] < 2e-4, e
    # the comparison means something: the ram moves by far more than the errors, the pressures swing
    assert np.ptp(ref["xp_1"]) / stroke > 1e-3
    assert np.ptp(ref["p_a_1"]) / supply > 1e-2
