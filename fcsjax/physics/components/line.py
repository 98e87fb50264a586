"""A hydraulic line with transit time and frequency-dependent friction: a low-order modal model.

A laminar liquid line of length L and bore D joins a pressure source P0 (the pump's manifold, or the
system's return) at x = 0 to the actuator's port at x = L, which draws the flow Q_L out of it. The
port pressure p_L follows from the line's states with no direct part of Q_L (so the check valve
that computes Q_L from p_L closes no algebraic loop); the pump-end flow q_0 comes from the states.

The model is a Galerkin projection of the linear line equations, (A/beta) p_t = -q_x and
Z(s) q = -p_x with Z(s) the series impedance per unit length of the dissipative (Brown / Viersma)
laminar line, onto the quarter-wave basis p = P0 + sum a_k sin(kap_k x), kap_k = (k - 1/2) pi / L,
keeping M modes and one "tail" pseudo-mode that stands for all the truncated ones (without it the
half-wave minima of the input impedance move by several dB). Each mode i has three states: the
modal pressure a_i (Pa), the modal flow b_i (m^3/s) and a low-passed flow z_i (m^3/s) that carries
the frequency-dependent friction:
    da_i/dt = (beta / A) (kap_i b_i - h_i Q_L)
    db_i/dt = (-kap_i a_i + e_i P0 - (R' + dR_i) b_i + dR_i z_i) / Lm_i
    dz_i/dt = sig_i (b_i - z_i)
    p_L = d P0 + sum_i a_i,   q_0 = sum_i g_i b_i
Each mode's impedance per unit length s Lm_i + R' + dR_i s / (s + sig_i), sig_i = 0.3 w_i, equals the
exact Z(j w_i) at its own frequency w_i = c kap_i and the steady laminar R' = 128 mu / (pi D^4) at DC,
so the steady state is exact for any M: p_L = P0 - R' L Q_L, q_0 = Q_L. Z is computed from its
Bessel-function ratio by a power series (|z| < 12) and an asymptotic series beyond, plain arithmetic
that JAX differentiates in the density, viscosity, bulk modulus, length and bore.

The design study (``docs/design/transmission_line``) compares it with the exact line over 1-300 Hz:
with M = 3 (12 states) the default 6 m, 7.9 mm line at 1.4 GPa is within 0.80 dB / 8.3 deg on the
input impedance Zc tanh(Gamma L) and 0.51 dB / 1.0 deg on the blocked-end transfer 1/cosh(Gamma L);
``tests/test_line.py`` checks the JAX model against that exact line computed with scipy. The tail is
tuned to the band up to ``F_MAX``; lines with more resonances below it (soft or aerated oil, long
lines: at 0.2 GPa the 6 m line has 8 quarter-wave modes below 300 Hz) are exact at DC and at their
first M modes and lose accuracy above.

Two options, off by default (the paper's laminar line at its nominal modulus), structural (static
arguments, so that the default's Jacobian keeps its sparsity pattern):

- ``turbulent=True`` (the systems' ``line_friction="blended"``): the steady friction R' follows the
  Reynolds number of the line's mean flow (the mean of its two ends' flows), R'(Q) = R'_lam f(Re) Re /
  64, with the Darcy factor f laminar (64 / Re) below :data:`RE_LAMINAR`, Blasius's smooth-pipe 0.316
  Re^-0.25 above :data:`RE_TURBULENT` and a cubic blend between (:func:`friction_factor`), so that the
  steady drop is Darcy-Weisbach's. The frequency-dependent part dR_i stays the laminar line's.
- ``beta`` given to :func:`rates` (the systems' ``line_modulus="local"``, :func:`supply.line_modulus`):
  the line's capacitance A / beta at that modulus (the oil's, with its entrained air, at the line's
  :func:`mean_pressure`) instead of the coefficients' nominal one. The wave speed follows the
  pressure; the modes' inertance and friction stay those tuned at the nominal modulus's frequencies.

A vapour cavity at the port floors its pressure at the oil's vapour pressure: by default a flow source
(:func:`cavity_flow`) whose flow is never given back; with the systems' ``line_cavity="volume"`` a
cavity whose volume is a state (:func:`cavity_volume_flow`), which the line refills and whose collapse
is a water hammer (``tests/test_line_cavity.py``: within 3 % of Joukowsky's rho c v on the port's mean;
the tail mode rings on so sudden a stop, about doubling the peak whatever M).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from fcsjax.physics.smooth import contact_depth, smoothstep

F_MAX = 300.0  # Hz, the top of the band the tail mode is fitted for
PHI = 0.3  # friction pole of each mode, as a fraction of its frequency
N_MODES = 3  # default number of quarter-wave modes (plus the tail): 12 states per line
# The line frictions a system may be built with: the paper's laminar line, or the blend across regimes.
FRICTIONS = ("laminar", "blended")
# Where a line's oil modulus is taken: at its nominal pressure (the coefficients'), or at its mean one.
MODULI = ("nominal", "local")
# The blended friction's transition (Reynolds numbers): laminar below, Blasius above, as the laminar and
# turbulent limits of Simscape Fluids' pipes (2000 and 4000 by default) bound their interpolation.
RE_LAMINAR = 2000.0
RE_TURBULENT = 4000.0


def _turbulence(re):
    """The blend's weight of the turbulent law at Reynolds number ``re``: 0 up to RE_LAMINAR, 1 from
    RE_TURBULENT, the C1 cubic smoothstep between."""
    return smoothstep((re - RE_LAMINAR) / (RE_TURBULENT - RE_LAMINAR))


def friction_factor(re):
    """Darcy friction factor of a smooth pipe at Reynolds number ``re`` > 0: 64 / Re (laminar, exact
    up to RE_LAMINAR), 0.316 Re^-0.25 (Blasius, exact from RE_TURBULENT; good to Re 1e5), the two
    blended by a C1 cubic in Re between, so that it and its derivative are continuous."""
    w = _turbulence(re)
    return (1.0 - w) * 64.0 / re + w * 0.316 * jnp.maximum(re, RE_LAMINAR) ** -0.25


def friction_ratio(re):
    """f(Re) Re / 64 (:func:`friction_factor`): the steady friction over the laminar line's, 1 at and
    below RE_LAMINAR, finite with a finite derivative at Re = 0 (the Blasius branch is evaluated at
    Re >= RE_LAMINAR only, where its weight is not zero)."""
    w = _turbulence(re)
    return 1.0 + w * (0.316 / 64.0 * jnp.maximum(re, RE_LAMINAR) ** 0.75 - 1.0)


def _cmul(a, b):
    return a[0] * b[0] - a[1] * b[1], a[0] * b[1] + a[1] * b[0]


def _cdiv(a, b):
    d = b[0] * b[0] + b[1] * b[1]
    return (a[0] * b[0] + a[1] * b[1]) / d, (a[1] * b[0] - a[0] * b[1]) / d


def _bessel_ratio(omega_hat):
    """2 I1(z) / (z I0(z)) with z = sqrt(j omega_hat), omega_hat > 0, as (real, imaginary): by its power
    series for |z| < 12, asymptotics beyond. Real arithmetic throughout (the model has no complex
    numbers, so that every transformation and the CasADi transcription of benchmarks/peers.py see
    plain float operations)."""
    q = omega_hat / 4.0  # t = z^2 / 4 = j q

    def term(m, c):  # multiply the terms by t / (m m) and t / (m (m + 1)); one loop, not 31 unrolled
        (r0, i0), (r1, i1), (s0r, s0i), (s1r, s1i) = c
        k0, k1 = q / (m * m), q / (m * (m + 1))
        r0, i0, r1, i1 = -i0 * k0, r0 * k0, -i1 * k1, r1 * k1
        return (r0, i0), (r1, i1), (s0r + r0, s0i + i0), (s1r + r1, s1i + i1)

    one, zero = jnp.ones_like(q), jnp.zeros_like(q)
    _, _, s0, s1 = jax.lax.fori_loop(1, 32, term, ((one, zero), (one, zero), (one, zero), (one, zero)))
    series = _cdiv(s1, s0)
    # u = 1 / z = (1 - j) / sqrt(2 omega_hat); rho = 2 u (1 - u / 2 - u^2 / 8 - ...).
    big = omega_hat > 1.0
    g = 1.0 / jnp.sqrt(2.0 * jnp.where(big, omega_hat, 1.0))
    u = (g, -g)
    coef = (-1 / 2, -1 / 8, -1 / 8, -25 / 128, -13 / 32, -1073 / 1024, -103 / 32)
    acc, power = (one, zero), (one, zero)
    for c in coef:
        power = _cmul(power, u)
        acc = (acc[0] + c * power[0], acc[1] + c * power[1])
    asym = _cmul((2.0 * u[0], 2.0 * u[1]), acc)
    near = omega_hat < 144.0  # |z| < 12
    return jnp.where(near, series[0], asym[0]), jnp.where(near, series[1], asym[1])


def series_impedance(omega, density, viscosity, diameter):
    """Z(j omega) (Pa s/m^4) as (real, imaginary): the dissipative laminar line's series impedance per
    unit length, (rho s / A) / (1 - 2 I1(z) / (z I0(z))), z = sqrt(s r^2 / nu)."""
    r = 0.5 * diameter
    nu = viscosity / density
    omega_hat = omega * r**2 / nu
    ratio = _bessel_ratio(omega_hat)
    zr, zi = _cdiv((jnp.zeros_like(omega_hat), omega_hat), (1.0 - ratio[0], -ratio[1]))
    k = density * nu / (jnp.pi * r**4)
    return k * zr, k * zi


def _tail(n_modes: int, x_fit):
    """The tail pseudo-mode (dimensionless, closed form): it matches the truncated modes' sum at DC and
    at x_fit = w L / c, for the port-flow path (sum 2 / (w^2 + lam_k^2), whole sum tan(x) / x) and the
    source path (sum 2 (-1)^(k+1) lam_k / (w^2 + lam_k^2), whole sum 1 / cos x)."""
    lam = (jnp.arange(1, n_modes + 1) - 0.5) * jnp.pi
    sign = (-1.0) ** jnp.arange(n_modes)
    x = x_fit
    t2 = 1.0 - jnp.sum(2.0 / lam**2)
    tx = jnp.tan(x) / x - jnp.sum(2.0 / (lam**2 - x**2))
    lr2 = x**2 * tx / (tx - t2)
    lr = jnp.sqrt(lr2)
    eta = t2 * lr2
    d0 = 1.0 - jnp.sum(2.0 * sign / lam)
    dx = 1.0 / jnp.cos(x) - jnp.sum(2.0 * sign * lam / (lam**2 - x**2))
    eps = (d0 - dx) / (1.0 / lr - lr / (lr2 - x**2))
    return lr, eta, eps, d0 - eps / lr, d0


def coefficients(length, diameter, density, viscosity, beta, n_modes: int = N_MODES) -> dict:
    """The modal coefficients of a line (arrays over the M + 1 modes; ``d`` a scalar), traceable."""
    m = int(n_modes)
    r = 0.5 * diameter
    area = jnp.pi * r**2
    c = jnp.sqrt(beta / density)
    r_steady = 8.0 * viscosity / (jnp.pi * r**4)
    x_max = 2.0 * jnp.pi * F_MAX * length / c
    x_fit = jnp.minimum(0.92 * x_max, (m - 0.45) * jnp.pi)
    lr, eta, eps, d, d_m = _tail(m, x_fit)
    lam = jnp.concatenate([(jnp.arange(1, m + 1) - 0.5) * jnp.pi, lr[None]])
    kap = lam / length
    h = jnp.concatenate([jnp.full(m, 2.0), eta[None]]) / length
    e = jnp.concatenate([2.0 * (-1.0) ** jnp.arange(m), eps[None]]) / length
    g = jnp.concatenate([(-1.0) ** jnp.arange(m), (d_m * lr / eta)[None]])
    w = c * kap
    zr, zi = series_impedance(w, density, viscosity, diameter)
    sig = PHI * w
    dr = (zr - r_steady) * (1.0 + PHI**2)
    lm = (zi - PHI * (zr - r_steady)) / w
    return dict(kap=kap, h=h, e=e, g=g, d=d, w=w, sig=sig, dr=dr, lm=lm, r_steady=r_steady, area=area, beta=beta,
                impedance=density * c / area, reynolds=density * diameter / (viscosity * area))


# --------------------------------------------------------------------------------------------------
# How many modes a line needs (host-side, concrete numbers: the count is a structural setting)
# --------------------------------------------------------------------------------------------------

# The accuracy :func:`modes_for` asks for by default: the model's input impedance within this of the
# exact line's over the band. Not tighter: the modes' one-pole friction leaves a floor of about 1 dB
# whatever their number (the design study; 1.03 dB for a 2 m, 7.9 mm line).
TOLERANCE_DB = 1.5
TOLERANCE_DEG = 15.0
MAX_MODES = 32


def input_impedance(k: dict, f):
    """The modal line's input impedance Z_in(j 2 pi f) = -p_L / Q_L (Pa s/m^3, complex numpy), the
    source held at constant pressure, in closed form from :func:`rates`: eliminating each mode's
    b_i and z_i gives a_i = -(beta/A) h_i Q_L / (s + beta kap_i^2 / (A Z_i(s))) with Z_i(s) = s Lm_i
    + R' + dR_i s / (s + sig_i), and p_L = sum a_i."""
    s = 2j * np.pi * np.asarray(f, dtype=float)[:, None]
    kap, h, lm, dr, sig = (np.asarray(k[n], dtype=float) for n in ("kap", "h", "lm", "dr", "sig"))
    c = float(k["beta"]) / float(k["area"])
    z = s * lm + float(k["r_steady"]) + dr * s / (s + sig)
    return np.sum(c * h / (s + c * kap**2 / z), axis=1)


