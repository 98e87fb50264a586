"""Input signals as pure, vmappable functions of time (each an ``eqx.Module``).

Each signal has ``__call__(t)``, ``jump_times()``, the times where it is discontinuous (declared
to the step-size controller so that the solver steps onto them instead of failing across them), and
``max_step()``, the longest solver step that still resolves it (a tenth of the period of its highest
frequency, a sample interval of a record). Without that bound an adaptive solver can step right over
an input that starts gently, such as a sweep from 0 Hz, and return a quiet, wrong, "successful"
trajectory: the error estimate sees only what the state has already done.
Values are SI (A for valve currents, N m for hinge moments, rad for angles).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

NEVER = 1e9  # s: a failure or event time that does not occur in any simulation


POINTS_PER_PERIOD = 10  # max_step of a periodic signal: its shortest period / this


class Signal(eqx.Module):
    def __call__(self, t):
        raise NotImplementedError

    def jump_times(self):
        return jnp.zeros((0,))

    def max_step(self):
        return jnp.asarray(jnp.inf)


def _period_step(frequency):
    f = jnp.abs(jnp.asarray(frequency, dtype=float))
    return jnp.where(f > 0, 1.0 / (POINTS_PER_PERIOD * jnp.where(f > 0, f, 1.0)), jnp.inf)


def max_step(signals) -> jax.Array:
    """The smallest ``max_step()`` of the signals in a pytree (inf when there are none)."""
    steps = [s.max_step() for s in jax.tree.leaves(signals, is_leaf=lambda x: isinstance(x, Signal))
             if isinstance(s, Signal)]
    return jnp.min(jnp.stack(steps)) if steps else jnp.asarray(jnp.inf)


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
    """``offset + amplitude sin(2 pi frequency (t - start) + phase)`` from ``start`` on, ``offset``
    before (a nonzero ``phase`` starts it with a step of ``amplitude sin(phase)``)."""

    amplitude: float = 1.0
    frequency: float = 1.0  # Hz
    offset: float = 0.0
    start: float = 0.0
    phase: float = 0.0  # rad

    def __call__(self, t):
        on = t >= self.start
        wave = jnp.sin(2 * jnp.pi * self.frequency * (t - self.start) + self.phase)
        return self.offset + jnp.where(on, self.amplitude * wave, 0.0)

    def jump_times(self):
        return jnp.atleast_1d(jnp.asarray(self.start, dtype=float))

    def max_step(self):
        return _period_step(self.frequency)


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

    def max_step(self):
        return _period_step(jnp.maximum(jnp.abs(self.f0), jnp.abs(self.f1)))


class Multisine(Signal):
    """``components`` sines of ``amplitude`` each at frequencies spaced evenly from ``f0`` to ``f1`` Hz,
    with Schroeder's phases ``-pi k (k - 1) / n``, from ``start`` on; ``offset`` throughout. A
    broadband identification input that excites every frequency of the band at once; the phases
    keep its peak near ``2 amplitude sqrt(n / 2)`` (twice its rms) where sines starting in phase
    would reach ``n amplitude``."""

    amplitude: float = 1.0
    f0: float = 1.0
    f1: float = 100.0
    components: int = eqx.field(static=True, default=8)
    start: float = 0.0
    offset: float = 0.0

    def _frequencies(self):
        if self.components == 1:
            return jnp.atleast_1d(jnp.asarray(self.f0, dtype=float))
        return jnp.linspace(self.f0, self.f1, self.components)

    def __call__(self, t):
        k = jnp.arange(1, self.components + 1, dtype=float)
        phases = -jnp.pi * k * (k - 1) / self.components
        tau = t - self.start
        wave = jnp.sum(jnp.sin(2 * jnp.pi * self._frequencies() * tau + phases))
        return self.offset + jnp.where(tau >= 0, self.amplitude * wave, 0.0)

    def jump_times(self):
        return jnp.atleast_1d(jnp.asarray(self.start, dtype=float))

    def max_step(self):
        return _period_step(jnp.maximum(jnp.abs(self.f0), jnp.abs(self.f1)))


class Sum(Signal):
    """The sum of several signals."""

    terms: tuple

    def __call__(self, t):
        return sum(s(t) for s in self.terms)

    def jump_times(self):
        return jnp.concatenate([s.jump_times() for s in self.terms])

    def max_step(self):
        return max_step(self.terms)


class Sequence(Signal):
    """A step programme: ``initial`` until ``times[0]``, then at each ``times[i]`` a move to
    ``values[i]``, a step where ``ramps[i]`` is 0, else linear over ``ramps[i]`` seconds.

    ``times`` increasing, each ramp ending no later than the next time (the file reader checks both).
    All four fields are arrays, so sequences of one length share a structure (vmap, one compile).
    """

    times: object  # s, shape (n,)
    values: object  # shape (n,)
    ramps: object  # s, shape (n,), >= 0
    initial: object  # the value before times[0]

    def __init__(self, times, values, ramps=None, initial=0.0):
        self.times = jnp.asarray(times, dtype=float)
        self.values = jnp.asarray(values, dtype=float)
        self.ramps = jnp.zeros_like(self.times) if ramps is None else jnp.asarray(ramps, dtype=float)
        self.initial = jnp.asarray(initial, dtype=float)

    def __call__(self, t):
        ts, rs = self.times, self.ramps
        levels = jnp.concatenate([jnp.atleast_1d(self.initial), self.values])  # the value before entry i, then after
        j = jnp.searchsorted(ts, t, side="right")  # entries started by t (a step applies from its time on)
        k = jnp.maximum(j - 1, 0)
        ramp = rs[k]
        frac = jnp.where(ramp > 0, jnp.clip((t - ts[k]) / jnp.where(ramp > 0, ramp, 1.0), 0.0, 1.0), 1.0)
        # (1 - f) a + f b: exactly a at f = 0 and exactly b at f = 1
        moving = (1.0 - frac) * levels[k] + frac * levels[k + 1]
        return jnp.where(j > 0, moving, levels[0])

    def jump_times(self):
        """Each entry's time and each ramp's end: the kinks and steps."""
        return jnp.concatenate([self.times, self.times + self.ramps])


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
    """A measured input: interpolation of ``values`` at the increasing times ``times`` (held constant
    outside them). For bench records: the logged valve current drives the model.

    With ``slopes`` (the derivative at each sample) it is the cubic Hermite interpolant through the
    samples, else piecewise linear; both kinds have one pytree structure, so that records of either
    kind share compiled code. :meth:`spline` gives the slopes of the not-a-knot cubic spline,
    accurate to O(h^4) for a smooth signal: at 10 samples per period linear interpolation is off by
    about 5 % of the amplitude between samples, the spline by about 0.05 %. A sharp step in the
    record rings in the spline (about 10 % of the step, over two or three samples); ``linear`` has
    no overshoot.
    """

    times: object
    values: object
    slopes: object  # derivative at each sample (zeros when linear)
    cubic: object  # 1.0: cubic Hermite through the slopes, 0.0: linear (data, so both share one structure)

    def __init__(self, times, values, slopes=None):
        self.times = times
        self.values = values
        self.cubic = 0.0 if slopes is None else 1.0
        self.slopes = jnp.zeros_like(jnp.asarray(values, dtype=float)) if slopes is None else slopes

    @classmethod
    def spline(cls, times, values) -> Sampled:
        """The not-a-knot cubic spline through ``(times, values)`` (numpy arrays; slopes precomputed)."""
        from scipy.interpolate import CubicSpline

        times, values = np.asarray(times, dtype=float), np.asarray(values, dtype=float)
        if times.size < 4:
            return cls(times=jnp.asarray(times), values=jnp.asarray(values))
        slopes = CubicSpline(times, values, bc_type="not-a-knot")(times, 1)
        return cls(times=jnp.asarray(times), values=jnp.asarray(values), slopes=jnp.asarray(slopes))

    def __call__(self, t):
        ts, ys = jnp.asarray(self.times), jnp.asarray(self.values)
        linear = jnp.interp(t, ts, ys)
        k = jnp.clip(jnp.searchsorted(ts, t, side="right") - 1, 0, ts.shape[0] - 2)
        h = ts[k + 1] - ts[k]
        s = jnp.clip((t - ts[k]) / h, 0.0, 1.0)  # held at the ends
        d0, d1 = self.slopes[k] * h, self.slopes[k + 1] * h
        h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
        return jnp.where(self.cubic > 0, h00 * ys[k] + h10 * d0 + h01 * ys[k + 1] + h11 * d1, linear)

    def max_step(self):
        """The median sample interval: the record is known only at its samples."""
        ts = jnp.asarray(self.times)
        return jnp.median(jnp.diff(ts)) if ts.shape[0] > 1 else jnp.asarray(jnp.inf)
