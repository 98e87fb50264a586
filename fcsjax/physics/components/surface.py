"""Lugs, horn kinematics and the control surface (eq. 15)."""

from __future__ import annotations

import jax.numpy as jnp

from fcsjax.physics.params import Attachment, Surface


def attachment_motion(a: Attachment, theta, omega):
    """Linear position (m) and velocity (m/s) of the horn attachment at surface angle ``theta`` (rad).

    The ram acts along a fixed line at horn radius R: x_s = R sin(theta) + offset, so the effective arm
    is dx_s/dtheta = R cos(theta) (virtual work gives torque = F R cos(theta)).
    """
    return a.horn_radius * jnp.sin(theta) + a.rigging_offset, a.horn_radius * jnp.cos(theta) * omega


def effective_arm(a: Attachment, theta):
    """Effective horn radius (m) at angle ``theta``."""
    return a.horn_radius * jnp.cos(theta)


def lug_force(a: Attachment, x_p, v_p, x_s, v_s):
    """Force (N) the lug carries, + pushing the surface towards + theta (Hooke's law plus damping)."""
    return a.lug_stiffness * (x_p - x_s) + a.lug_damping * (v_p - v_s)


def acceleration(s: Surface, torque, theta, omega, hinge_moment):
    """d omega/dt of the surface: I theta'' = T - B theta' - K theta - HM (eq. 15)."""
    return (torque - s.damping * omega - s.stiffness * theta - hinge_moment) / s.inertia
