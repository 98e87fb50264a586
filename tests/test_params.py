"""Parameter trees: defaults, validation, the TOML form (round trip, overrides, one-line errors), and
the traceable ``valid``, ``get`` and ``replace``."""

import math
import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fcsjax
from fcsjax.files import parameters as PF
from fcsjax.physics import params as P
from fcsjax.physics.params import ParameterError, Params

BETA = "actuator_1.fluid.bulk_modulus"


def leaves(p):
    return {path: float(v) for path, v, _ in P.leaves_with_meta(p)}


def one_line_error(fn, *names):
    """Call ``fn``; it must raise ParameterError whose message is a single line naming all ``names``."""
    with pytest.raises(ParameterError) as e:
        fn()
    msg = str(e.value)
    assert "\n" not in msg.strip(), msg
    for name in names:
        assert name in msg, (name, msg)
    return msg


# --------------------------------------------------------------------------------------------------
# Defaults and validation
# --------------------------------------------------------------------------------------------------


def test_defaults_validate():
    p = Params()
    assert P.validate(p) is p
    assert bool(P.valid(p))
    assert bool(P.valid(P.as_arrays(p)))


def test_every_leaf_is_documented_with_a_known_unit():
    n = 0
    for path, value, meta in P.leaves_with_meta(Params()):
        n += 1
        assert meta.get("doc"), path
        fcsjax.physics.units.dimension(meta["unit"])  # parses
        assert math.isfinite(float(value)), path
    assert n > 150  # two actuators of ~80 parameters each, and the surface


def test_both_actuators_default_equal():
    leaves_1 = {k.split(".", 1)[1]: v for k, v in leaves(Params()).items() if k.startswith("actuator_1.")}
    leaves_2 = {k.split(".", 1)[1]: v for k, v in leaves(Params()).items() if k.startswith("actuator_2.")}
    assert leaves_1 == leaves_2


@pytest.mark.parametrize(
    "path, value, words",
    [
        ("actuator_1.fluid.bulk_modulus", -1.4e9, ["actuator_1.fluid.bulk_modulus", "> 0"]),
        ("actuator_2.fluid.bulk_modulus", 0.0, ["actuator_2.fluid.bulk_modulus", "> 0"]),
        ("actuator_1.ehsv.cd", 1.2, ["actuator_1.ehsv.cd", "<= 1"]),
        ("actuator_1.lines.inlet_volume", -1e-6, ["actuator_1.lines.inlet_volume"]),
        ("surface.inertia", float("nan"), ["surface.inertia", "finite"]),
        ("actuator_1.cylinder.friction", -1.0, ["actuator_1.cylinder.friction", ">= 0"]),
    ],
)
def test_validate_refuses_unphysical(path, value, words):
    bad = P.replace(Params(), path, value)
    one_line_error(lambda: P.validate(bad), *words)
    assert not bool(P.valid(bad))


def test_non_strict_bound_admits_zero():
    # friction has strict=False: 0 is allowed, and so is the air fraction's lower bound
    p = P.replace(P.replace(Params(), "actuator_1.cylinder.friction", 0.0), "actuator_1.fluid.air_fraction", 0.0)
    P.validate(p)
    assert bool(P.valid(p))


@pytest.mark.parametrize(
    "path, value, other",
    [
        ("actuator_1.mode_valve.switch_high", 400 * 6894.757293168361, "switch_low"),
        ("actuator_2.reservoir.full_pressure", 50 * 6894.757293168361, "precharge"),
        ("actuator_1.supply.return_pressure", 4000 * 6894.757293168361, "supply.pressure"),
    ],
)
def test_validate_cross_field_rules(path, value, other):
    bad = P.replace(Params(), path, value)
    one_line_error(lambda: P.validate(bad), path, other)


# --------------------------------------------------------------------------------------------------
# get / replace
# --------------------------------------------------------------------------------------------------


def test_get_and_replace_by_path():
    p = Params()
    assert P.get(p, BETA) == 1.4e9
    assert P.get(p, "surface.inertia") == 2.0
    q = P.replace(p, BETA, 1.0e9)
    assert P.get(q, BETA) == 1.0e9
    assert P.get(p, BETA) == 1.4e9  # the original is unchanged
    assert P.get(q, "actuator_2.fluid.bulk_modulus") == 1.4e9  # and so is the other actuator
    changed = {k for k, v in leaves(q).items() if v != leaves(p)[k]}
    assert changed == {BETA}


def test_get_replace_errors():
    p = Params()
    one_line_error(lambda: P.get(p, "actuator_1.fluid.bulk_modulous"), "bulk_modulous", "bulk_modulus")
    one_line_error(lambda: P.get(p, "actuator_3.fluid.bulk_modulus"), "actuator_3")
    one_line_error(lambda: P.get(p, "actuator_1.fluid"), "actuator_1.fluid", "group")
    one_line_error(lambda: P.replace(p, "actuator_1.fluid.bulk_modulus.x", 1.0), "bulk_modulus")
    one_line_error(lambda: P.replace(p, "surface.mass", 1.0), "surface.mass")


