"""Every number a parameter's comment states is true to its value.

The dumped parameter file is what users read: a comment that says "3 psi" beside 100 psi, or
"1.8 L/min at 1 bar" for a port that passes 3 L/min, misleads them. Two rules, read off the dumped
TOML of the default active-active set and the rig:
1. The first quantity in a comment whose unit measures what the value measures must equal the value
   (to the comment's rounding, 2 %). Later ones of that kind are context ("at 3000 psi").
2. A quantity of another kind ("12 L/min at 1000 psi" beside an area) is a derived claim: each
   parameter whose comment states one has an entry below that recomputes it from the parameters.
   A new comment with a number nobody checks fails the test.
"""

from __future__ import annotations

import math
import re
import tomllib

import pytest

from fcsjax.files import parameters as PF
from fcsjax.physics import units
from fcsjax.physics.components import cylinder, ehsv
from fcsjax.physics.params import Params, field_meta
from fcsjax.physics.system import RigParams

_NUMBER = re.compile(r"(?<![\w.])[+-]*(\d+(?:\.\d+)?(?:e[+-]?\d+)?)\s+([^\s,;:()]+(?:\s[^\s,;:()]+){0,2})")


def quantities(comment: str):
    """``(value_si, dimension, text)`` of every "<number> <unit>" in a comment (longest unit first)."""
    found = []
    for m in _NUMBER.finditer(comment):
        number, words = float(m.group(1)), m.group(2).split(" ")
        for k in range(len(words), 0, -1):
            unit = " ".join(words[:k]).rstrip(".")
            try:
                factor, dim = units._parse(unit)
            except ValueError:
                continue
            if unit not in ("1", "-", "A") or k > 1:  # a bare "A" is the area symbol "A_ip", not amperes
                found.append((number * factor, dim, f"{m.group(1)} {unit}"))
            break
    return found


def entries(params):
    """``(path, value_si, unit, comment)`` of every line of the dumped TOML of ``params``."""
    text = PF.dumps(params)
    table = tomllib.loads(text)
    group = None
    out = []
    for line in text.splitlines():
        if line.startswith("["):
            group = line.strip("[]")
        elif " = " in line and not line.startswith("#"):
            name, rest = line.split(" = ", 1)
            _, comment = rest.split("  # ", 1)
            raw = table
            for key in group.split(".") + [name]:
                raw = raw[key]
            meta = field_meta(params, f"{group}.{name}")
            out.append((f"{group}.{name}", PF.parse_value(f"{group}.{name}", raw, meta), meta["unit"], comment))
    return out


RHO = 850.0


def _flow(cd, area, dp, rho=RHO):
    return cd * area * math.sqrt(2.0 * dp / rho)


