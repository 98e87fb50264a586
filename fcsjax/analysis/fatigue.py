"""Fatigue of a load history: rainflow cycle counting (ASTM E1049-85) and Miner's rule.

:func:`rainflow` counts the cycles of a history by the three-point method of ASTM E1049-85,
section 5.4.4 (the ranges of a closed hysteresis loop counted as one cycle, the residue left at the
end counted as half cycles, the start of the history handled as the standard says: a range that
contains the starting point is counted as a half cycle and the starting point discarded). It returns
the ranges, means and counts (0.5 or 1.0) of every counted range.

:class:`SNCurve` is a power-law S-N curve ``N = C S^-m`` in terms of the load *range* S (here the lug
load range in N, so ``C`` is in N^m), with an optional endurance limit: ranges below it do no damage.
:func:`miner_damage` is the Palmgren-Miner sum ``D = sum n_i / N(S_i)``.

Everything is plain numpy (host side): the Monte Carlo of :mod:`fcsjax.montecarlo` calls it per sample
on the lug load history that the batched simulation returns.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np


def reversals(series) -> np.ndarray:
    """The turning points (peaks and valleys) of ``series``, its first and last points included.

    Plateaus count once; a series with fewer than two distinct values gives its first point only.
    """
    x = np.asarray(series, dtype=float).ravel()
    if x.size == 0:
        return x
    # Drop repeated values (plateaus), then keep the points where the slope changes sign.
    keep = np.concatenate([[True], np.diff(x) != 0])
    x = x[keep]
    if x.size < 3:
        return x
    d = np.diff(x)
    turn = np.sign(d[1:]) != np.sign(d[:-1])
    return np.concatenate([[x[0]], x[1:-1][turn], [x[-1]]])


def rainflow(series) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rainflow count of ``series`` (ASTM E1049-85, 5.4.4): ``(ranges, means, counts)``, counts 0.5 or 1.

    The ASTM example history -2, 1, -3, 5, -1, 3, -4, 4, -2 gives ranges 3 (0.5), 4 (1.5 in all),
    6 (0.5), 8 (1.0) and 9 (0.5).
    """
    ranges, means, counts = [], [], []
    stack: list[float] = []
    for point in reversals(series):
        stack.append(float(point))
        while len(stack) >= 3:
            x = abs(stack[-1] - stack[-2])
            y = abs(stack[-2] - stack[-3])
            if x < y:
                break
            mean = 0.5 * (stack[-2] + stack[-3])
            if len(stack) == 3:  # Y contains the starting point: a half cycle, the start discarded
                ranges.append(y), means.append(mean), counts.append(0.5)
                stack.pop(0)
            else:  # a closed loop: one cycle, both its points discarded
                ranges.append(y), means.append(mean), counts.append(1.0)
                last = stack.pop()
                stack.pop()
                stack.pop()
                stack.append(last)
    for a, b in zip(stack[:-1], stack[1:]):  # the residue: half cycles
        ranges.append(abs(b - a)), means.append(0.5 * (a + b)), counts.append(0.5)
    return np.asarray(ranges, dtype=float), np.asarray(means, dtype=float), np.asarray(counts, dtype=float)


def cycle_histogram(ranges, counts, bins) -> tuple[np.ndarray, np.ndarray]:
    """Cycles per range bin: ``(bin_edges, cycles)``."""
    cycles, edges = np.histogram(np.asarray(ranges, dtype=float), bins=bins, weights=np.asarray(counts, dtype=float))
    return edges, cycles


@dataclasses.dataclass(frozen=True)
class SNCurve:
    """``N = C S^-m`` cycles to failure at load range ``S`` (N); ranges below ``endurance`` (N) do no damage.

    :meth:`from_reference` builds it from one point of the curve: ``reference_cycles`` at
    ``reference_range``.
    """

    C: float
    m: float
    endurance: float = 0.0

    def __post_init__(self):
        if not (math.isfinite(self.C) and self.C > 0):
            raise ValueError(f"S-N curve: C = {self.C!r} must be a positive finite number")
        if not (math.isfinite(self.m) and self.m > 0):
            raise ValueError(f"S-N curve: m = {self.m!r} must be a positive finite number")
        if not (math.isfinite(self.endurance) and self.endurance >= 0):
            raise ValueError(f"S-N curve: endurance = {self.endurance!r} must be >= 0")

    @classmethod
    def from_reference(cls, reference_range: float, reference_cycles: float, m: float,
                       endurance: float = 0.0) -> SNCurve:
        if not (reference_range > 0 and reference_cycles > 0):
            raise ValueError("S-N curve: the reference range and cycles must be positive")
        return cls(C=float(reference_cycles) * float(reference_range) ** float(m), m=float(m),
                   endurance=float(endurance))

    def cycles_to_failure(self, ranges) -> np.ndarray:
        """N(S) for each range (inf below the endurance limit or at zero range)."""
        s = np.asarray(ranges, dtype=float)
        with np.errstate(divide="ignore", over="ignore"):
            n = self.C * s ** (-self.m)
        return np.where((s > 0) & (s >= self.endurance), n, np.inf)


def miner_damage(ranges, counts, curve: SNCurve) -> float:
    """Palmgren-Miner damage ``sum n_i / N(S_i)`` of counted ranges (e.g. from :func:`rainflow`)."""
    n = curve.cycles_to_failure(ranges)
    return float(np.sum(np.asarray(counts, dtype=float) / n))


def damage(series, curve: SNCurve) -> float:
    """Miner damage of one pass of a load history: rainflow count, then the Miner sum."""
    r, _, c = rainflow(series)
    return miner_damage(r, c, curve)
