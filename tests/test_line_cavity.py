"""The port cavity whose volume is a state (``line.cavity_volume_flow``; the systems'
``line_cavity="volume"``), against results computed here:

- a line alone whose port, feeding a steady flow into it, shuts in 0.1 ms: the column runs on, a cavity
  opens at the port, the source's pressure brings the column back and the cavity collapses. Its largest
  volume and its life against the rigid column's rho L A v0^2 / (2 dp) and 2 rho L v0 / dp, the port's
  pressure after the collapse against Joukowsky's rho c v_c, v_c the column's speed at the collapse (from
  the cavity's shrink rate), and against rho c v0;
- the line's oil volume (its compressed oil, found from its modal pressures with weights checked here
  against A L / beta) changes by the boundary flows, the cavity's included, and the cavity gives its oil
  back when it collapses (the flow-only cavity of the default does not);
- with no cavity the option changes nothing in the plant's field; a rig and the active-active system
  with it solve through a hydraulic loss, and a gradient through the rig's solve is finite.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree
from scipy.integrate import solve_ivp

from fcsjax import ActiveActive, Params, PlantInputs, Rig, RigInputs, RigParams, simulate
from fcsjax.physics.components import fluid, line
from fcsjax.physics.params import as_arrays, replace
from fcsjax.physics.signals import Failures, Step
from fcsjax.physics.smooth import smoothstep
from fcsjax.solve.simulate import SolverConfig, simulate_arrays

# A 6 m, 7.9 mm line of thin oil (1 mPa s: its steady friction 9 kPa at 3 m/s, 2 % of the drive below),
# so that the rigid column's and Joukowsky's frictionless results apply.
RHO, MU, BETA, L, D = 850.0, 1e-3, 1.4e9, 6.0, 7.9e-3
P0 = 344.7e3  # Pa, the source (50 psi, a return's pressure)
FLOOR = 1e3 - 101325.0  # Pa gauge: 1 kPa absolute
V0 = 3.0  # m/s: rho c v0 = 3.3 MPa, 7.3 times the drive P0 - FLOOR back: the cavity lives 14.7 L / c
T_SHUT = 1e-4  # s


def _run(n_modes, cavity="volume", t_end=0.1):
    """The line with its port shut over T_SHUT from feeding V0 A into it, by scipy's Radau on the
    O(1)-scaled field (its Jacobian by jax); the states are the line's, the cavity's volume and the
    integral of the boundary flows q_0 - q_out (the source's outflow less the port's draw, cavity
    excluded). Returns k, the times, the states (SI) and the port pressures."""
    k = line.coefficients(L, D, RHO, MU, BETA, n_modes=n_modes)
    area = float(k["area"])
    q0 = V0 * area
    n = 3 * (n_modes + 1)
    x0 = np.concatenate([np.asarray(line.steady_state(k, P0, -q0)).reshape(-1), [0.0, 0.0]])
    scale = np.concatenate([np.asarray(line.scales(k, 1e6, q0)).reshape(-1), [float(line.cavity_scale(k))] * 2])

    def field(t, u):
        x = u * scale
        s, vc = x[:n].reshape(3, -1), x[n]
        q = -q0 * (1.0 - smoothstep(t / T_SHUT))
        p = line.port_pressure(k, s, P0)
        qc = line.cavity_volume_flow(k, p, FLOOR, vc) if cavity == "volume" else line.cavity_flow(k, p, FLOOR)
        dx = line.rates(k, s, P0, q - qc).reshape(-1)
        return jnp.concatenate([dx, qc[None], (line.source_flow(k, s) - q)[None]]) / scale

    f, jac = jax.jit(field), jax.jit(jax.jacfwd(field, argnums=1))
    sol = solve_ivp(lambda t, u: np.asarray(f(t, u)), (0.0, t_end), x0 / scale, method="Radau", rtol=1e-7, atol=1e-9,
                    jac=lambda t, u: np.asarray(jac(t, u)), dense_output=True, max_step=2e-5)
    assert sol.success
    ts = np.linspace(0.0, t_end, 200_001)
    xs = (sol.sol(ts).T * scale)
    p = np.asarray(jax.vmap(lambda x: line.port_pressure(k, x[:n].reshape(3, -1), P0))(jnp.asarray(xs)))
    return k, ts, xs, p


def _stored(k, xs):
    """The line's compressed oil (m^3), the source's pressure held, less a constant: (A / beta) sum_i
    (g_i / kap_i) a_i, the integrals of the modes' pressure shapes (for the tail, the weight that closes
    the balance: the port flow's entries h_i, so weighted, sum to 1)."""
    w = np.asarray(k["g"] / k["kap"]) * float(k["area"] / k["beta"])
    return xs[:, : w.size] @ w


