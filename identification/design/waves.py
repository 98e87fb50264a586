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


def split_variables(w, K: int):
    """A design vector's parts: ``K`` tone amplitudes' variables, ``K`` phases, then the levels."""
    return w[:K], w[K:2 * K], w[2 * K:]
