"""The modal line (fcsjax.physics.components.line) against the analytic dissipative laminar line.

The reference is computed here with scipy's Bessel functions: the series impedance per unit length of
a liquid line with frequency-dependent (laminar) friction, Z(s) = (rho s / A) / (1 - 2 J1(x) /
(x J0(x))), x = j^(3/2) r sqrt(w / nu) (Brown 1962; D'Souza & Oldenburger 1964; Stecki & Davis 1986),
the shunt admittance Y = A s / beta, Gamma = sqrt(Z Y), Zc = sqrt(Z / Y). Seen from the actuator
with the pump end held at constant pressure the line's input impedance is Zc tanh(Gamma L); with the
port blocked the pressure follows the pump's by 1 / cosh(Gamma L). The model's frequency response is
taken from its own rates by jax.jacfwd (the state matrices), not from its coefficients.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import special

from fcsjax.physics.components import line, supply
from fcsjax.physics.params import Fluid, Supply

RHO, MU, BETA, L, D = 850.0, 0.012, 1.4e9, 6.0, 7.9e-3


def exact(f, rho=RHO, mu=MU, beta=BETA, length=L, diameter=D):
    """(Z_in, G_blocked) of the dissipative line at frequencies ``f`` (Hz), the J-form with complex argument."""
    w = 2 * np.pi * np.asarray(f)
    r, nu = diameter / 2, mu / rho
    area = np.pi * r**2
    x = (1j) ** 1.5 * r * np.sqrt(w / nu)
    z = (rho * 1j * w / area) / (1 - 2 * special.jv(1, x) / (x * special.jv(0, x)))
    y = area * 1j * w / beta
    gamma, zc = np.sqrt(z * y), np.sqrt(z / y)
    return zc * np.tanh(gamma * length), 1 / np.cosh(gamma * length)


def model(f, n_modes=line.N_MODES, rho=RHO, mu=MU, beta=BETA, length=L, diameter=D):
    """(Z_in, G_blocked) of the modal line: C (jw - A)^-1 B + D from the jacobians of its rates."""
    k = line.coefficients(length, diameter, rho, mu, beta, n_modes)
    x0 = line.steady_state(k, 2e7)
    shape = x0.shape

    def field(x, u):
        return line.rates(k, x.reshape(shape), u[0], u[1]).reshape(-1)

    def out(x, u):
        return line.port_pressure(k, x.reshape(shape), u[0])

    x, u = x0.reshape(-1), jnp.array([2e7, 0.0])
    a, b = (np.asarray(m) for m in jax.jacfwd(field, (0, 1))(x, u))
    c, d = (np.asarray(m) for m in jax.jacfwd(out, (0, 1))(x, u))
    assert d[1] == 0.0  # no direct path from the port flow to the port pressure
    n = x.size
    h = np.array([c @ np.linalg.solve(2j * np.pi * fi * np.eye(n) - a, b) + d for fi in np.asarray(f)])
    return -h[:, 1], h[:, 0]


def grid():
    """1-300 Hz, log-spaced and dense, plus every lossless quarter- and half-wave frequency in the band
    (the sharp peaks and deep minima of Z_in, where a model is hardest to get right)."""
    c = math.sqrt(BETA / RHO)
    special_f = [n * c / (4 * L) for n in range(1, 40) if n * c / (4 * L) <= 300]
    return np.sort(np.concatenate([np.logspace(0, np.log10(300), 4000), special_f]))


def errors(h_model, h_exact):
    ratio = h_model / h_exact
    return float(np.max(np.abs(20 * np.log10(np.abs(ratio))))), float(np.max(np.abs(np.degrees(np.angle(ratio)))))


def test_the_reference_reduces_to_the_steady_laminar_line_at_low_frequency():
    """Z(s) -> R' + (4/3) rho s / A as s -> 0 (the velocity profile is Poiseuille's)."""
    w = 2 * np.pi * 1e-3
    r, nu = D / 2, MU / RHO
    x = (1j) ** 1.5 * r * np.sqrt(w / nu)
    z = (RHO * 1j * w / (np.pi * r**2)) / (1 - 2 * special.jv(1, x) / (x * special.jv(0, x)))
    assert z.real == pytest.approx(128 * MU / (np.pi * D**4), rel=1e-6)
    assert z.imag == pytest.approx(4 / 3 * RHO * w / (np.pi * r**2), rel=1e-6)
    omega = np.logspace(-2, 4, 50)
    re, im = line.series_impedance(jnp.asarray(omega), RHO, MU, D)
    ours = np.asarray(re) + 1j * np.asarray(im)
    xr = (1j) ** 1.5 * r * np.sqrt(omega / nu)
    ref = (RHO * 1j * omega / (np.pi * r**2)) / (1 - 2 * special.jv(1, xr) / (xr * special.jv(0, xr)))
    np.testing.assert_allclose(ours, ref, rtol=1e-8)  # the power / asymptotic series without Bessel calls


def test_input_impedance_within_1_db_and_10_deg_from_1_to_300_hz():
    f = grid()
    db, deg = errors(model(f)[0], exact(f)[0])
    assert db < 1.0 and deg < 10.0, (db, deg)


def test_blocked_end_transfer_within_1_db_and_10_deg_from_1_to_300_hz():
    f = grid()
    db, deg = errors(model(f)[1], exact(f)[1])
    assert db < 1.0 and deg < 10.0, (db, deg)


def test_the_steady_laminar_line_dropped_the_friction_that_matters():
    """The check's teeth: without its friction states (dR = 0: steady friction only, Lm = rho / A) the
    same modes miss the exact line by far more than 1 dB at the resonances."""
    f = grid()
    k = line.coefficients(L, D, RHO, MU, BETA)
    steady = dict(k, dr=jnp.zeros_like(k["dr"]), lm=jnp.full_like(k["lm"], RHO / (math.pi * D**2 / 4)))
    x0 = line.steady_state(steady, 2e7).reshape(-1)

    def field(x, u):
        return line.rates(steady, x.reshape(3, -1), u[0], u[1]).reshape(-1)

    a, b = (np.asarray(m) for m in jax.jacfwd(field, (0, 1))(x0, jnp.array([2e7, 0.0])))
    c = np.zeros(x0.size)
    c[: x0.size // 3] = 1.0
    zin = np.array([-(c @ np.linalg.solve(2j * np.pi * fi * np.eye(x0.size) - a, b))[1] for fi in f])
    assert errors(zin, exact(f)[0])[0] > 5.0


def test_resonances_at_the_quarter_wave_frequencies_with_the_transit_time():
    """The oscillatory eigenvalues sit at (2k - 1) c / (4 L) (53.5, 160 and 267 Hz for the 6 m line at
    1.4 GPa: the transit time L / c is 4.675 ms), a little below (3.5, 2.1 and 1.6 %) for the added
    inertance of the friction's boundary layer."""
    k = line.coefficients(L, D, RHO, MU, BETA)
    x0 = line.steady_state(k, 2e7).reshape(-1)
    a = np.asarray(jax.jacfwd(lambda x: line.rates(k, x.reshape(3, -1), 2e7, 0.0).reshape(-1))(x0))
    ev = np.linalg.eigvals(a)
    f = np.sort(np.abs(ev[ev.imag > 1.0]) / (2 * np.pi))[:3]
    c = math.sqrt(BETA / RHO)
    assert L / c == pytest.approx(4.675e-3, rel=1e-3)
    lossless = np.array([(2 * n - 1) * c / (4 * L) for n in (1, 2, 3)])
    np.testing.assert_allclose(f, lossless, rtol=0.05)
    below = 1 - f / lossless  # the friction's extra inertance lowers each mode, less at higher frequency
    assert np.all(below > 0) and np.all(np.diff(below) < 0)
    assert np.all(ev.real < 0)