def test_the_collapse_surge_against_joukowsky_and_the_rigid_column():
    """16 modes (the surge converges, below). The cavity opens as the port shuts and grows while the
    source's P0 - floor decelerates the column; it lives many transit times, so the line moves as a rigid
    column: the largest volume within 5 % of rho L A v0^2 / (2 dp) and the life within 8 % of
    2 rho L v0 / dp (the rigid column neglects the oil's compressibility, the friction, 2 % of dp in
    steady flow and several times that at the waves' frequencies, and the laminar line's inertance,
    1.5 % above rho / A at the first mode: measured +2.7 % and +4.9 %). While it exists the port stays within 10 kPa
    of the floor. When it collapses the port's flow stops at once: the port pressure jumps to the floor
    plus rho c v_c, v_c the column's speed then (the cavity's shrink rate over A), within 3 %, taken as
    its mean over three periods of the tail mode from one period after the collapse, once the modes have
    risen (1.35 ms, before the wave the source sends on arrives; the tail rings on a sudden stop at
    its own frequency, 2.96 kHz here, with an amplitude of about h / kap = 1.1 times the jump whatever
    the number of modes: the peak is printed); and within dp / (rho c v0) + 3 % of rho c v0: in the
    lossless line the port's speed steps by 2 dp / (rho c) a round trip, so v_c is within dp / (rho c)
    of v0, and friction takes a little more."""
    m = 16
    k, ts, xs, p = _run(m)
    n = 3 * (m + 1)
    area = float(k["area"])
    c = float(jnp.sqrt(BETA / RHO))
    dp = P0 - FLOOR
    vc = xs[:, n]
    width = area * line.CAVITY_CLOSING_LENGTH
    assert vc.min() >= -1e-6 * width  # never negative
    born = np.flatnonzero(vc > width)[0]
    i_max = int(np.argmax(vc))
    gone = np.flatnonzero((np.arange(ts.size) > i_max) & (vc < width))
    assert gone.size, "the cavity did not collapse"
    i_col = gone[0]
    life = ts[i_col] - ts[born]
    v_rigid, life_rigid = RHO * L * area * V0**2 / (2 * dp), 2 * RHO * L * V0 / dp
    print(f"largest cavity {vc.max() * 1e6:.4f} mL (rigid column {v_rigid * 1e6:.4f}), life {life * 1e3:.2f} ms "
          f"(rigid {life_rigid * 1e3:.2f}, L/c {L / c * 1e3:.2f})")
    assert vc.max() == pytest.approx(v_rigid, rel=0.05)
    assert life == pytest.approx(life_rigid, rel=0.08)
    assert life > 10 * L / c
    assert np.abs(p[born:i_col - 20] - FLOOR).max() < 1e4

    # The column's speed at the collapse, from the cavity's shrink rate over the last 0.5 ms before it
    # (the port's speed changes only as waves arrive, every 2 L / c = 9.4 ms).
    before = (ts > ts[i_col] - 0.6e-3) & (ts < ts[i_col] - 0.1e-3)
    slope, _ = np.polyfit(ts[before], vc[before], 1)
    v_c = -slope / area
    f_tail = float(k["w"][-1]) / (2 * np.pi)
    after = (ts >= ts[i_col] + 1.0 / f_tail) & (ts < ts[i_col] + 4.0 / f_tail)
    surge = p[after].mean() - FLOOR
    peak = p[(ts >= ts[i_col]) & (ts < ts[i_col] + 2 * L / c)].max() - FLOOR
    joukowsky = RHO * c * v_c
    print(f"v_c {v_c:.3f} m/s; surge {surge / 1e6:.3f} MPa = {surge / joukowsky:.3f} rho c v_c = "
          f"{surge / (RHO * c * V0):.3f} rho c v0; peak {peak / 1e6:.3f} MPa = {peak / joukowsky:.3f} rho c v_c "
          f"(tail mode {f_tail:.0f} Hz, h / kap {float(k['h'][-1] / k['kap'][-1]):.2f})")
    assert surge == pytest.approx(joukowsky, rel=0.03)
    assert surge == pytest.approx(RHO * c * V0, rel=dp / (RHO * c * V0) + 0.03)


