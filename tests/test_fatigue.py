"""Rainflow counting and Miner damage (fcsjax.analysis.fatigue) against hand-worked and analytic cases."""

import math

import numpy as np
import pytest

from fcsjax.analysis.fatigue import SNCurve, damage, miner_damage, rainflow, reversals


def _by_range(ranges, counts):
    out = {}
    for r, c in zip(ranges, counts):
        out[round(float(r), 9)] = out.get(round(float(r), 9), 0.0) + float(c)
    return out


def test_astm_e1049_example():
    # ASTM E1049-85, Fig. 6 (rainflow counting): the history -2, 1, -3, 5, -1, 3, -4, 4, -2.
    history = [-2, 1, -3, 5, -1, 3, -4, 4, -2]
    r, m, c = rainflow(history)
    assert _by_range(r, c) == {3.0: 0.5, 4.0: 1.5, 6.0: 0.5, 8.0: 1.0, 9.0: 0.5}
    assert math.isclose(c.sum(), 4.0)
    # Worked by hand, in the order counted: 3 (-2..1, half), 4 (1..-3, half), 4 (-1..3, full: mean 1),
    # then the residue -3, 5, -4, 4, -2: 8, 9, 8, 6 as halves (8 twice = one cycle).
    assert r[:3].tolist() == [3.0, 4.0, 4.0] and c[:3].tolist() == [0.5, 0.5, 1.0] and m[2] == 1.0


def test_reversals_drop_plateaus_and_intermediate_points():
    assert reversals([0, 1, 2, 2, 3, 1, 1, 0, 4]).tolist() == [0, 3, 0, 4]
    assert reversals([5, 5, 5]).tolist() == [5]


def test_pure_sine_is_n_cycles_of_twice_the_amplitude():
    amp, n_cycles = 3.0, 7
    t = np.linspace(0.0, n_cycles, 7001)
    r, m, c = rainflow(amp * np.cos(2 * np.pi * t))  # starts and ends at a peak
    assert np.allclose(r, 2 * amp, rtol=1e-6)
    assert math.isclose(c.sum(), n_cycles)
    assert np.allclose(m, 0.0, atol=1e-9)
    # Miner: n / N(2A) with N = C S^-m.
    curve = SNCurve.from_reference(reference_range=10.0, reference_cycles=1e6, m=4.0)
    assert math.isclose(damage(amp * np.cos(2 * np.pi * t), curve), n_cycles / (1e6 * (6.0 / 10.0) ** -4.0),
                        rel_tol=1e-6)


def test_miner_endurance_limit_and_errors():
    curve = SNCurve(C=1e12, m=3.0, endurance=5.0)
    assert miner_damage([4.0, 10.0], [1.0, 0.5], curve) == pytest.approx(0.5 / (1e12 * 10.0 ** -3))
    assert miner_damage([], [], curve) == 0.0
    with pytest.raises(ValueError, match="m ="):
        SNCurve(C=1.0, m=-1.0)
