"""The servovalve's small-signal frequency response (SAE ARP490's dynamic test), from its own equations.

The valve alone, the pilot supplied at a fixed pressure drop ``dp_pilot`` (the test's supply less
return), its current the input and its spool position the output. Its state is the first stage's
and the pilot stage's, ``z = (theta, omega, x_v, v_v, P_Lp)``, its rates exactly those the plant
integrates (:func:`fcsjax.physics.components.ehsv.first_stage_rates` and
:func:`~fcsjax.physics.components.ehsv.pilot_rates`, no jam). About the null (the current
``-null_bias`` that centres the spool; its rest state from
:func:`fcsjax.analysis.valve_static.spool_steady_state`) they are linearised by ``jax.jacfwd``,
``z' = A z + B i``, ``x_v = C z``, in the state scaled to natural units (a diagonal similarity,
which leaves the transfer unchanged), and

    H(jw) = C (jw I - A)^-1 B,  normalised by its static value H(0) = -C A^-1 B

is evaluated as one real system of twice the size per frequency (``[[-A, -w I], [w I, -A]]``), so it
is differentiable in every parameter. The no-load flow follows the spool position algebraically (the
joined ports' junction pressure has no dynamics), so the normalised current-to-flow response at no
load is this one to first order.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from fcsjax.analysis import valve_static
from fcsjax.physics.components import ehsv
from fcsjax.physics.params import Ehsv, Fluid


def valve_rates(e: Ehsv, fluid: Fluid, z, current, dp_pilot):
    """Rates of ``z = (theta, omega, x_v, v_v, P_Lp)`` (SI) at ``current`` (A) and pilot drop (Pa)."""
    theta, omega, x_v, v_v, p_lp = z
    dtheta, domega = ehsv.first_stage_rates(e, theta, omega, x_v, current)
    dx_v, dv_v, dp_lp = ehsv.pilot_rates(e, fluid, theta, x_v, v_v, p_lp, dp_pilot, 0.0)
    return jnp.stack([dtheta, domega, dx_v, dv_v, dp_lp])


def state_scale(e: Ehsv):
    """Natural units of ``z``: the stroke's flapper angle, the stroke, their rates at w_hp, and the
    pilot pressure that accelerates the spool by the stroke times w_hp^2."""
    rb = e.flapper_length + e.feedback_length
    w, s = e.pilot_natural_frequency, e.spool_stroke
    return jnp.stack([s / rb, w * s / rb, s, w * s, e.spool_mass * w**2 * s / e.spool_area])


def null_state(e: Ehsv, fluid: Fluid, dp_pilot):
    """``(z0, i0)``: the valve at rest at its null current ``i0 = -null_bias``."""
    i0 = valve_static.null_current(e)
    theta, x_v, p_lp = valve_static.spool_steady_state(e, fluid, i0, dp_pilot)
    zero = jnp.zeros_like(theta)
    return jnp.stack([theta, zero, x_v, zero, p_lp]), i0


def linearised_valve(e: Ehsv, fluid: Fluid, dp_pilot):
    """``(A, B, C)`` of the valve linearised about its null, in the scaled state ``z / state_scale``:
    ``A`` (5, 5) per second, ``B`` (5,) per ampere, ``C`` (5,) metres of spool per scaled state."""
    z0, i0 = null_state(e, fluid, dp_pilot)
    d = state_scale(e)
    f = lambda zs, i: valve_rates(e, fluid, z0 + d * zs, i, dp_pilot) / d  # noqa: E731
    zs0 = jnp.zeros(5)
    a = jax.jacfwd(f, argnums=0)(zs0, i0)
    b = jax.jacfwd(f, argnums=1)(zs0, i0)
    c = jnp.zeros(5).at[2].set(d[2])
    return a, b, c


def transfer(a, b, c, omega):
    """``(Re H, Im H)`` of ``C (jw I - A)^-1 B`` at the angular frequencies ``omega`` (rad/s)."""
    n = a.shape[0]
    eye = jnp.eye(n)

    def one(w):
        m = jnp.block([[-a, -w * eye], [w * eye, -a]])
        x = jnp.linalg.solve(m, jnp.concatenate([b, jnp.zeros(n)]))
        return c @ x[:n], c @ x[n:]

    return jax.vmap(one)(jnp.asarray(omega))


def normalised_response(e: Ehsv, fluid: Fluid, freqs_hz, dp_pilot):
    """``(Re, Im)`` of the current-to-spool response at ``freqs_hz`` (Hz) over its static value."""
    a, b, c = linearised_valve(e, fluid, dp_pilot)
    h0 = -c @ jnp.linalg.solve(a, b)
    re, im = transfer(a, b, c, 2.0 * jnp.pi * jnp.asarray(freqs_hz))
    return re / h0, im / h0


def static_gain(e: Ehsv, fluid: Fluid, dp_pilot):
    """The linearised valve's static gain (m of spool per A), -C A^-1 B."""
    a, b, c = linearised_valve(e, fluid, dp_pilot)
    return -c @ jnp.linalg.solve(a, b)


def bode(e: Ehsv, fluid: Fluid, freqs_hz, dp_pilot):
    """``(amplitude dB, phase deg)`` of the normalised response at increasing ``freqs_hz``; the phase
    unwrapped along the frequencies from its value near 0 at the first (which must lie below the
    valve's band for the unwrapping to start on the right branch)."""
    re, im = normalised_response(e, fluid, freqs_hz, dp_pilot)
    amp = 10.0 * jnp.log10(re**2 + im**2)
    phase = jnp.unwrap(jnp.arctan2(im, re))
    return amp, jnp.degrees(phase)


def response_figures(freqs_hz, amplitude_db, phase_deg) -> dict:
    """Figures of a response on a dense increasing grid (numpy): the amplitude peak (dB) and its
    frequency, the -3 dB bandwidth and the -90 deg frequency (Hz; linear interpolation, None where the
    grid does not reach them)."""
    f, a, p = (np.asarray(v, dtype=float) for v in (freqs_hz, amplitude_db, phase_deg))
    k = int(np.argmax(a))

    def crossing(y, level):
        below = np.nonzero(y <= level)[0]
        if below.size == 0 or below[0] == 0:
            return None
        j = int(below[0])
        return float(np.interp(level, [y[j], y[j - 1]], [f[j], f[j - 1]]))

    return dict(peak_db=float(max(a[k], 0.0)), peak_hz=float(f[k]) if a[k] > 0 else None,
                bandwidth_3db_hz=crossing(a, -3.0), phase_90_hz=crossing(p, -90.0))