_compiled_series_impedance = jax.jit(lambda *a: series_impedance(*a))


def exact_input_impedance(f, length, diameter, density, viscosity, beta):
    """The dissipative laminar line's input impedance Zc tanh(Gamma L) (complex numpy) at ``f`` (Hz),
    its pump end at constant pressure: Z = :func:`series_impedance`, Y = j w A / beta, Gamma =
    sqrt(Z Y), Zc = sqrt(Z / Y)."""
    w = 2 * np.pi * np.asarray(f, dtype=float)
    zr, zi = (np.asarray(v) for v in _compiled_series_impedance(jnp.asarray(w), density, viscosity, diameter))
    z = zr + 1j * zi
    y = 1j * w * (np.pi * diameter**2 / 4) / beta
    return np.sqrt(z / y) * np.tanh(np.sqrt(z * y) * length)


_compiled_coefficients = jax.jit(lambda *a: coefficients(*a), static_argnums=5)


def band_grid(length, density, beta, band):
    """Frequencies (Hz) an accuracy over 1 Hz to ``band`` is checked on: log-spaced, plus every
    lossless quarter- and half-wave frequency n c / (4 L) in the band (the input impedance's sharp
    peaks and deep minima, where a model is hardest to get right)."""
    c = math.sqrt(beta / density)
    waves = np.arange(1, int(4 * length * band / c) + 1) * c / (4 * length)
    return np.sort(np.concatenate([np.logspace(0.0, np.log10(band), 600), waves]))


