"""The designed current and the limits as smooth functions of the design's variables: the peak
current on a fine grid, the penalties on the record's limit channels."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from fcsjax.physics.signals import Sequence
from identification.design.space import PEAK_POINTS, PRESSURE_CHANNELS, Limits


def peak_grid(space_ts, start):
    ts = np.asarray(space_ts)
    dt = float(ts[1] - ts[0])
    return jnp.arange(start, float(ts[-1]) + 0.5 * dt / PEAK_POINTS, dt / PEAK_POINTS)


def _wave(a, ph, freqs, t, start):
    return jnp.sum(a[:, None] * jnp.sin(2 * jnp.pi * freqs[:, None] * (t - start)[None, :] + ph[:, None]), axis=0)


def soft_peak(x, sharpness=200.0):
    """A smooth upper bound of ``max |x|`` (within ``log(n) / sharpness`` of it, relative)."""
    m = jnp.max(jnp.abs(x))
    return m * (1.0 + jnp.log(jnp.sum(jnp.exp(sharpness * (jnp.abs(x) / m - 1.0)))) / sharpness)


def limit_excess(y_lim, lim_names, limits: Limits):
    """The sum of squared relative excesses of the record's limit channels over the limits."""
    total = jnp.asarray(0.0)
    for i, c in enumerate(lim_names):
        y = y_lim[..., i]
        if c == "xp_1" and limits.stroke is not None:
            total += jax.nn.relu(soft_peak(y) / limits.stroke - 1.0) ** 2
        if c in PRESSURE_CHANNELS:
            if limits.pressure_max is not None:
                total += jax.nn.relu(_smooth_max(y) / limits.pressure_max - 1.0) ** 2
            if limits.pressure_min is not None:
                total += jax.nn.relu(1.0 - _smooth_min(y) / limits.pressure_min) ** 2
    return total


def _smooth_max(x, sharpness=200.0):
    scale = jnp.max(jnp.abs(x))
    m = jnp.max(x)
    return m + scale * jnp.log(jnp.sum(jnp.exp(sharpness * (x - m) / scale))) / sharpness


def _smooth_min(x, sharpness=200.0):
    return -_smooth_max(-x, sharpness)


def limit_channels(limits: Limits) -> tuple:
    out = []
    if limits.stroke is not None:
        out.append("xp_1")
    if limits.pressure_min is not None or limits.pressure_max is not None:
        out += list(PRESSURE_CHANNELS)
    return tuple(out)


def _levels_wave(levels, step_times, t):
    """A step sequence's value at ``t``: 0 before the first onset, then ``levels[i]`` from ``step_times[i]``."""
    if len(step_times) == 0:
        return jnp.zeros_like(t)
    return Sequence(jnp.asarray(step_times), levels)(t)


def input_wave(a, ph, freqs, levels, step_times, t, start):
    """The designed current at ``t``: the tones plus the step sequence."""
    return _wave(a, ph, freqs, t, start) + _levels_wave(levels, step_times, t)


class WaveBasis:
    """:func:`input_wave` on a fixed grid as a product, for an optimiser that evaluates it thousands
    of times (the small-signal search): each tone's ``sin`` and ``cos`` of ``2 pi f (t - start)`` and
    each level's indicator tabulated once, so that an evaluation is two matrix products instead of
    ``K x len(t)`` sines (``sin(x + ph) = sin x cos ph + cos x sin ph``; equal to :func:`input_wave` to
    rounding). On the shipped example's 14401-point peak grid with 28 tones, the current's soft peak
    and its gradient took 9.8 ms a call by sines (2026-12-25)."""

    def __init__(self, freqs, step_times, t, start):
        x = 2 * np.pi * np.asarray(freqs, dtype=float)[:, None] * (np.asarray(t, dtype=float) - start)[None, :]
        self.sin, self.cos = jnp.asarray(np.sin(x)), jnp.asarray(np.cos(x))  # (K, n)
        t, step_times = np.asarray(t, dtype=float), np.asarray(step_times, dtype=float)
        index = np.searchsorted(step_times, t, side="right") - 1  # the level in force at t (-1: none yet)
        self.levels = jnp.asarray((index[None, :] == np.arange(step_times.size)[:, None]).astype(float))  # (S, n)

    def __call__(self, a, ph, levels):
        return (a * jnp.cos(ph)) @ self.sin + (a * jnp.sin(ph)) @ self.cos + levels @ self.levels


def split_variables(w, K: int):
    """A design vector's parts: ``K`` tone amplitudes' variables, ``K`` phases, then the levels."""
    return w[:K], w[K:2 * K], w[2 * K:]