def test_replace_is_differentiable_and_traceable():
    p = P.as_arrays(Params())

    def f(beta):
        q = P.replace(p, BETA, beta)
        return P.get(q, BETA) ** 2 + P.get(q, "actuator_2.fluid.bulk_modulus")

    assert float(jax.grad(f)(3.0)) == 6.0
    assert float(jax.jit(f)(3.0)) == 9.0 + 1.4e9


# --------------------------------------------------------------------------------------------------
# valid(): traceable
# --------------------------------------------------------------------------------------------------


def stack(ps):
    return jax.tree.map(lambda *x: jnp.stack(x), *[P.as_arrays(p) for p in ps])


def test_valid_under_jit_and_vmap():
    base = Params()
    batch = stack([
        base,
        P.replace(base, BETA, -1.0),  # negative bulk modulus
        P.replace(base, "actuator_2.ehsv.null_bias", 0.003),  # within +-10 mA
        P.replace(base, "actuator_2.ehsv.cd", 1.5),  # Cd > 1
        P.replace(base, "surface.damping", float("inf")),
    ])
    expected = [True, False, True, False, False]
    assert list(np.asarray(jax.jit(jax.vmap(P.valid))(batch))) == expected
    assert list(np.asarray(jax.vmap(P.valid)(batch))) == expected
    assert bool(jax.jit(P.valid)(P.as_arrays(base)))
    # on a whole batch at once valid is True only if every member is
    assert not bool(P.valid(batch))


# --------------------------------------------------------------------------------------------------
# TOML: dumps / from_dict / load / save
# --------------------------------------------------------------------------------------------------


def test_dumps_round_trips_exactly():
    p = Params()
    assert leaves(PF.from_dict(tomllib.loads(PF.dumps(p)))) == leaves(p)


def test_dumps_round_trips_non_default_values_exactly():
    p = Params()
    for path, value in [
        (BETA, 1.2345678901234567e9),
        ("actuator_2.ehsv.null_bias", -1.0 / 3.0 * 1e-4),
        ("actuator_2.ehsv.lap", 2e-6),
        ("actuator_1.cylinder.internal_leak_area", math.pi * 1e-8),
        ("surface.stiffness", 0.0),
        ("actuator_1.fluid.air_fraction", 0.01),
    ]:
        p = P.replace(p, path, value)
    text = PF.dumps(p)
    q = PF.from_dict(tomllib.loads(text))
    assert leaves(q) == leaves(p)
    # through as_arrays as well (float64 keeps every bit)
    assert leaves(PF.from_dict(tomllib.loads(PF.dumps(P.as_arrays(p))))) == leaves(p)


def test_dumps_writes_units_and_docs():
    text = PF.dumps(Params())
    assert "[actuator_1.fluid]" in text and "[surface]" in text
    assert 'bulk_modulus = "1400000000.0 Pa"' in text
    assert "# effective" in text


def test_save_and_load(tmp_path):
    p = P.replace(Params(), "actuator_2.ehsv.null_bias", 1e-4)
    f = tmp_path / "p.toml"
    PF.save(p, f)
    assert leaves(fcsjax.load_params(f)) == leaves(p)
    assert sorted(x.name for x in tmp_path.iterdir()) == ["p.toml"]  # no temporary file left behind


def test_actuator_table_sets_both_and_numbered_table_overrides_one():
    for text in [
        '[actuator.fluid]\nbulk_modulus = "1.2 GPa"\n[actuator_2.fluid]\nbulk_modulus = "1.0 GPa"\n',
        '[actuator_2.fluid]\nbulk_modulus = "1.0 GPa"\n[actuator.fluid]\nbulk_modulus = "1.2 GPa"\n',
    ]:
        p = PF.from_dict(tomllib.loads(text))
        assert P.get(p, "actuator_1.fluid.bulk_modulus") == 1.2e9
        assert P.get(p, "actuator_2.fluid.bulk_modulus") == 1.0e9
        changed = {k for k, v in leaves(p).items() if v != leaves(Params())[k]}
        assert changed == {"actuator_1.fluid.bulk_modulus", "actuator_2.fluid.bulk_modulus"}


