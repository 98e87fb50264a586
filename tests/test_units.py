"""Unit conversions at the edges (TOML, CSV, CLI): factors, compound units, dimension checks, parsing.

Reference factors are built from their legal definitions (lb = 0.45359237 kg exactly, g_n = 9.80665
m/s^2, in = 0.0254 m, US gal = 231 in^3), not copied from the module under test.
"""

import math

import pytest

from fcsjax.physics import units
from fcsjax.physics.units import UnitError, conversion_factor, dimension, from_si, parse_quantity, to_si

LB = 0.45359237  # kg
G_N = 9.80665  # m/s^2
IN = 0.0254  # m
LBF = LB * G_N  # N
PSI = LBF / IN**2  # Pa
GAL = 231 * IN**3  # m^3


def close(a, b, rel=1e-13):
    return math.isclose(a, b, rel_tol=rel, abs_tol=0.0)


@pytest.mark.parametrize(
    "value, unit, si_unit, expected",
    [
        (3000.0, "psi", "Pa", 3000 * PSI),
        (1.0, "psi", "Pa", 6894.757293168361),
        (1.0, "bar", "Pa", 1e5),
        (1.4, "GPa", "Pa", 1.4e9),
        (10.0, "gpm", "m^3/s", 10 * GAL / 60),
        (12.0, "L/min", "m^3/s", 12e-3 / 60),
        (12.0, "lpm", "m^3/s", 12e-3 / 60),
        (1.0, "gal/min", "m^3/s", GAL / 60),
        (100.0, "lbf in", "N m", 100 * LBF * IN),
        (1.0, "lbf", "N", 4.4482216152605),
        (30.0, "deg", "rad", math.pi / 6),
        (10.0, "mA", "A", 0.01),
        (5.0, "ms", "s", 5e-3),
        (250.0, "um", "m", 2.5e-4),
        (1.0, "in", "mm", 25.4),
        (2.0, "kg m^2", "kg m^2", 2.0),
        (1.0, "lb in^2", "kg m^2", LB * IN**2),
        (14.0, "cSt", "m^2/s", 14e-6),
        (100.0, "cc", "m^3", 1e-4),
        (50.0, "%", "1", 0.5),
        (3.0, "Hz", "1/s", 3.0),
        # compound units: "/" divides by everything after it
        (1.0, "lbf in s/deg", "N m s/rad", LBF * IN / (math.pi / 180)),
        (1.0, "N m s/deg", "N m s/rad", 180 / math.pi),
        (1.0, "lbf in/deg", "N m/rad", LBF * IN * 180 / math.pi),
        (1.0, "L/min/bar", "m^3/s/Pa", 1e-3 / 60 / 1e5),
        (1.0, "gpm/psi", "m^3/s/Pa", GAL / 60 / PSI),
        (1.0, "lbf s/in", "N s/m", LBF / IN),
        (1.0, "kg/m^3", "kg/m^3", 1.0),
        (1.0, "g/cc", "kg/m^3", 1000.0),
        (1.0, "mm^2", "m^2", 1e-6),
        (1.0, "m^2/s", "m^2/s", 1.0),
    ],
)
def test_to_si(value, unit, si_unit, expected):
    assert close(to_si(value, unit, si_unit), expected)
    # and back
    assert close(from_si(to_si(value, unit, si_unit), si_unit, unit), value)


def test_from_si_round_numbers():
    assert close(from_si(20.684271879505084e6, "Pa", "psi"), 3000.0)
    assert close(from_si(2e-4, "m^3/s", "L/min"), 12.0)
    assert close(from_si(math.pi, "rad", "deg"), 180.0)
    assert close(from_si(0.01, "A", "mA"), 10.0)
    assert close(from_si(1.0, "N m", "lbf in"), 1 / (LBF * IN))