def test_the_lines_oil_balances_with_the_cavity_and_the_cavity_gives_it_back():
    """The stored-oil weights are the modes' shapes' integrals (computed here for the regular modes)
    and take the port's flow whole; through the cavity's growth and collapse the line's stored oil
    (the source's pressure held) changes by the
    integral of its boundary flows plus the cavity's volume, to 1e-6 of the largest cavity; after the
    collapse the cavity is empty (its oil given back to the line). The flow-only cavity lets in about as
    much and keeps it: the integral of its flow then is over half the volume cavity's largest."""
    m = 3
    k = line.coefficients(L, D, RHO, MU, BETA, n_modes=m)
    # the regular modes' weights are their shapes' integrals, (-1)^(i-1) sin(kap_i x) over the line
    # (unit at the port), and with the tail's they take the port's flow whole
    x = np.linspace(0.0, L, 200_001)
    for i in range(m):
        shape = (-1) ** i * np.sin(float(k["kap"][i]) * x)
        integral = np.sum(0.5 * (shape[1:] + shape[:-1]) * np.diff(x))
        assert float(k["g"][i] / k["kap"][i]) == pytest.approx(integral, rel=1e-9)
    assert float(jnp.sum(k["g"] / k["kap"] * k["h"])) == pytest.approx(1.0, rel=1e-12)
    _, ts, xs, _ = _run(m, t_end=0.085)
    n = 3 * (m + 1)
    vc, boundary = xs[:, n], xs[:, n + 1]
    stored = _stored(k, xs) - _stored(k, xs[:1])[0]
    gap = np.abs(stored - boundary - vc).max()
    # 1 ms after the first collapse (before the surge's wave, back from the source, opens a second one)
    i_col = np.flatnonzero((ts > ts[np.argmax(vc)]) & (vc < float(k["area"]) * line.CAVITY_CLOSING_LENGTH))[0]
    j = np.searchsorted(ts, ts[i_col] + 1e-3)
    _, _, xf, _ = _run(m, cavity="flow", t_end=0.085)
    print(f"largest cavity {vc.max() * 1e6:.4f} mL; balance gap {gap:.2e} m^3; 1 ms after the collapse "
          f"{vc[j]:.1e} m^3; the flow-only cavity's flow integral then {xf[j, n] * 1e6:.4f} mL")
    assert gap < 1e-6 * vc.max()
    assert vc[j] < 1e-6 * vc.max()
    assert xf[j, n] > 0.5 * vc.max()


