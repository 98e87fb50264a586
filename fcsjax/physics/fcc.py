"""The flight control electronics of one actuator, one sample at a time (paper Fig. 3-3 to 3-5).

Signal order per sample k (period T):

    Theta_Cmd --ADC--> rate limiter --> limit to the stops --> kinematics x = R sin(theta) --+
    LVDT (demodulated, continuous in the plant) --ADC (+ noise)--> x_lvdt ---------------(-)-+
        error --> discrete PID (clamped integrator, filtered derivative) --> saturation --DAC--> i_k

``i_k`` is then held for one period (zero-order hold) while the plant is integrated. Everything here
is pure and traceable: a controller's state is a small ``eqx.Module`` of arrays, so the two lanes of
the active-active system are one ``vmap``.

Quantisers round the value but pass the gradient straight through (``x + stop_gradient(q(x) - x)``):
rounding has zero derivative almost everywhere, and with it every gradient through the loop (a
fit, a linearisation) would lose the feedback path. The forward values are exactly quantised.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from fcsjax.physics.params import Controller


def quantise(x, full_scale, bits):
    """Mid-tread quantiser over ``[-full_scale, full_scale]`` with ``2**bits`` levels, clipped to range.

    Value: ``lsb * round(x / lsb)``, ``lsb = 2 full_scale / 2**bits``; gradient: that of the clip.
    """
    lsb = 2.0 * full_scale / 2.0**bits
    top = full_scale - lsb  # a two's-complement converter's largest positive code
    xc = jnp.clip(x, -full_scale, top)
    return xc + jax.lax.stop_gradient(lsb * jnp.round(xc / lsb) - xc)


def rate_limit(previous, target, max_rate, period):
    """One step of a rate limiter: move from ``previous`` towards ``target`` by at most ``max_rate * period``."""
    step = max_rate * period
    return previous + jnp.clip(target - previous, -step, step)


class PidState(eqx.Module):
    integrator: jax.Array  # A, integral term
    derivative: jax.Array  # A, filtered derivative term
    error: jax.Array  # m, error at the previous sample


def pid_step(c: Controller, s: PidState, error, period):
    """Discrete PID: returns ``(current before the DAC, new state)``.

    u_k = Kp e_k + I_k + D_k, saturated at ``current_limit``;
    D_k = (Tf D_{k-1} + Kd (e_k - e_{k-1})) / (Tf + T)   (backward-Euler filtered derivative);
    I_{k+1} = clip(I_k + Ki T e_k, +-integrator_limit), but only while the output is not saturated in
    the direction the error pushes (conditional integration: no windup on a long rate-limited ramp).
    """
    tf = c.derivative_filter
    d = (tf * s.derivative + c.kd * (error - s.error)) / (tf + period)
    u_free = c.kp * error + s.integrator + d
    u = jnp.clip(u_free, -c.current_limit, c.current_limit)
    winding = (jnp.abs(u_free) > c.current_limit) & (jnp.sign(error) == jnp.sign(u_free))
    i_next = jnp.where(winding, s.integrator, s.integrator + c.ki * period * error)
    i_next = jnp.clip(i_next, -c.integrator_limit, c.integrator_limit)
    return u, PidState(integrator=i_next, derivative=d, error=error)


class LaneState(eqx.Module):
    """State of one lane between samples."""

    reference: jax.Array  # rad, rate-limited surface command
    pid: PidState
    current: jax.Array  # A, the held DAC output


class LaneSignals(eqx.Module):
    """What one lane computed at a sample (SI): for outputs and plots."""

    command: jax.Array  # rad, command after the ADC
    reference: jax.Array  # rad, after the rate limiter and the stop limit
    ram_command: jax.Array  # m
    measured: jax.Array  # m, LVDT after the ADC
    error: jax.Array  # m
    current: jax.Array  # A, DAC output


def reference_to_ram(c: Controller, theta):
    """Kinematics of the loop: ram position (m) for a surface angle (rad), with the lane's nominal horn."""
    return c.horn_radius * jnp.sin(theta)


def lane_step(c: Controller, s: LaneState, theta_cmd, lvdt, noise, period):
    """One sample of one lane: command (rad) and LVDT reading (m, before the ADC) in, new state out."""
    cmd = quantise(theta_cmd, c.command_range, c.adc_bits)
    ref = jnp.clip(rate_limit(s.reference, cmd, c.rate_limit, period), -c.angle_limit, c.angle_limit)
    x_cmd = reference_to_ram(c, ref)
    measured = quantise(lvdt + noise, c.lvdt_range, c.adc_bits)
    error = x_cmd - measured
    u, pid = pid_step(c, s.pid, error, period)
    current = quantise(u, c.dac_range, c.dac_bits)
    signals = LaneSignals(command=cmd, reference=ref, ram_command=x_cmd, measured=measured, error=error,
                          current=current)
    return LaneState(reference=ref, pid=pid, current=current), signals


def lane_trim(c: Controller, theta_cmd, current, error):
    """The lane's state in a steady state with command ``theta_cmd``: held ``current``, steady ``error``."""
    ref = jnp.clip(theta_cmd, -c.angle_limit, c.angle_limit)
    integrator = jnp.clip(current - c.kp * error, -c.integrator_limit, c.integrator_limit)
    zero = jnp.zeros_like(current)
    return LaneState(reference=ref, pid=PidState(integrator=integrator, derivative=zero, error=error),
                     current=current)
