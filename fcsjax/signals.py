"""Input signals as pure, vmappable functions of time (each an ``eqx.Module``).

Each signal has ``__call__(t)`` and ``jump_times()``, the times where it is discontinuous (declared
to the step-size controller so that the solver steps onto them instead of failing across them).
Values are SI (A for valve currents, N m for hinge moments, rad for angles).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp

NEVER = 1e9  # s: a failure or event time that does not occur in any simulation


class Signal(eqx.Module):
    def __call__(self, t):
        raise NotImplementedError

    def jump_times(self):
        return jnp.zeros((0,))


class Constant(Signal):
    value: float = 0.0

    def __call__(self, t):
        return jnp.asarray(self.value) + 0.0 * t


class Step(Signal):
    """``before`` until ``time``, then ``after``."""

    time: float = 0.0
    after: float = 1.0
    before: float = 0.0

    def __call__(self, t):
        return jnp.where(t < self.time, self.before, self.after)

    def jump_times(self):
        return jnp.atleast_1d(jnp.asarray(self.time, dtype=float))


class Sine(Signal):
    """``offset + amplitude sin(2 pi frequency (t - start))`` from ``start`` on, ``offset`` before."""

    amplitude: float = 1.0
    frequency: float = 1.0  # Hz
    offset: float = 0.0
    start: float = 0.0

    def __call__(self, t):
        on = t >= self.start
        return self.offset + jnp.where(on, self.amplitude * jnp.sin(2 * jnp.pi * self.frequency * (t - self.start)), 0.0)

    def jump_times(self):
        return jnp.atleast_1d(jnp.asarray(self.start, dtype=float))


class Chirp(Signal):
    """Linear sweep from ``f0`` to ``f1`` Hz between ``start`` and ``start + duration``, 0 outside."""

    amplitude: float = 1.0
    f0: float = 0.1
    f1: float = 10.0
    duration: float = 1.0
    start: float = 0.0
    offset: float = 0.0

    def __call__(self, t):
        tau = t - self.start
        k = (self.f1 - self.f0) / self.duration
        on = (tau >= 0) & (tau <= self.duration)
        return self.offset + jnp.where(on, self.amplitude * jnp.sin(2 * jnp.pi * (self.f0 * tau + 0.5 * k * tau**2)), 0.0)

    def jump_times(self):
        return jnp.array([self.start, self.start + self.duration], dtype=float)


class Sum(Signal):
    """The sum of several signals."""

    terms: tuple

    def __call__(self, t):
        return sum(s(t) for s in self.terms)

    def jump_times(self):
        return jnp.concatenate([s.jump_times() for s in self.terms])


class Failures(eqx.Module):
    """Times (s) at which failures begin, per actuator; ``NEVER`` for none.

    Each failure ramps in over ``transition`` seconds (smoothly), so the model runs through it.
    """

    hydraulic_loss: tuple = (NEVER, NEVER)  # loss of hydraulic system k
    electrical_loss: tuple = (NEVER, NEVER)  # loss of actuator k's electrical command (current and solenoid)
    spool_jam: tuple = (NEVER, NEVER)  # actuator k's EHSV spool jams where it is
    transition: float = 2e-3  # s

    def jump_times(self):
        return jnp.concatenate([jnp.asarray(self.hydraulic_loss, dtype=float), jnp.asarray(self.electrical_loss, dtype=float),
                                jnp.asarray(self.spool_jam, dtype=float)])


class Sampled(Signal):
    """A measured input: linear interpolation of ``values`` at the increasing times ``times`` (held
    constant outside them). For bench records: the logged valve current drives the model."""

    times: object = None
    values: object = None

    def __call__(self, t):
        return jnp.interp(t, jnp.asarray(self.times), jnp.asarray(self.values))
