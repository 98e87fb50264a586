"""Parameter trees of the plant, their documented defaults and validation.

Every parameter is a field of a small, final ``eqx.Module`` with its SI unit, a one-line source or
rationale, and its physical bounds in the field's metadata. The trees are pytrees, so a batch of
parameter sets is a tree of arrays (vmap) and a gradient is a tree of the same shape (grad).

The defaults describe a plausible transport-aircraft aileron/elevator actuator on a 3000 psi system
with MIL-H-5606 fluid. Where a value is the paper's, it says so; where it is ours, it says why.

Parameter files (TOML, a unit in every dimensional value) are read and written by
:mod:`fcsjax.files.parameters`.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp

from fcsjax.physics import units


class ParameterError(ValueError):
    """A parameter file or value that is unreadable, unknown, mis-dimensioned or unphysical."""


def param(default, unit: str, doc: str, *, lo: float | None = None, hi: float | None = None, strict: bool = True):
    """A parameter field: ``default`` in SI ``unit``; physical bounds ``lo`` < x (<= if not strict) <= ``hi``."""
    return eqx.field(default=default, metadata=dict(unit=unit, doc=doc, lo=lo, hi=hi, strict=strict))


# --------------------------------------------------------------------------------------------------
# Per-actuator blocks
# --------------------------------------------------------------------------------------------------

_BETA = 1.4e9  # Pa
# The spool (issue 38): 6 mm diameter, so that its 18.8 mm circumference carries the 15 mm ported
# periphery (area_gradient; 80 % ported, the rest bridges between the bushing's slots); 30 mm long.
# Its mass: the lands and necks take 3/4 of the solid steel cylinder's (7850 kg/m^3; assumed), plus
# half the oil of its two 0.25 cm^3 end chambers (850 kg/m^3), the oil pushed along with it.
_D_SPOOL, _L_SPOOL, _RHO_STEEL, _V_END = 6e-3, 30e-3, 7850.0, 0.25e-6  # m, m, kg/m^3, m^3 per end chamber
_AV = math.pi * _D_SPOOL**2 / 4  # m^2, the spool's end area
_MV = 0.75 * _RHO_STEEL * _L_SPOOL * _AV + 0.5 * 2 * _V_END * 850.0  # kg: 5.21 g
_W_HP = 501.3  # rad/s, the paper's eq. (16)
_PUMP_G = (20e-3 / 60) / (150 * units.PSI)  # m^3/s/Pa: 20 L/min over 150 psi of compensator droop
# Piston clearance seal: 64 mm bore (2.5e-3 m^2 of annulus about a 30 mm rod), 10 mm land, concentric,
# MIL-H-5606 at 0.012 Pa s; the clearance that passes 0.19 L/min at 1000 psi, as the orifice A_ip does.
_D_SEAL, _L_LAND = 0.064, 0.01
_C_PISTON = (12 * 0.012 * _L_LAND * (0.19e-3 / 60) / (math.pi * _D_SEAL * 1000 * units.PSI)) ** (1 / 3)


class Fluid(eqx.Module):
    """Hydraulic fluid of one hydraulic system (MIL-H-5606 at about 40 degC)."""

    density: float = param(850.0, "kg/m^3", "MIL-H-5606 at 40 degC (MIL-PRF-5606 data sheet)", lo=0.0)
    viscosity: float = param(0.012, "Pa s", "dynamic; 14 cSt x 850 kg/m^3 at 40 degC (MIL-PRF-5606)", lo=0.0)
    bulk_modulus: float = param(
        _BETA, "Pa", "effective, 1.4 GPa: 5606's tangent modulus is about 1.6 GPa at 3000 psi (SAE AIR1362), less hose and air", lo=0.0
    )
    air_fraction: float = param(
        0.0, "1", "free air volume per liquid volume at atmospheric pressure; 0 = constant bulk modulus",
        lo=0.0, hi=0.5, strict=False,
    )
    atmospheric_pressure: float = param(101325.0, "Pa", "absolute pressure of gauge zero (ISA sea level)", lo=0.0)
    laminar_transition: float = param(
        5e4, "Pa", "orifice pressure drop below which flow turns laminar (regularises sqrt at 0)", lo=0.0
    )


class Supply(eqx.Module):
    """Hydraulic system: fixed-pressure pump (eq. 1), pressure and return lines (eq. 2-4, transit time)."""

    pressure: float = param(3000 * units.PSI, "Pa", "pump stagnation pressure, 3000 psi system", lo=0.0)
    return_pressure: float = param(50 * units.PSI, "Pa", "aircraft return line, typ. 50 psi", lo=0.0, strict=False)
    line_diameter: float = param(7.9e-3, "m", "7.9 mm bore: 9.5 mm (3/8 in) tube with 0.8 mm (0.032 in) wall", lo=0.0)
    line_length: float = param(6.0, "m", "pressure line from the system manifold to the actuator", lo=0.0)
    return_line_diameter: float = param(
        10.9e-3, "m", "10.9 mm bore: 12.7 mm (1/2 in) tube with 0.9 mm (0.035 in) wall", lo=0.0)
    return_line_length: float = param(6.0, "m", "return line from the actuator to the system manifold", lo=0.0)
    loss_time: float = param(0.02, "s", "decay time of the pump pressure when the system is lost", lo=0.0)
    # The pump with spin-down and a gas-charged accumulator at its outlet, in systems built with
    # accumulator=True (ActiveActive, Rig; docs/model.md, Bench options); unused by the paper's pump.
    spin_down_time: float = param(
        0.5, "s", "time constant of the pump pressure's decay after a loss: coast-down of an electric motor pump, "
        "its rotor's kinetic energy against the pump's torque at system pressure (assumed)", lo=0.0)
    pump_conductance: float = param(
        _PUMP_G, "m^3/s/Pa", "pressure compensator droop: 20 L/min at 150 psi below the setting (full flow at "
        "2850 psi, as 3000 psi aircraft pumps are rated)", lo=0.0)
    outlet_volume: float = param(1e-4, "m^3", "100 cm^3: oil of the pump outlet, filter and manifold up to the line", lo=0.0)
    accumulator_volume: float = param(1e-3, "m^3", "1 L: gas volume at the precharge pressure (assumed)", lo=0.0)
    precharge: float = param(
        1500 * units.PSI, "Pa", "1500 psi: nitrogen precharge, half the system pressure (gauge; sizing guides "
        "put it at 0.9 of the lowest working pressure)", lo=0.0)
    polytropic_exponent: float = param(
        1.4, "1", "n of p V^n = const: 1.4 adiabatic nitrogen (discharge within seconds), 1.0 isothermal (slow)",
        lo=1.0, hi=1.67, strict=False)


class CheckValve(eqx.Module):
    """Poppet check valve, eq. (5): Cd rises from 0 at ``cracking`` to ``cd`` at ``cracking + full_open``.

    With ``cracking = 0`` this is the paper's ramp of Cd with pressure drop; a non-zero cracking
    pressure is what lets the return valve hold pressure in the actuator after a hydraulic failure.
    """

    area: float = param(5e-5, "m^2", "8 mm seat", lo=0.0)
    cd: float = param(0.65, "1", "poppet discharge coefficient (Merritt, sec. 3.2)", lo=0.0, hi=1.0)
    cracking: float = param(3 * units.PSI, "Pa", "3 psi: low cracking pressure, opens as soon as the pump pressure leads", lo=0.0, strict=False)
    full_open: float = param(10 * units.PSI, "Pa", "10 psi above cracking for full Cd", lo=0.0)


_RETURN_CHECK_DOCS = dict(
    cracking="100 psi: holds about that pressure in the actuator after a hydraulic loss (docs/paper_model.md)",
    full_open="30 psi above cracking for full Cd",
)
_ANTICAVITATION_DOCS = dict(
    area="6.2 mm seat",
    cracking="2 psi: opens as soon as a chamber falls below the return pressure",
)


def _return_check() -> CheckValve:
    return CheckValve(cracking=100 * units.PSI, full_open=30 * units.PSI)


def _anticavitation() -> CheckValve:
    return CheckValve(area=3e-5, cracking=2 * units.PSI, full_open=10 * units.PSI)


class Lines(eqx.Module):
    """Line volumes inside the actuator manifold (eq. 6)."""

    inlet_volume: float = param(2e-5, "m^3", "passages between inlet check valve and EHSV P port", lo=0.0)
    return_volume: float = param(2e-5, "m^3", "passages between EHSV T port and return check valve", lo=0.0)


class Reservoir(eqx.Module):
    """Spring-loaded compensator on the return side; keeps pressure and volume after a hydraulic loss."""

    capacity: float = param(1e-4, "m^3", "100 cm^3: makes up the rod seals' external leakage in damped mode for 66 h at 200 psi", lo=0.0)
    precharge: float = param(80 * units.PSI, "Pa", "80 psi: spring pressure when nearly empty", lo=0.0, strict=False)
    full_pressure: float = param(200 * units.PSI, "Pa", "200 psi: spring pressure at capacity", lo=0.0)
    conductance: float = param(5e-10, "m^3/s/Pa", "laminar port: 3 L/min at 1 bar", lo=0.0)


class Ehsv(eqx.Module):
    """Two-stage flapper-nozzle servovalve with mechanical feedback (eq. 7-9, Fig. 3-12, 3-13)."""

    # First stage: torque motor, armature/flapper, feedback spring (eq. 7-8, Kan = 0).
    torque_constant: float = param(2.0, "N m/A", "Kt: 20 mN m at 10 mA rated current", lo=0.0)
    armature_inertia: float = param(
        1.6 / (2 * math.pi * 500) ** 2, "kg m^2", "Ja: armature natural frequency 500 Hz with Kf (r+b)^2", lo=0.0
    )
    armature_damping: float = param(5.09e-4, "N m s/rad", "damping ratio 0.5 of the armature", lo=0.0, strict=False)
    flapper_length: float = param(3e-3, "m", "r: pivot to nozzle", lo=0.0)
    feedback_length: float = param(17e-3, "m", "b: nozzle to feedback ball", lo=0.0)
    feedback_spring: float = param(4000.0, "N/m", "Kf: static gain 0.025 m/A (0.25 mm at 10 mA)", lo=0.0)
    # Pilot stage, eq. (9).
    pilot_flow_gain: float = param(
        250.0 * _AV * 20e-3 / 3e-3, "m^2/s", "Kqp: spool loop at 250 rad/s = Kqp r / (Av (r+b))", lo=0.0
    )
    pilot_flow_pressure: float = param(
        2 * 0.5 * _AV**2 / (_W_HP * _MV), "m^3/s/Pa", "Kcp: pilot damping ratio 0.5", lo=0.0, strict=False
    )
    pilot_reference_dp: float = param(20e6, "Pa", "pressure drop at which Kqp is quoted", lo=0.0)
    spool_area: float = param(
        _AV, "m^2", "Av: 6 mm spool end; its circumference 18.8 mm carries the 15 mm ported periphery w (80 %)", lo=0.0)
    spool_mass: float = param(
        _MV, "kg", "Mv: 5.21 g: 3/4 of a solid 6 mm x 30 mm steel cylinder (lands and necks; assumed) and half the oil "
        "of its two 0.25 cm^3 end chambers", lo=0.0)
    pilot_natural_frequency: float = param(
        _W_HP, "rad/s", "w_hp: the paper's eq. 16, 79.8 Hz, the pilot stage's stated response (not a fluid volume)",
        lo=0.0,
    )
    # Second stage (metering lands, Fig. 3-13).
    area_gradient: float = param(
        0.015, "m", "w: ported periphery (within the spool's circumference); 12.4 L/min at 1000 psi at rated opening",
        lo=0.0)
    lap: float = param(0.0, "m", "land lap, + overlap, - underlap; 0 = critically lapped", lo=-1e-3, hi=1e-3)
    radial_clearance: float = param(2.5e-6, "m", "spool-bore radial clearance: land leakage", lo=0.0, strict=False)
    pilot_leak_area: float = param(5e-8, "m^2", "always-open P->T pilot path, 0.4 L/min at 3000 psi", lo=0.0, strict=False)
    cd: float = param(0.61, "1", "sharp-edged metering orifice (Merritt, sec. 3.2)", lo=0.0, hi=1.0)
    spool_stroke: float = param(3e-4, "m", "spool end stops at +-0.3 mm", lo=0.0)
    stop_stiffness: float = param(1e8, "N/m", "spool end stop contact", lo=0.0)
    stop_damping: float = param(
        2 * 0.3 * math.sqrt(1e8 * _MV), "N s/m", "spool end stop, damping ratio 0.3 with Mv", lo=0.0, strict=False)
    null_bias: float = param(0.0, "A", "current offset of the valve null", lo=-0.01, hi=0.01)
    rated_current: float = param(0.01, "A", "10 mA rated current (for scaling and data sheets)", lo=0.0)
    jam_time_constant: float = param(1e-3, "s", "how fast a jammed spool's velocity dies", lo=0.0)


class ModeValve(eqx.Module):
    """Mode select valve piloted by a solenoid operated valve (active / damped, or bypass)."""

    open_area: float = param(4e-5, "m^2", "ports in active mode, 10x the EHSV's rated opening", lo=0.0)
    damping_area: float = param(3e-6, "m^2", "damping orifice (2 mm): ~1e5 N s/m at 50 mm/s", lo=0.0)
    bypass_area: float = param(1e-4, "m^2", "chamber interconnection in bypass mode", lo=0.0)
    bypass: float = param(0.0, "1", "1 = the valve fails to bypass instead of damped", lo=0.0, hi=1.0, strict=False)
    switch_low: float = param(500 * units.PSI, "Pa", "500 psi: pilot pressure where the spool starts to move", lo=0.0)
    switch_high: float = param(1000 * units.PSI, "Pa", "1000 psi: pilot pressure for full active", lo=0.0)
    time_constant: float = param(0.02, "s", "mode valve stroke time", lo=0.0)


class Cylinder(eqx.Module):
    """Balanced cylinder, chambers (eq. 10-13) and piston with hard stops (eq. 14)."""

    piston_area: float = param(2.5e-3, "m^2", "Ap: 52 kN stall at 3000 psi for a transport aileron", lo=0.0)
    half_stroke: float = param(0.05, "m", "hard stops at +-50 mm (surface +-30 deg)", lo=0.0)
    dead_volume_a: float = param(3e-5, "m^3", "chamber A volume at the stop plus passages", lo=0.0)
    dead_volume_b: float = param(3e-5, "m^3", "chamber B volume at the stop plus passages", lo=0.0)
    internal_leak_area: float = param(4e-8, "m^2", "A_ip: 0.19 L/min across the piston at 1000 psi", lo=0.0, strict=False)
    external_leak_area: float = param(6e-12, "m^2", "A_ep: 0.05 mL (about a drop) per minute past each rod seal at 3000 psi", lo=0.0, strict=False)
    leak_cd: float = param(0.61, "1", "discharge coefficient of the leakage paths", lo=0.0, hi=1.0)
    # The annular-clearance laminar law of the internal leak (docs/model.md, Bench options).
    laminar_leak: float = param(
        0.0, "1", "1 = the internal leak is the laminar flow of the piston's annular clearance; 0 = the orifice "
        "law of internal_leak_area", lo=0.0, hi=1.0, strict=False)
    seal_diameter: float = param(_D_SEAL, "m", "D: 64 mm piston bore, 2.5e-3 m^2 of annulus about a 30 mm rod", lo=0.0)
    land_length: float = param(_L_LAND, "m", "L: 10 mm axial length of the piston's sealing land", lo=0.0)
    clearance: float = param(
        _C_PISTON, "m", "c: radial clearance of the piston land, 14.9 um: 0.19 L/min at 1000 psi concentric, as A_ip",
        lo=0.0, strict=False)
    eccentricity: float = param(
        0.0, "1", "e: offset of the piston over c, 0 concentric; fully eccentric (1) leaks 2.5 times as much",
        lo=0.0, hi=1.0, strict=False)
    piston_mass: float = param(4.0, "kg", "Mp: piston and rod", lo=0.0)
    friction: float = param(2000.0, "N s/m", "Bp: viscous seal friction", lo=0.0, strict=False)
    # Coulomb and Stribeck friction of the seals (docs/model.md, Bench options); 0 N: the paper's viscous seal.
    coulomb_friction: float = param(
        0.0, "N", "Fc: 0 N, none; suggested 1 to 3 % of the 52 kN stall force Ap P for elastomer seals", lo=0.0,
        strict=False)
    static_friction: float = param(
        0.0, "N", "Fs: 0 N, none; breakout force at rest, typically 1.2 to 1.5 times Fc", lo=0.0, strict=False)
    stribeck_velocity: float = param(
        5e-3, "m/s", "vs: 5 mm/s, where the friction falls from Fs to Fc (mixed lubrication; assumed, fit to a "
        "bench's friction-velocity map)", lo=0.0)
    friction_width: float = param(
        1e-4, "m/s", "v_w: 0.1 mm/s, width of the smooth sign tanh(v / v_w): below it the seal creeps instead of "
        "sticking", lo=0.0)
    spring: float = param(0.0, "N/m", "Kp: none in a plain actuator", lo=0.0, strict=False)
    stop_stiffness: float = param(1e8, "N/m", "hard stop contact stiffness", lo=0.0)
    stop_damping: float = param(1e5, "N s/m", "hard stop contact damping", lo=0.0, strict=False)
    stop_width: float = param(1e-4, "m", "smoothing width of the hard-stop contact", lo=0.0)


class Attachment(eqx.Module):
    """Lug between rod end and surface horn (Hooke's law) and the horn kinematics."""

    lug_stiffness: float = param(
        1.78e8, "N/m", "lug, bearing and backup structure; with the design hinge moment it sets the paper's steady-state "
        "error of its heavy-load cases (calibrated, fcsjax paper)", lo=0.0)
    lug_damping: float = param(500.0, "N s/m", "structural damping of the lug", lo=0.0, strict=False)
    horn_radius: float = param(0.1, "m", "R: effective arm R cos(theta)", lo=0.0)
    rigging_offset: float = param(0.0, "m", "rod-end rigging error at zero surface angle", lo=-0.01, hi=0.01)




class Lvdt(eqx.Module):
    """Ram position sensor (LVDT) and its demodulator, as the position loop sees it."""

    gain_error: float = param(0.0, "1", "scale factor error, 0 % nominal (a unit's is typically within +-0.5 %)", lo=-0.2, hi=0.2)
    offset: float = param(0.0, "m", "null offset, 0 mm nominal (rigging of the sensor, typically within +-0.1 mm)", lo=-0.005, hi=0.005)
    time_constant: float = param(
        5e-4, "s", "demodulator low-pass, 320 Hz: 4x the pilot stage, 1/16 of a 5 kHz excitation", lo=0.0
    )
    noise: float = param(0.0, "m", "rms noise per sample (0: none)", lo=0.0, strict=False)


class Controller(eqx.Module):
    """This actuator's lane of the flight control electronics: ADC/DAC and the position loop (Fig. 3-4, 3-5).

    Units of the gains: error in metres of ram, output in amperes of valve current.
    """

    adc_bits: float = param(16.0, "1", "ADC word length, command and LVDT (16 bit, typical of actuator electronics)", lo=1.0, hi=32.0)
    command_range: float = param(40 * units.DEG, "rad", "command ADC full scale +-40 deg", lo=0.0)
    lvdt_range: float = param(0.06, "m", "LVDT ADC full scale +-60 mm (stroke +-50 mm)", lo=0.0)
    dac_bits: float = param(12.0, "1", "DAC word length (12 bit)", lo=1.0, hi=32.0)
    dac_range: float = param(0.012, "A", "DAC full scale +-12 mA", lo=0.0)
    rate_limit: float = param(40 * units.DEG, "rad/s", "command rate limiter, 40 deg/s (the paper)", lo=0.0)
    angle_limit: float = param(28 * units.DEG, "rad", "28 deg: 2 deg inside the +-30 deg surface stops", lo=0.0)
    horn_radius: float = param(0.1, "m", "nominal horn radius of the angle-to-ram kinematics", lo=0.0)
    # The gains, the integrator clamp, the lug stiffness and the design hinge moment are calibrated
    # together to the paper's Section 4 (every figure of docs/paper_model.md's table; `fcsjax paper` reports them).
    kp: float = param(2.76, "A/m", "proportional gain, 2.76 mA per mm of ram error (calibrated)", lo=0.0, strict=False)
    ki: float = param(14.2, "A/m/s", "integral gain: PI zero at ki/kp = 5.1 rad/s (calibrated)", lo=0.0, strict=False)
    kd: float = param(4.6e-3, "A s/m", "derivative gain: a little lead near the crossover (calibrated)", lo=0.0, strict=False)
    derivative_filter: float = param(3.7e-3, "s", "time constant of the derivative's low-pass (calibrated)", lo=0.0)
    integrator_limit: float = param(
        1.78e-3, "A", "integrator clamp: 18 % of rated, covers null bias and load leakage, bounds the overshoot after "
        "a long rate-limited ramp (calibrated)", lo=0.0)
    current_limit: float = param(0.01, "A", "current saturation at the valve's rated current", lo=0.0)


class Actuator(eqx.Module):
    """All parameters of one actuator and its own hydraulic system."""

    fluid: Fluid = Fluid()
    supply: Supply = Supply()
    inlet_check: CheckValve = CheckValve()
    return_check: CheckValve = eqx.field(default_factory=_return_check, metadata=dict(docs=_RETURN_CHECK_DOCS))
    anticavitation: CheckValve = eqx.field(default_factory=_anticavitation, metadata=dict(docs=_ANTICAVITATION_DOCS))
    lines: Lines = Lines()
    reservoir: Reservoir = Reservoir()
    ehsv: Ehsv = Ehsv()
    mode_valve: ModeValve = ModeValve()
    cylinder: Cylinder = Cylinder()
    attachment: Attachment = Attachment()
    lvdt: Lvdt = Lvdt()
    controller: Controller = Controller()


class Surface(eqx.Module):
    """Control surface rotational dynamics, eq. (15)."""

    inertia: float = param(2.0, "kg m^2", "I: aileron about its hinge line", lo=0.0)
    damping: float = param(50.0, "N m s/rad", "B_str: hinge bearing and structural damping", lo=0.0, strict=False)
    stiffness: float = param(1000.0, "N m/rad", "K_str: torsional restraint of the surface", lo=0.0, strict=False)
    design_hinge_moment: float = param(
        7700.0, "N m", "7.7 kN m, the largest hinge moment the actuation is designed to hold: 75 % of the pair's 10.3 kN m "
        "stall moment (calibrated to the paper's 90 % load cases)", lo=0.0
    )


class Params(eqx.Module):
    """The active-active system: two actuators on one surface."""

    actuator_1: Actuator = Actuator()
    actuator_2: Actuator = Actuator()
    surface: Surface = Surface()


# --------------------------------------------------------------------------------------------------
# Walking the tree
# --------------------------------------------------------------------------------------------------


def _is_module(x) -> bool:
    return isinstance(x, eqx.Module)


def leaves_with_meta(tree, prefix: str = "", docs: dict | None = None):
    """Yield ``(path, value, metadata)`` for every parameter of a tree, depth first.

    A group field's metadata may carry ``docs``, per-parameter rationales of that instance (the
    return check valve is a CheckValve whose cracking pressure is not the class default's 3 psi).
    """
    for f in dataclasses.fields(tree):
        v = getattr(tree, f.name)
        path = f"{prefix}{f.name}"
        if _is_module(v):
            yield from leaves_with_meta(v, path + ".", f.metadata.get("docs"))
        elif docs and f.name in docs:
            yield path, v, {**f.metadata, "doc": docs[f.name]}
        else:
            yield path, v, f.metadata


def field_meta(tree, path: str) -> dict:
    """Metadata (unit, doc, bounds) of the parameter at a dotted ``path``."""
    node, parts, docs = tree, path.split("."), {}
    for k, name in enumerate(parts):
        fields = {f.name: f for f in dataclasses.fields(node)} if _is_module(node) else {}
        if name not in fields:
            where = ".".join(parts[:k]) or "the top level"
            options = ", ".join(sorted(fields)) or "none"
            if k == 0 and "actuator_1" in fields:
                options += " (and 'actuator' for both)"
            raise ParameterError(f"unknown parameter {path!r}: no {name!r} in {where} (has: {options})")
        if k == len(parts) - 1:
            if _is_module(getattr(node, name)):
                raise ParameterError(f"{path!r} is a group, not a parameter")
            meta = dict(fields[name].metadata)
            return {**meta, "doc": docs[name]} if name in docs else meta
        docs = fields[name].metadata.get("docs") or {}
        node = getattr(node, name)
    raise ParameterError(f"empty parameter path {path!r}")


def get(tree, path: str):
    """The value at a dotted path, e.g. ``get(p, "actuator_1.fluid.bulk_modulus")``."""
    field_meta(tree, path)
    node = tree
    for name in path.split("."):
        node = getattr(node, name)
    return node


def replace(tree, path: str, value):
    """A copy of ``tree`` with the value at a dotted ``path`` replaced (differentiable in ``value``)."""
    field_meta(tree, path)
    names = path.split(".")
    return eqx.tree_at(lambda t: _walk(t, names), tree, value, is_leaf=lambda x: x is None)


def _walk(t, names):
    for n in names:
        t = getattr(t, n)
    return t


def as_arrays(tree):
    """The same tree with every leaf a float64 array (so jit treats values as data, not constants)."""
    return jax.tree.map(lambda x: jnp.asarray(x, dtype=jnp.float64), tree)


def stack(trees):
    """Stack a sequence of same-shaped trees along a new leading axis (e.g. the two actuators)."""
    return jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x, dtype=jnp.float64) for x in xs]), *trees)