def test_with_no_cavity_the_volume_option_changes_nothing():
    """At random states about the rig's equilibrium guess (line pressures from below vacuum up) with both
    cavities empty, the plant's field with cavity volumes is the default's to rounding, and each cavity's
    rate is the flow-only cavity's flow (0 above the floor)."""
    p, inputs = RigParams(), RigInputs(current=Step(time=1e-3, after=5e-3))
    base, vol = Rig().prepare(p), Rig(line_cavity="volume").prepare(p)
    y0 = base.guess(0.0, p, inputs)
    z0, unravel = ravel_pytree(y0)
    scale, _ = ravel_pytree(base.scales(p))
    assert y0.actuator.cavity is None
    assert ravel_pytree(vol.guess(0.0, p, inputs))[0].size == z0.size + 2
    a = p.actuator
    ks, kr = base.lines
    floor = fluid.vapour_pressure(a.fluid)
    rng = np.random.default_rng(3)
    below = 0
    for _ in range(6):
        y = unravel(z0 + 0.3 * np.asarray(scale) * rng.normal(size=z0.size))
        r0, _ = ravel_pytree(base.rates(0.01, y, p, inputs))
        empty = eqx.tree_at(lambda s: s.actuator.cavity, y, jnp.zeros(2), is_leaf=lambda x: x is None)
        r1 = vol.rates(0.01, empty, p, inputs)
        rest, _ = ravel_pytree(eqx.tree_at(lambda s: s.actuator.cavity, r1, None))
        np.testing.assert_allclose(np.asarray(rest), np.asarray(r0), rtol=1e-13, atol=1e-13 * np.abs(np.asarray(r0)).max())
        ports = (line.port_pressure(ks, y.actuator.supply_line, a.supply.pressure),
                 line.port_pressure(kr, y.actuator.return_line, a.supply.return_pressure))
        for j, (kj, pj) in enumerate(zip((ks, kr), ports)):
            assert float(r1.actuator.cavity[j]) == float(line.cavity_flow(kj, pj, floor))
            below += int(pj < floor)
    assert below >= 1  # the flow below the floor was compared too


def _loss(t_loss=0.02):
    return Failures(hydraulic_loss=(t_loss, 1e9))


def test_the_rig_solves_through_a_loss():
    """The rig under 10 mA, its hydraulic system lost at 20 ms: a cavity opens at the pressure line's port
    (2.8 mL at its largest) and the run succeeds, the cavity never negative."""
    inputs = RigInputs(current=Step(time=1e-3, after=10e-3), failures=_loss())
    ts = np.linspace(0.0, 0.1, 101)
    tr = simulate(RigParams(), inputs, ts, system=Rig(line_cavity="volume"))
    assert bool(tr.ok), tr.message
    cav = np.asarray(tr.outputs["cavity_supply_1"])
    print(f"rig: largest cavity {cav.max() * 1e6:.3f} mL")
    assert cav.max() > 1e-7 and cav.min() >= 0.0


@pytest.mark.slow  # 12 s on 2 cores; the rig's run above is the default run's
def test_the_surface_solves_through_a_loss():
    """The active-active system with the option, system 1 lost, solves and its other system's cavities
    stay empty (their ports above the floor)."""
    ts = np.linspace(0.0, 0.06, 61)
    tr = simulate(Params(), PlantInputs(failures=Failures(hydraulic_loss=(0.01, 1e9))), ts,
                  system=ActiveActive(line_cavity="volume"))
    assert bool(tr.ok), tr.message
    c1, c2 = np.asarray(tr.outputs["cavity_supply_1"]), np.asarray(tr.outputs["cavity_supply_2"])
    print(f"active-active: largest cavity {c1.max() * 1e6:.3f} mL, system 2's {c2.max():.1e} m^3")
    assert c1.max() > 1e-7 and c1.min() >= 0.0
    assert np.all(c2 == 0.0) and np.all(np.asarray(tr.outputs["cavity_return_2"]) == 0.0)


# A reverse-mode gradient through a rig's solve with the option: 35 s of compiling on 2 cores (slow); the
# default run solves with it above and checks its field against the default's.
@pytest.mark.slow
def test_a_gradient_through_the_rigs_solve_is_finite():
    """The rig of the test above: the gradient (jax.grad, the solver's discrete adjoint) of the ram's
    position at 0.1 s with respect to the oil's density, which sets the cavity's size, is finite and
    felt."""
    inputs = as_arrays(RigInputs(current=Step(time=1e-3, after=10e-3), failures=_loss()))
    params, ts = as_arrays(RigParams()), jnp.linspace(0.0, 0.1, 101)

    def end(rho):
        tr = simulate_arrays(Rig(line_cavity="volume"), replace(params, "actuator.fluid.density", rho), inputs, ts,
                             None, SolverConfig())
        return tr.outputs["xp_1"][-1]

    g = float(jax.grad(end)(jnp.asarray(850.0)))
    print(f"d xp / d rho = {g:.3e} m / (kg/m^3)")
    assert np.isfinite(g) and g != 0.0