@pytest.mark.parametrize("flow", [0.0, 2e-4, -1e-4])
def test_steady_state_is_the_laminar_loss_exactly(flow):
    s, fl = Supply(), Fluid()
    k = line.coefficients(s.line_length, s.line_diameter, fl.density, fl.viscosity, fl.bulk_modulus)
    p0 = float(s.pressure)
    x = line.steady_state(k, p0, flow)
    assert np.max(np.abs(np.asarray(line.rates(k, x, p0, flow)) / np.asarray(line.scales(k, p0, 1e-4)))) < 1e-9
    expected = p0 - float(supply.line_resistance(s, fl)) * flow
    assert float(line.port_pressure(k, x, p0)) == pytest.approx(expected, rel=1e-12)
    assert float(line.source_flow(k, x)) == pytest.approx(flow, rel=1e-12, abs=1e-18)


def test_differentiable_in_the_bulk_modulus():
    """d |Z_in(50 Hz)| / d beta by forward mode equals central differences: the coefficients are plain
    arithmetic in the parameters (the fits differentiate through them)."""

    def zin_at_50(beta):
        k = line.coefficients(L, D, RHO, MU, beta)
        x0 = line.steady_state(k, 2e7).reshape(-1)
        a, b = jax.jacfwd(lambda x, q: line.rates(k, x.reshape(3, -1), 2e7, q).reshape(-1), (0, 1))(x0, 0.0)
        c = jnp.zeros(x0.size).at[: x0.size // 3].set(1.0)
        h = c @ jnp.linalg.solve(2j * jnp.pi * 50.0 * jnp.eye(x0.size) - a, b)
        return jnp.abs(h)

    g = float(jax.jacfwd(zin_at_50)(BETA))
    fd = (float(zin_at_50(BETA * 1.0001)) - float(zin_at_50(BETA * 0.9999))) / (BETA * 2e-4)
    assert g == pytest.approx(fd, rel=1e-4)


def test_a_vapour_cavity_floors_the_port_after_the_source_is_lost():
    """The source drops from 3000 psi to 0 while the port draws its steady flow and then nothing (the
    inlet check valve shutting): the linear line's port swings far below vacuum, and with the cavity's
    flow it stays within 0.2 % of the 20 MPa drop of the vapour pressure (the cavity's conductance is
    1000 wave admittances); above the floor the cavity lets in nothing."""
    from scipy.integrate import solve_ivp

    fl = Fluid()
    floor = -float(fl.atmospheric_pressure) + 1e3
    k = line.coefficients(L, D, RHO, MU, BETA)
    q0 = 2e-4
    x0 = np.asarray(line.steady_state(k, 2e7, q0)).reshape(-1)

    def run(cavity):
        def f(t, x):
            s = jnp.asarray(x).reshape(3, -1)
            q = q0 * max(0.0, 1.0 - t / 2e-3)
            q_cav = line.cavity_flow(k, line.port_pressure(k, s, 0.0), floor) if cavity else 0.0
            return np.asarray(line.rates(k, s, 0.0, q - q_cav)).reshape(-1)

        sol = solve_ivp(f, (0.0, 0.1), x0, method="Radau", rtol=1e-8, atol=1e-6 * np.abs(x0).max(),
                        t_eval=np.linspace(0.0, 0.1, 2001))
        assert sol.success
        return np.array([float(line.port_pressure(k, jnp.asarray(x).reshape(3, -1), 0.0)) for x in sol.y.T])

    assert run(False).min() < floor - 5e6  # the linear line alone: tens of bar below vacuum
    assert run(True).min() > floor - 0.002 * 2e7
    assert float(line.cavity_flow(k, floor + 1.0, floor)) == 0.0
    assert float(line.cavity_flow(k, 2e7, floor)) == 0.0


def test_the_closed_form_input_impedance_is_the_rates_own():
    """line.input_impedance (each mode's b and z eliminated by hand) against the state matrices of
    the rates taken by jax.jacfwd, and line.exact_input_impedance (the package's Bessel series)
    against scipy's J-form, at 1-300 Hz."""
    f = grid()[::40]
    for m in (1, 3, 8):
        k = line.coefficients(L, D, RHO, MU, BETA, m)
        np.testing.assert_allclose(line.input_impedance(k, f), model(f, m)[0], rtol=1e-9)
    np.testing.assert_allclose(line.exact_input_impedance(f, L, D, RHO, MU, BETA), exact(f)[0], rtol=1e-7)


@pytest.mark.parametrize("beta, length, band, expected", [(BETA, L, 300.0, 3), (BETA, L, 100.0, 1), (0.7e9, L, 300.0, 5),
                                                          (BETA, 2.0, 300.0, 1)])
def test_the_modes_chosen_are_the_fewest_within_the_accuracy(beta, length, band, expected):
    """line.modes_for's count M meets 1.5 dB / 15 deg against the scipy line on this file's own dense
    grid up to the band, and M - 1 modes do not (or M is 1): the paper's 3 for its line to 300 Hz, 1
    for the example's 100 Hz sweeps and for a 2 m bench hose, 5 at half the modulus."""
    m = line.modes_for(length, D, RHO, MU, beta, band)
    assert m == expected
    c = math.sqrt(beta / RHO)
    f = np.sort(np.concatenate([np.logspace(0, np.log10(band), 3000),
                                [n * c / (4 * length) for n in range(1, 80) if n * c / (4 * length) <= band]]))
    ref = exact(f, beta=beta, length=length)[0]

    def within(n):
        db, deg = errors(model(f, n, beta=beta, length=length)[0], ref)
        return db <= line.TOLERANCE_DB and deg <= line.TOLERANCE_DEG

    assert within(m)
    assert m == 1 or not within(m - 1)
