"""The default servovalve's geometry is one spool (issue 38): its ported periphery fits on its
circumference, its mass is that of a steel spool of its diameter and a stated length with some oil,
and the pilot stage's stated dynamics and spool loop are kept whatever Av and Mv are."""

from __future__ import annotations

import math

import pytest

from fcsjax.physics.components import ehsv as ehsv_mod
from fcsjax.physics.params import Ehsv

RHO_STEEL = 7850.0  # kg/m^3, steel
RHO_OIL = 850.0  # kg/m^3, MIL-H-5606
SPOOL_LENGTH = 30e-3  # m, a flight servovalve's spool (the 30 mm)


def _diameter(e: Ehsv) -> float:
    return math.sqrt(4.0 * float(e.spool_area) / math.pi)


def test_the_ported_periphery_fits_on_the_spool():
    e = Ehsv()
    assert float(e.area_gradient) <= math.pi * _diameter(e)


def test_the_spool_mass_is_a_steel_spool_with_some_oil():
    """Within a factor 2 of a solid steel cylinder of the spool's diameter and 30 mm, plus up to
    1 cm^3 of oil (a real spool's necks take steel away, its end chambers' oil moves with it)."""
    e = Ehsv()
    d = _diameter(e)
    solid = RHO_STEEL * SPOOL_LENGTH * math.pi * d**2 / 4
    for oil in (0.0, 1e-6 * RHO_OIL):
        assert 0.5 <= float(e.spool_mass) / (solid + oil) <= 2.0, (float(e.spool_mass), solid, oil)


def test_the_pilot_stage_keeps_its_stated_dynamics():
    """w_hp, d_hp and the spool loop's 250 rad/s do not depend on the chosen Av and Mv."""
    e = Ehsv()
    rb = float(e.flapper_length + e.feedback_length)
    assert float(ehsv_mod.natural_frequency_pilot(e)) == pytest.approx(501.3, rel=1e-12)
    assert float(ehsv_mod.damping_ratio_pilot(e)) == pytest.approx(0.5, rel=1e-12)
    assert float(e.pilot_flow_gain * e.flapper_length / (e.spool_area * rb)) == pytest.approx(250.0, rel=1e-12)