def _derived(p: Params):
    """Each derived claim: path -> list of (what the comment says, what the parameters give)."""
    a, s = p.actuator_1, p.surface
    e, c, fl = a.ehsv, a.cylinder, a.fluid
    rb = e.flapper_length + e.feedback_length
    kf_rb2 = e.feedback_spring * rb**2
    rated_opening = ehsv.static_gain(e) * e.rated_current
    leak_200psi = float(cylinder.external_leak(c, fl, 200 * units.PSI))
    stall_moment = 2 * c.piston_area * a.supply.pressure * a.attachment.horn_radius
    return {
        "fluid.viscosity": [(14e-6 * 850.0, fl.viscosity), (850.0, fl.density)],
        "inlet_check.area": [(math.pi * 0.008**2 / 4, a.inlet_check.area)],
        "return_check.area": [(math.pi * 0.008**2 / 4, a.return_check.area)],
        "anticavitation.area": [(math.pi * 0.0062**2 / 4, a.anticavitation.area)],
        "reservoir.capacity": [(66 * 3600.0, a.reservoir.capacity / (2 * leak_200psi))],
        "reservoir.conductance": [(3e-3 / 60, a.reservoir.conductance * 1e5)],
        "ehsv.torque_constant": [(0.020, e.torque_constant * 0.010)],
        "ehsv.armature_inertia": [(500.0, math.sqrt(kf_rb2 / e.armature_inertia) / (2 * math.pi))],
        "ehsv.armature_damping": [(0.5, e.armature_damping / (2 * math.sqrt(e.armature_inertia * kf_rb2)))],
        "ehsv.feedback_spring": [(0.025, ehsv.static_gain(e)), (0.25e-3, ehsv.static_gain(e) * 0.010)],
        "ehsv.pilot_flow_gain": [(250.0, e.pilot_flow_gain * e.flapper_length / (e.spool_area * rb))],
        "ehsv.pilot_flow_pressure": [(0.5, float(ehsv.damping_ratio_pilot(e)))],
        "ehsv.spool_area": [(math.pi * 0.006**2 / 4, e.spool_area),
                            (18.8e-3, math.pi * math.sqrt(4 * e.spool_area / math.pi)),
                            (15e-3, e.area_gradient),
                            (0.80, e.area_gradient / (math.pi * math.sqrt(4 * e.spool_area / math.pi)))],
        # 3/4 of a 6 mm x 30 mm steel cylinder (7850 kg/m^3) and half of two 0.25 cm^3 of oil (850 kg/m^3)
        "ehsv.spool_mass": [(5.21e-3, 0.75 * 7850 * 0.030 * math.pi * 0.006**2 / 4 + 0.5 * 2 * 0.25e-6 * 850),
                            (5.21e-3, e.spool_mass)],
        "ehsv.pilot_natural_frequency": [(79.8, e.pilot_natural_frequency / (2 * math.pi))],
        "ehsv.area_gradient": [(12.4e-3 / 60, float(ehsv.rated_flow(e, fl, 1000 * units.PSI)))],
        "ehsv.pilot_leak_area": [(0.4e-3 / 60, _flow(e.cd, e.pilot_leak_area, 3000 * units.PSI))],
        "ehsv.stop_damping": [(0.3, e.stop_damping / (2 * math.sqrt(e.stop_stiffness * e.spool_mass)), 0.1)],
        "mode_valve.open_area": [(10.0, a.mode_valve.open_area / float(ehsv.land_area(e, rated_opening)), 0.1)],
        "mode_valve.damping_area": [
            (math.pi * 0.002**2 / 4, a.mode_valve.damping_area, 0.05),
            # force / velocity of the piston pushing its own flow through the orifice at 50 mm/s
            (1e5, c.piston_area * RHO / 2 * (c.piston_area * 0.05 / (e.cd * a.mode_valve.damping_area)) ** 2 / 0.05),
        ],
        "cylinder.piston_area": [(52e3, c.piston_area * a.supply.pressure)],
        "cylinder.half_stroke": [(30.0, math.degrees(math.asin(c.half_stroke / a.attachment.horn_radius)))],
        "cylinder.internal_leak_area": [(0.19e-3 / 60, _flow(c.leak_cd, c.internal_leak_area, 1000 * units.PSI))],
        "supply.pump_conductance": [(20e-3 / 60, a.supply.pump_conductance * 150 * units.PSI),
                                    (2850 * units.PSI, a.supply.pressure - 150 * units.PSI),
                                    (3000 * units.PSI, a.supply.pressure)],
        "cylinder.seal_diameter": [(2.5e-3, math.pi / 4 * (c.seal_diameter**2 - 0.030**2))],
        # Hagen-Poiseuille in a concentric annulus, written out: pi D c^3 dp / (12 mu L)
        "cylinder.clearance": [(0.19e-3 / 60, math.pi * c.seal_diameter * c.clearance**3 * 1000 * units.PSI
                                / (12 * fl.viscosity * c.land_length))],
        "cylinder.external_leak_area": [
            (0.05e-6, float(cylinder.external_leak(c, fl, 3000 * units.PSI)) * 60, 0.05)],
        "lvdt.time_constant": [(320.0, 1 / (2 * math.pi * a.lvdt.time_constant)),
                               (4.0, 1 / (2 * math.pi * a.lvdt.time_constant) / (e.pilot_natural_frequency / (2 * math.pi))),
                               (5e3 / 16, 1 / (2 * math.pi * a.lvdt.time_constant), 0.05)],
        "controller.kp": [(2.76e-3 / 1e-3, a.controller.kp)],
        "controller.ki": [(5.1, a.controller.ki / a.controller.kp)],
        "controller.integrator_limit": [(0.18, a.controller.integrator_limit / e.rated_current)],
        "surface.design_hinge_moment": [(10.3e3, stall_moment), (0.75, s.design_hinge_moment / stall_moment)],
    }


def _key(path: str) -> str:
    parts = path.split(".")
    return ".".join(parts[1:]) if parts[0].startswith("actuator") else path


@pytest.mark.parametrize("tree", [Params(), RigParams()], ids=["active-active", "rig"])
def test_first_quantity_of_the_values_kind_equals_the_value(tree):
    wrong = []
    for path, value, unit, comment in entries(tree):
        dim = units.dimension(unit)
        same = [(q, text) for q, d, text in quantities(comment) if d == dim]
        if same and not math.isclose(same[0][0], value, rel_tol=0.02, abs_tol=1e-30):
            wrong.append(f"{path} = {value:g} {unit} but its comment says {same[0][1]!r}: {comment}")
    assert not wrong, "\n".join(wrong)


@pytest.mark.parametrize("tree", [Params(), RigParams()], ids=["active-active", "rig"])
def test_every_quantity_of_another_kind_is_checked(tree):
    derived = _derived(Params())
    unchecked = []
    for path, _value, unit, comment in entries(tree):
        dim = units.dimension(unit)
        other = [text for _, d, text in quantities(comment) if d != dim]
        if other and _key(path) not in derived:
            unchecked.append(f"{path}: {other} in {comment!r}")
    assert not unchecked, "comments state numbers no entry of _derived checks:\n" + "\n".join(unchecked)


@pytest.mark.parametrize("path", sorted(_derived(Params())))
def test_derived_claim(path):
    for claim in _derived(Params())[path]:
        said, actual, rel = (*claim, 0.02) if len(claim) == 2 else claim
        assert float(actual) == pytest.approx(said, rel=rel), f"{path}: the comment says {said:g}, the parameters give {float(actual):g}"


def test_a_changed_value_keeps_no_number_of_the_default():
    """A value the user changed is dumped with its default and the default's rationale, marked as such."""
    from fcsjax.physics.params import replace

    p = replace(Params(), "actuator_1.return_check.cracking", 5 * units.PSI)
    line = next(ln for ln in PF.dumps(p).splitlines() if ln.startswith("cracking") and "34473" in ln)
    assert "changed from the default" in line and "689475" in line


def test_the_return_check_valve_says_its_own_cracking_pressure():
    text = PF.dumps(Params())
    block = text.split("[actuator_1.return_check]")[1].split("[")[0]
    assert "100 psi" in block and "3 psi" not in block