# --------------------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------------------


def check_value(path: str, value: float, meta: dict) -> None:
    """Raise ParameterError if ``value`` (SI) breaks the physical bounds of the parameter at ``path``."""
    unit = meta.get("unit", "1")
    lo, hi, strict = meta.get("lo"), meta.get("hi"), meta.get("strict", True)
    if not math.isfinite(value):
        raise ParameterError(f"{path} = {value}: must be a finite number")
    if lo is not None and (value <= lo if strict else value < lo):
        rel = ">" if strict else ">="
        raise ParameterError(f"{path} = {value:g} {unit}: unphysical, must be {rel} {lo:g} {unit}")
    if hi is not None and value > hi:
        raise ParameterError(f"{path} = {value:g} {unit}: unphysical, must be <= {hi:g} {unit}")


def validate(params: Params) -> Params:
    """Check every (scalar) parameter against its physical bounds and the cross-field rules."""
    for path, value, meta in leaves_with_meta(params):
        check_value(path, float(value), meta)
    for k in ("actuator_1", "actuator_2", "actuator"):  # the active-active tree, or a rig's one actuator
        a = getattr(params, k, None)
        if not isinstance(a, Actuator):
            continue
        if float(a.mode_valve.switch_high) <= float(a.mode_valve.switch_low):
            raise ParameterError(f"{k}.mode_valve.switch_high must exceed {k}.mode_valve.switch_low")
        if float(a.reservoir.full_pressure) <= float(a.reservoir.precharge):
            raise ParameterError(f"{k}.reservoir.full_pressure must exceed {k}.reservoir.precharge")
        if float(a.supply.return_pressure) >= float(a.supply.pressure):
            raise ParameterError(f"{k}.supply.return_pressure must be below {k}.supply.pressure")
    return params


def valid(params) -> jax.Array:
    """Traceable check (usable under jit/vmap): True where every parameter lies within its bounds and
    the cross-field rules of :func:`validate` hold (a supply above its return, say)."""
    ok = jnp.array(True)
    for _, value, meta in leaves_with_meta(params):
        lo, hi, strict = meta.get("lo"), meta.get("hi"), meta.get("strict", True)
        v = jnp.asarray(value)
        ok = ok & jnp.all(jnp.isfinite(v))
        if lo is not None:
            ok = ok & jnp.all(v > lo if strict else v >= lo)
        if hi is not None:
            ok = ok & jnp.all(v <= hi)
    for k in ("actuator_1", "actuator_2", "actuator"):
        a = getattr(params, k, None)
        if isinstance(a, Actuator):
            ok = ok & jnp.all(a.mode_valve.switch_high > a.mode_valve.switch_low)
            ok = ok & jnp.all(a.reservoir.full_pressure > a.reservoir.precharge)
            ok = ok & jnp.all(a.supply.return_pressure < a.supply.pressure)
    return ok