def test_products_and_spellings_are_equivalent():
    # "*" and "." separate factors like a space; m^3/s/Pa == m^3 s^-1 Pa^-1
    assert conversion_factor("N*m", "N m") == 1.0
    assert conversion_factor("N.m", "N m") == 1.0
    assert close(conversion_factor("m^3 s^-1 Pa^-1", "m^3/s/Pa"), 1.0)
    assert close(conversion_factor("N", "kg m/s^2"), 1.0)
    assert close(conversion_factor("Pa", "N/m^2"), 1.0)
    assert close(conversion_factor("N m", "kg m^2/s^2"), 1.0)
    assert dimension("m^3/s/Pa") == dimension("m^3 s^-1 Pa^-1") == (-1, 4, 1, 0, 0)
    assert dimension("N m s/rad") == (1, 2, -1, 0, -1)
    assert dimension("") == dimension("1") == dimension("-") == (0, 0, 0, 0, 0)


def test_describe():
    assert units.describe("psi") == "pressure"
    assert units.describe("lbf in") == "torque"
    assert units.describe("gpm") == "volume flow"
    assert units.describe("deg") == "angle"
    assert units.describe("1") == "dimensionless"
    assert units.describe("N m s/rad") == "kg m^2 s^-1 rad^-1"


@pytest.mark.parametrize(
    "unit, si_unit",
    [
        ("m", "Pa"),  # length for a pressure
        ("psi", "N"),
        ("deg", "m"),  # angle is its own dimension
        ("rad", "1"),
        ("N m", "N m/rad"),  # a torque is not a rotational stiffness
        ("L", "m^3/s"),  # volume for a flow
        ("mA", "s"),  # a current for a time
        ("Hz", "rad/s"),  # cycles per second are not radians per second here
    ],
)
def test_dimension_mismatch_raises(unit, si_unit):
    with pytest.raises(UnitError) as e:
        to_si(1.0, unit, si_unit)
    msg = str(e.value)
    assert unit in msg and si_unit in msg and "\n" not in msg


def test_dimension_mismatch_message_names_both_kinds():
    with pytest.raises(UnitError, match="length.*pressure"):
        to_si(3000.0, "m", "Pa")


@pytest.mark.parametrize("unit", ["furlong", "psig", "m3", "Pa^x", "N/", "kg//m", "mPa s^"])
def test_unknown_or_malformed_unit_raises(unit):
    with pytest.raises(UnitError):
        to_si(1.0, unit, "Pa")


def test_unit_error_is_a_value_error():
    assert issubclass(UnitError, ValueError)


@pytest.mark.parametrize(
    "text, expected",
    [
        ("3000 psi", (3000.0, "psi")),
        ("3000psi", (3000.0, "psi")),
        ("  1.4 GPa ", (1.4, "GPa")),
        ("1.4e9", (1.4e9, "")),
        ("-2.5 mm", (-2.5, "mm")),
        ("+0.1 mA", (0.1, "mA")),
        (".5 L/min", (0.5, "L/min")),
        ("5.", (5.0, "")),
        ("1e-3 m^3/s/Pa", (1e-3, "m^3/s/Pa")),
        ("2.0E+3 N m s/rad", (2000.0, "N m s/rad")),
        ("5e-10 m^3/s/Pa", (5e-10, "m^3/s/Pa")),
    ],
)
def test_parse_quantity(text, expected):
    assert parse_quantity(text) == expected


@pytest.mark.parametrize("text", ["", "psi", "fast", "one psi", "--1 Pa", "e5 Pa"])
def test_parse_quantity_refuses_non_numbers(text):
    with pytest.raises(UnitError):
        parse_quantity(text)


def test_round_trip_of_repr():
    # what params.dumps writes (repr of a float, a space, the SI unit) must read back exactly
    for x in (1.4e9, 5e-10, 20684271.879505083, 1.6 / (2 * math.pi * 500) ** 2, 0.1, 1e-300, -3.3e-5):
        number, unit = parse_quantity(f"{x!r} m^3/s/Pa")
        assert number == x and unit == "m^3/s/Pa"
        assert to_si(number, unit, "m^3/s/Pa") == x