def modes_for(length, diameter, density, viscosity, beta, band=F_MAX, tolerance_db=TOLERANCE_DB,
              tolerance_deg=TOLERANCE_DEG) -> int:
    """The fewest quarter-wave modes (1 to :data:`MAX_MODES`) whose line is within ``tolerance_db``
    in magnitude and ``tolerance_deg`` in phase of the exact line's input impedance from 1 Hz to
    ``band`` (Hz; :func:`band_grid`); ValueError where none is, naming the best reached. Concrete
    numbers only (it runs on the host): the count is a structural setting of a system. Each line's
    answer is kept, so that a file of many records on the same lines searches once."""
    if not band > 0:
        raise ValueError(f"band {band!r} Hz: must be positive")
    return _modes_for(*(float(v) for v in (length, diameter, density, viscosity, beta, band, tolerance_db,
                                           tolerance_deg)))


@functools.lru_cache(maxsize=256)
def _modes_for(length, diameter, density, viscosity, beta, band, tolerance_db, tolerance_deg) -> int:
    f = band_grid(length, density, beta, band)
    ref = exact_input_impedance(f, length, diameter, density, viscosity, beta)
    best = (math.inf, math.inf, 0)
    # From the number of quarter-wave frequencies (2m - 1) c / (4 L) in the band, which fewer modes
    # cannot resolve; each count tried is one compile of the coefficients.
    below = int((4.0 * length * band / math.sqrt(beta / density) + 1.0) // 2)
    for m in range(min(max(below, 1), MAX_MODES), MAX_MODES + 1):
        k = _compiled_coefficients(length, diameter, density, viscosity, beta, m)
        ratio = input_impedance(k, f) / ref
        db, deg = float(np.max(np.abs(20 * np.log10(np.abs(ratio))))), float(np.max(np.abs(np.degrees(np.angle(ratio)))))
        if db <= tolerance_db and deg <= tolerance_deg:
            return m
        if max(db / tolerance_db, deg / tolerance_deg) < max(best[0] / tolerance_db, best[1] / tolerance_deg):
            best = (db, deg, m)
    raise ValueError(f"no line of 1 to {MAX_MODES} modes is within {tolerance_db:g} dB and {tolerance_deg:g} deg of "
                     f"the exact line up to {band:g} Hz (best: {best[2]} modes, {best[0]:.2f} dB, {best[1]:.1f} deg)")


def steady_resistance(k: dict, flow, turbulent: bool = False):
    """R'(Q) (Pa s/m^4): the steady friction per unit length and flow at a mean flow ``flow``
    (m^3/s): the laminar R' = 128 mu / (pi D^4), times f(Re) Re / 64 (:func:`friction_ratio`) where
    ``turbulent`` (static)."""
    if not turbulent:
        return k["r_steady"]
    return k["r_steady"] * friction_ratio(k["reynolds"] * jnp.abs(flow))


def rates(k: dict, state, p0, q_out, turbulent: bool = False, beta=None):
    """d state / dt; ``state`` is (3, M + 1): rows a (Pa), b and z (m^3/s); ``q_out`` the port flow;
    ``turbulent`` (static): the steady friction blended across regimes at the line's mean flow;
    ``beta`` (Pa): the oil's modulus in the line's capacitance, the coefficients' where not given."""
    a, b, z = state[0], state[1], state[2]
    beta = k["beta"] if beta is None else beta
    r = steady_resistance(k, 0.5 * (source_flow(k, state) + q_out), turbulent)
    da = beta / k["area"] * (k["kap"] * b - k["h"] * q_out)
    db = (-k["kap"] * a + k["e"] * p0 - (r + k["dr"]) * b + k["dr"] * z) / k["lm"]
    dz = k["sig"] * (b - z)
    return jnp.stack([da, db, dz])


def port_pressure(k: dict, state, p0):
    """p_L (Pa): the pressure at the actuator's end."""
    return k["d"] * p0 + jnp.sum(state[0])


def mean_pressure(k: dict, state, p0):
    """The line's mean pressure (Pa), taken as the mean of its two ends' (source ``p0`` and port)."""
    return 0.5 * (p0 + port_pressure(k, state, p0))


def source_flow(k: dict, state):
    """q_0 (m^3/s): the flow leaving the source end (from the states; exact in steady state)."""
    return jnp.sum(k["g"] * state[1])


CAVITY_ADMITTANCE = 1000.0  # the cavity's conductance, in units of the line's wave admittance A / (rho c)
CAVITY_WIDTH = 2e3  # Pa: the pressure over which the cavity's flow rounds in below the floor


def cavity_flow(k: dict, p_port, p_floor):
    """Flow (m^3/s) that a vapour cavity at the port lets into the line when its pressure would
    fall below ``p_floor`` (the oil's vapour pressure, gauge): a linear line has no floor, and after
    a hydraulic loss its port swings below vacuum. The cavity is a flow source at the port, exactly 0
    above the floor (:func:`fcsjax.physics.smooth.contact_depth` over :data:`CAVITY_WIDTH`), with a
    conductance :data:`CAVITY_ADMITTANCE` times the line's wave admittance A / (rho c): a wave of
    pressure swing dp carries the flow dp A / (rho c), so the port stays within about 0.1 % of the
    swing of the floor (tests/test_line.py: 27 kPa below it after a 20 MPa drop of the source). The
    cavity's volume is not a state here, so the flow it lets in is not given back when it collapses
    (the collapse's water hammer is not modelled): :func:`cavity_volume_flow` gives it back."""
    return CAVITY_ADMITTANCE / k["impedance"] * contact_depth(p_floor - p_port, CAVITY_WIDTH)


# The port cavity whose volume is a state (the systems' ``line_cavity="volume"``): the cavity closes
# its last CAVITY_CLOSING_LENGTH of the line's bore smoothly (its volume width A * this), and its
# volume is scaled by A * CAVITY_SCALE_LENGTH.
CAVITY_CLOSING_LENGTH = 1e-5  # m
CAVITY_SCALE_LENGTH = 0.05  # m
# The ways a system may take a port's vapour cavity: a flow source only (the paper's), or a volume state.
CAVITIES = ("flow", "volume")


def cavity_volume_flow(k: dict, p_port, p_floor, volume):
    """Flow (m^3/s) into the line from a discrete vapour cavity of volume ``volume`` (m^3, a state,
    d volume / dt = this flow) at the port: the systems' ``line_cavity="volume"``. Below the floor it
    is :func:`cavity_flow`'s, so the cavity grows as the column leaves the port; while the cavity
    exists (``volume`` above A :data:`CAVITY_CLOSING_LENGTH`) the port is held at the floor in the
    other direction too, the line refilling the cavity through the same conductance, and once it is
    gone the port's flow is the actuator's alone again: the cavity's collapse, and its water hammer.
    The last A :data:`CAVITY_CLOSING_LENGTH` of the cavity closes under a C1 smoothstep of its volume
    (exactly 0 at and below zero volume, so the volume stays >= 0)."""
    g = CAVITY_ADMITTANCE / k["impedance"]
    present = smoothstep(volume / (k["area"] * CAVITY_CLOSING_LENGTH))
    return g * (contact_depth(p_floor - p_port, CAVITY_WIDTH) - present * contact_depth(p_port - p_floor, CAVITY_WIDTH))


def cavity_scale(k: dict):
    """Reference magnitude (m^3) of a port cavity's volume for the solver's scaling: A
    :data:`CAVITY_SCALE_LENGTH`, the line's bore over 5 cm."""
    return k["area"] * CAVITY_SCALE_LENGTH


def steady_state(k: dict, p0, q_out=0.0, turbulent: bool = False):
    """The state at rest with source pressure ``p0`` and port flow ``q_out`` (exact, closed form;
    ``turbulent`` as :func:`rates`')."""
    b = k["h"] / k["kap"] * q_out
    a = (k["e"] * p0 - steady_resistance(k, q_out, turbulent) * b) / k["kap"]
    return jnp.stack([a, b, b])


def scales(k: dict, pressure, flow):
    """Reference magnitudes of the state (3, M + 1) for the solver's O(1) scaling."""
    one = jnp.ones_like(k["kap"])
    return jnp.stack([pressure * one, flow * one, flow * one])
