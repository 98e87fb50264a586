"""Smooth, differentiable stand-ins for the kinks of hydraulic models.

Every square root, absolute value and clip that a hydraulic model needs is regularised here once, so
that values *and* gradients stay finite at zero pressure drop, at check-valve cracking and at hard
stops. Each function says what it regularises and why.
"""

from __future__ import annotations

import jax.numpy as jnp


def signed_sqrt(dp, dp_transition):
    """sign(dp) * sqrt(|dp|), made smooth and linear through zero.

    ``dp / (dp^2 + dp_t^2)^(1/4)``: equals the turbulent-orifice law for ``|dp| >> dp_t`` (relative
    error below ``(dp_t/dp)^2 / 4``) and is linear (laminar) for ``|dp| << dp_t``. The physical reason
    is that an orifice's flow turns laminar at low Reynolds number; the numerical one is that
    d sqrt(|dp|)/d dp is infinite at zero, which would poison gradients and the Newton iterations of
    the stiff solver.
    """
    # Inject dp_t to keep the derivative of the square root finite at dp = 0.
    return dp / (dp * dp + dp_transition * dp_transition) ** 0.25


def orifice_flow(cd, area, dp, density, dp_transition):
    """Orifice flow Q = Cd A sqrt(2 dp / rho) (m^3/s), signed, regularised at dp = 0 (eq. 5)."""
    return cd * area * jnp.sqrt(2.0 / density) * signed_sqrt(dp, dp_transition)


def smooth_relu(x, eps):
    """max(x, 0), smoothed over a width ``eps``: 0.5 (x + sqrt(x^2 + eps^2))."""
    return 0.5 * (x + jnp.sqrt(x * x + eps * eps))


def contact_depth(x, width):
    """max(x, 0) with its corner rounded over ``width``: exactly 0 for x <= 0, x^2/(2 width) up to
    ``width``, x - width/2 beyond. C1, and (unlike ``smooth_relu``) exactly zero out of contact, so a
    hard stop exerts no force at all away from it."""
    quad = x * x / (2.0 * width)
    return jnp.where(x <= 0.0, 0.0, jnp.where(x < width, quad, x - 0.5 * width))


def smoothstep(x):
    """0 for x <= 0, 1 for x >= 1, the cubic 3x^2 - 2x^3 between: C1, so gradients are continuous."""
    u = jnp.clip(x, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def series_area(a1, a2):
    """Effective area of two orifices in series with the same Cd: a1 a2 / sqrt(a1^2 + a2^2).

    The tiny floor keeps the value and its gradient finite when both areas are zero.
    """
    return a1 * a2 / jnp.sqrt(a1 * a1 + a2 * a2 + 1e-30)


def hard_stop_force(x, v, lower, upper, stiffness, damping, width):
    """Force (N) of two stiff, damped end stops at ``lower`` and ``upper`` on a body at x, v.

    Penetration is ``contact_depth`` of the overlap (rounded over ``width``), the spring is linear in it
    and the damping is switched on with penetration (pen / (pen + width)), so the contact force is
    continuous and differentiable everywhere and there is no damping force away from the stops.
    Positive force pushes towards +x.
    """
    pen_hi = contact_depth(x - upper, width)
    pen_lo = contact_depth(lower - x, width)
    gate_hi = pen_hi / (pen_hi + width)
    gate_lo = pen_lo / (pen_lo + width)
    return -stiffness * (pen_hi - pen_lo) - damping * v * (gate_hi + gate_lo)


def ramp(t, t_start, duration):
    """0 before ``t_start``, 1 after ``t_start + duration``, smooth (``smoothstep``) between."""
    return smoothstep((t - t_start) / duration)