def test_units_are_converted():
    text = """
    [actuator.supply]
    pressure = "3000 psi"
    [actuator.ehsv]
    null_bias = "0.1 mA"
    armature_damping = "1 lbf in s/deg"
    [actuator.reservoir]
    conductance = "1.8 L/min/bar"
    [surface]
    inertia = "2.5 kg m^2"
    damping = "60 N m s/rad"
    """
    p = PF.from_dict(tomllib.loads(text))
    for k in (1, 2):
        assert P.get(p, f"actuator_{k}.supply.pressure") == pytest.approx(3000 * 6894.757293168361, rel=1e-15)
        assert P.get(p, f"actuator_{k}.ehsv.null_bias") == pytest.approx(1e-4, rel=1e-15)
        assert P.get(p, f"actuator_{k}.ehsv.armature_damping") == pytest.approx(
            4.4482216152605 * 0.0254 * 180 / math.pi, rel=1e-14)
        assert P.get(p, f"actuator_{k}.reservoir.conductance") == pytest.approx(1.8e-3 / 60 / 1e5, rel=1e-14)
    assert P.get(p, "surface.inertia") == 2.5


def test_from_dict_keeps_base():
    base = P.replace(Params(), "surface.inertia", 3.0)
    p = PF.from_dict({"surface": {"damping": "40 N m s/rad"}}, base=base)
    assert P.get(p, "surface.inertia") == 3.0 and P.get(p, "surface.damping") == 40.0


@pytest.mark.parametrize(
    "text, names",
    [
        # unknown key: names the key (as written) and what the group has
        ('[actuator.fluid]\nbulk_modulous = "1.4 GPa"\n', ["actuator.fluid.bulk_modulous", "bulk_modulus"]),
        ('[actuator_2.ehsv]\ncdd = 0.6\n', ["actuator_2.ehsv.cdd"]),
        # unknown group
        ('[actuator.fluidd]\ndensity = "850 kg/m^3"\n', ["actuator.fluidd.density", "fluidd"]),
        ('[hydraulics]\npressure = "3000 psi"\n', ["hydraulics.pressure"]),
        ('[actuator_3.fluid]\ndensity = "850 kg/m^3"\n', ["actuator_3.fluid.density"]),
        # a group given a value
        ('[actuator]\nfluid = "1 Pa"\n', ["actuator.fluid", "group"]),
        # missing unit, as a TOML number and as a string
        ("[actuator.fluid]\nbulk_modulus = 1.4e9\n", ["actuator.fluid.bulk_modulus", "unit", "Pa"]),
        ('[actuator.fluid]\nbulk_modulus = "1.4e9"\n', ["actuator.fluid.bulk_modulus", "unit"]),
        # wrong dimension
        ('[actuator.supply]\npressure = "3000 m"\n', ["actuator.supply.pressure", "3000 m", "pressure"]),
        ('[surface]\ndamping = "50 N m s"\n', ["surface.damping"]),
        # unparsable values
        ('[actuator.supply]\npressure = "high"\n', ["actuator.supply.pressure", "high"]),
        ('[actuator.supply]\npressure = "3000 pounds"\n', ["actuator.supply.pressure", "pounds"]),
        ("[actuator.supply]\npressure = true\n", ["actuator.supply.pressure"]),
        ("[actuator.supply]\npressure = [3000, 3000]\n", ["actuator.supply.pressure"]),
        # unphysical values
        ('[actuator.fluid]\nbulk_modulus = "-1.4 GPa"\n', ["actuator.fluid.bulk_modulus", "unphysical"]),
        ('[actuator.fluid]\nbulk_modulus = "0 Pa"\n', ["actuator.fluid.bulk_modulus", "unphysical"]),
        ('[actuator_1.lines]\ninlet_volume = "-2 cc"\n', ["actuator_1.lines.inlet_volume", "unphysical"]),
        ('[actuator.cylinder]\ndead_volume_a = "-30 cm^3"\n', ["actuator.cylinder.dead_volume_a"]),
        ("[actuator.ehsv]\ncd = 1.2\n", ["actuator.ehsv.cd", "<= 1"]),
        ('[actuator.ehsv]\nnull_bias = "20 mA"\n', ["actuator.ehsv.null_bias"]),
        # cross-field rule
        ('[actuator_2.mode_valve]\nswitch_high = "400 psi"\n', ["actuator_2.mode_valve.switch_high", "switch_low"]),
    ],
)
def test_load_errors_are_one_line_naming_key_and_file(tmp_path, text, names):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    msg = one_line_error(lambda: fcsjax.load_params(f), str(f), *names)
    assert "Traceback" not in msg


@pytest.mark.parametrize("text", ["[actuator.fluid\nbulk_modulus = 1\n", "bulk_modulus = \n", "a = 1\na = 2\n"])
def test_malformed_toml(tmp_path, text):
    f = tmp_path / "broken.toml"
    f.write_text(text)
    one_line_error(lambda: PF.load(f), str(f), "malformed TOML")


def test_missing_file(tmp_path):
    f = tmp_path / "nowhere.toml"
    one_line_error(lambda: PF.load(f), str(f), "no such file")


def test_parameter_error_is_a_value_error():
    assert issubclass(ParameterError, ValueError)
