"""Assembly of the blocks into vector fields: the active-active surface and the single-actuator rig.

A *system* says what it is: its state layout, reference scales, an initial guess, its rates and its
outputs. How it is integrated is the driver's business (:mod:`fcsjax.solve.simulate`). Both systems share
:func:`actuator_rates`, one actuator with its own hydraulic system, in signal order of the paper's
Fig. 3-6: supply -> inlet check valve -> EHSV -> mode select valve -> chambers -> piston -> lug.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from fcsjax.physics.components import check_valves, cylinder, ehsv, fluid, line, mode_valve, reservoir, supply, surface
from fcsjax.physics.params import Actuator, Params, param, stack
from fcsjax.physics.signals import Constant, Failures, Signal
from fcsjax.physics.smooth import orifice_flow, ramp, series_area

# --------------------------------------------------------------------------------------------------
# One actuator
# --------------------------------------------------------------------------------------------------


class ActuatorState(eqx.Module):
    """State of one actuator (SI). Pressures are gauge."""

    supply_line: jax.Array  # (3, M + 1): the pressure line's modal states (components/line.py)
    return_line: jax.Array  # (3, M + 1): the return line's
    p_inlet: jax.Array  # Pa, line between inlet check valve and EHSV P port
    p_return: jax.Array  # Pa, line between EHSV T port and return check valve
    v_reservoir: jax.Array  # m^3, fluid stored in the compensator
    p_a: jax.Array  # Pa, chamber A (extends the piston, + x)
    p_b: jax.Array  # Pa, chamber B
    x_p: jax.Array  # m, piston position from mid stroke
    v_p: jax.Array  # m/s
    theta: jax.Array  # rad, EHSV armature/flapper angle
    omega: jax.Array  # rad/s
    x_v: jax.Array  # m, spool position (+ opens P->A)
    v_v: jax.Array  # m/s
    p_pilot: jax.Array  # Pa, pilot-stage load pressure across the spool ends, P_Lp
    mode: jax.Array  # 1, mode select valve spool: 1 active, 0 damped/bypass
    # Pa, pump outlet and accumulator: only in a system built with ``accumulator=True``, else None
    p_outlet: jax.Array | None = None
    # m^3, (2,): the vapour cavities at the pressure and the return line's ports, only in a system built
    # with ``line_cavity="volume"``, else None (components/line.py, cavity_volume_flow)
    cavity: jax.Array | None = None


class Drive(eqx.Module):
    """What drives one actuator at one instant: its command and its failure state."""

    current: jax.Array  # A, valve current
    stagnation: jax.Array  # Pa, pump stagnation pressure (falls to return pressure on a hydraulic loss)
    solenoid: jax.Array  # 1, solenoid operated valve energised (0..1)
    jam: jax.Array  # 1, spool jammed (0..1)


def drive(a: Actuator, failures: Failures, k: int, t, current, accumulator: bool = False) -> Drive:
    """Drive of actuator ``k`` (0 or 1) at time ``t`` with commanded ``current`` (A), failures applied.
    A hydraulic loss ramps the pump's pressure out over ``supply.loss_time``; with ``accumulator``
    (the supply with spin-down) it decays over ``supply.spin_down_time``."""
    t_loss = jnp.asarray(failures.hydraulic_loss)[k]
    hyd = supply.spin_down(a.supply, t, t_loss) if accumulator else ramp(t, t_loss, a.supply.loss_time)
    elec = ramp(t, jnp.asarray(failures.electrical_loss)[k], failures.transition)
    jam = ramp(t, jnp.asarray(failures.spool_jam)[k], failures.transition)
    p0 = a.supply.pressure - (a.supply.pressure - a.supply.return_pressure) * hyd
    return Drive(current=current * (1.0 - elec), stagnation=p0, solenoid=1.0 - elec, jam=jam)


def _check_line_options(friction, modulus, cavity="flow"):
    if friction not in line.FRICTIONS:
        raise ValueError(f"line_friction must be one of {line.FRICTIONS}, not {friction!r}")
    if modulus not in line.MODULI:
        raise ValueError(f"line_modulus must be one of {line.MODULI}, not {modulus!r}")
    if cavity not in line.CAVITIES:
        raise ValueError(f"line_cavity must be one of {line.CAVITIES}, not {cavity!r}")


def line_coefficients(a: Actuator, n_modes: int = line.N_MODES) -> tuple[dict, dict]:
    """The modal coefficients of actuator ``a``'s pressure and return lines (functions of its
    parameters only: a solve computes them once, :meth:`ActiveActive.prepare`)."""
    return (supply.pressure_line(a.supply, a.fluid, n_modes=n_modes),
            supply.return_line(a.supply, a.fluid, n_modes=n_modes))


def actuator_rates(a: Actuator, s: ActuatorState, d: Drive, x_att, v_att, lines=None, line_friction: str = "laminar",
                   line_modulus: str = "nominal"):
    """Time derivative of one actuator's state, and its named flows and forces (all SI).

    ``x_att``, ``v_att``: position and velocity of the structure the rod end's lug is attached to;
    ``lines``: :func:`line_coefficients` of ``a``, computed here where not given; ``line_friction``
    (static): the lines' steady friction, "laminar" or "blended" across regimes (components/line.py);
    ``line_modulus`` (static): the lines' oil modulus at their "nominal" pressures or their "local" ones.
    The ports' vapour cavities are flow sources only (``line.cavity_flow``) where ``s.cavity`` is None,
    else cavities whose volumes ``s.cavity`` (pressure line, return line) are states
    (``line.cavity_volume_flow``).
    """
    turbulent, local = line_friction == "blended", line_modulus == "local"
    fl = a.fluid
    rho, dpt = fl.density, fl.laminar_transition

    # Hydraulic system (eq. 1-4): the pump's constant stagnation pressure less the dynamic head at the
    # line's pump end, the pressure line to the actuator's port, and the inlet check valve (eq. 5).
    # With the accumulator supply the line starts from the pump's outlet node instead, which the pump
    # fills through its droop and outlet check valve and the line draws (components/supply.py).
    ks, kr = line_coefficients(a, s.supply_line.shape[-1] - 1) if lines is None else lines
    q_line = line.source_flow(ks, s.supply_line)
    if s.p_outlet is None:
        p_pump = supply.pump_pressure(a.supply, fl, q_line, d.stagnation)
        dp_outlet = None
    else:
        p_pump = supply.pump_pressure(a.supply, fl, q_line, s.p_outlet)
        q_pump = supply.pump_delivery(a.supply, fl, d.stagnation, s.p_outlet)
        dp_outlet = supply.outlet_rate(a.supply, fl, s.p_outlet, q_pump, q_line)
    p_port = line.port_pressure(ks, s.supply_line, p_pump)
    q_supply = check_valves.flow(a.inlet_check, fl, p_port, s.p_inlet)
    p_vapour = fluid.vapour_pressure(fl)
    p_return_port = line.port_pressure(kr, s.return_line, a.supply.return_pressure)
    if s.cavity is None:
        q_cavity = (line.cavity_flow(ks, p_port, p_vapour), line.cavity_flow(kr, p_return_port, p_vapour))
        d_cavity = None
    else:
        q_cavity = (line.cavity_volume_flow(ks, p_port, p_vapour, s.cavity[0]),
                    line.cavity_volume_flow(kr, p_return_port, p_vapour, s.cavity[1]))
        d_cavity = jnp.stack(q_cavity)
    beta_line = supply.line_modulus(fl, ks, s.supply_line, p_pump) if local else None
    d_supply_line = line.rates(ks, s.supply_line, p_pump, q_supply - q_cavity[0], turbulent, beta_line)

    # Mode select valve: in series with the EHSV's control ports, or interconnecting the chambers.
    m_target = mode_valve.target(a.mode_valve, d.solenoid, s.p_inlet, s.p_return)
    a_port, a_inter = mode_valve.areas(a.mode_valve, s.mode)

    # EHSV second stage: four metering paths, each in series with its mode-valve port, plus P->T.
    e = a.ehsv
    a_pa, a_at, a_pb, a_bt = ehsv.metering_areas(e, s.x_v)
    q_pa = orifice_flow(e.cd, series_area(a_pa, a_port), s.p_inlet - s.p_a, rho, dpt)
    q_at = orifice_flow(e.cd, series_area(a_at, a_port), s.p_a - s.p_return, rho, dpt)
    q_pb = orifice_flow(e.cd, series_area(a_pb, a_port), s.p_inlet - s.p_b, rho, dpt)
    q_bt = orifice_flow(e.cd, series_area(a_bt, a_port), s.p_b - s.p_return, rho, dpt)
    q_pt = ehsv.pilot_leak_flow(e, fl, s.p_inlet, s.p_return)
    q_inter = orifice_flow(e.cd, a_inter, s.p_a - s.p_b, rho, dpt)

    # EHSV first stage and pilot stage (eq. 7-9).
    dtheta, domega = ehsv.first_stage_rates(e, s.theta, s.omega, s.x_v, d.current)
    dx_v, dv_v, dp_pilot = ehsv.pilot_rates(e, fl, s.theta, s.x_v, s.v_v, s.p_pilot, s.p_inlet - s.p_return, d.jam)

    # Return side: check valve to the system's return, anti-cavitation valves, compensator.
    q_return = check_valves.flow(a.return_check, fl, s.p_return, p_return_port)
    beta_return = supply.line_modulus(fl, kr, s.return_line, a.supply.return_pressure) if local else None
    d_return_line = line.rates(kr, s.return_line, a.supply.return_pressure,
                               -q_return - q_cavity[1], turbulent, beta_return)
    q_ac_a = check_valves.flow(a.anticavitation, fl, s.p_return, s.p_a)
    q_ac_b = check_valves.flow(a.anticavitation, fl, s.p_return, s.p_b)
    q_res = reservoir.flow(a.reservoir, s.p_return, s.v_reservoir)

    # Chambers (eq. 10-13).
    c = a.cylinder
    v_a, v_b = cylinder.volumes(c, s.x_p)
    q_ip = cylinder.internal_leak(c, fl, s.p_a, s.p_b)
    q_ep_a = cylinder.external_leak(c, fl, s.p_a)
    q_ep_b = cylinder.external_leak(c, fl, s.p_b)
    area = c.piston_area
    net_a = q_pa - q_at - q_ip - q_ep_a + q_ac_a - q_inter - area * s.v_p
    net_b = q_pb - q_bt + q_ip - q_ep_b + q_ac_b + q_inter + area * s.v_p
    dp_a = fluid.bulk_modulus(fl, s.p_a) / v_a * net_a
    dp_b = fluid.bulk_modulus(fl, s.p_b) / v_b * net_b

    # Line volumes (eq. 6).
    dp_inlet = fluid.bulk_modulus(fl, s.p_inlet) / a.lines.inlet_volume * (q_supply - q_pa - q_pb - q_pt)
    dp_return = (
        fluid.bulk_modulus(fl, s.p_return) / a.lines.return_volume
        * (q_at + q_bt + q_pt - q_return - q_ac_a - q_ac_b - q_res)
    )

    # Piston (eq. 14) and lug.
    f_lug = surface.lug_force(a.attachment, s.x_p, s.v_p, x_att, v_att)
    dv_p = cylinder.piston_force(c, s.p_a, s.p_b, s.x_p, s.v_p, f_lug) / c.piston_mass

    rates = ActuatorState(
        supply_line=d_supply_line, return_line=d_return_line, p_inlet=dp_inlet, p_return=dp_return,
        v_reservoir=q_res, p_a=dp_a, p_b=dp_b,
        x_p=s.v_p, v_p=dv_p, theta=dtheta, omega=domega, x_v=dx_v, v_v=dv_v, p_pilot=dp_pilot,
        mode=mode_valve.rate(a.mode_valve, s.mode, m_target), p_outlet=dp_outlet, cavity=d_cavity,
    )
    aux = dict(force=f_lug, p_supply=p_port, q_supply=q_supply, q_return=q_return, q_external=q_ep_a + q_ep_b,
               q_internal=q_ip, q_anticavitation=q_ac_a + q_ac_b, q_interconnect=q_inter)
    return rates, aux


def actuator_scales(a: Actuator, n_modes: int = line.N_MODES, lines=None, accumulator: bool = False,
                    cavity: bool = False) -> ActuatorState:
    """Reference magnitude of each state, so that the solver sees an O(1) state (``lines``: as
    :func:`actuator_rates`'; ``accumulator``: with the outlet node's state; ``cavity``: with the
    ports' cavity volumes, each scaled by ``line.cavity_scale``)."""
    ks, kr = line_coefficients(a, n_modes) if lines is None else lines
    e = a.ehsv
    rb = e.flapper_length + e.feedback_length
    theta_ref = e.torque_constant * e.rated_current / (e.feedback_spring * rb**2)
    w_arm = jnp.sqrt(e.feedback_spring * rb**2 / e.armature_inertia)
    p = a.supply.pressure
    one = jnp.ones_like(p)
    flow = 0.1 * a.cylinder.piston_area  # m^3/s: the ram at 0.1 m/s
    return jax.lax.stop_gradient(ActuatorState(
        supply_line=line.scales(ks, p, flow), return_line=line.scales(kr, p, flow),
        p_inlet=p, p_return=p, v_reservoir=a.reservoir.capacity, p_a=p, p_b=p,
        x_p=a.cylinder.half_stroke, v_p=2.0 * a.cylinder.half_stroke * one, theta=theta_ref, omega=theta_ref * w_arm,
        x_v=e.spool_stroke, v_v=250.0 * e.spool_stroke, p_pilot=0.1 * p, mode=one,
        p_outlet=p if accumulator else None,
        cavity=jnp.stack([line.cavity_scale(ks), line.cavity_scale(kr)]) if cavity else None,
    ))


def actuator_guess(a: Actuator, d: Drive, x_att, n_modes: int = line.N_MODES, lines=None,
                   accumulator: bool = False, cavity: bool = False) -> ActuatorState:
    """A state near the powered equilibrium at null: the starting point of the equilibrium solve
    (``lines``: as :func:`actuator_rates`'; ``accumulator``: with the outlet node's state; ``cavity``:
    with the ports' cavity volumes, none)."""
    ks, kr = line_coefficients(a, n_modes) if lines is None else lines
    p_s = d.stagnation
    ic, rc = a.inlet_check, a.return_check
    # Start both check valves part open: where they are shut their flow has no slope and Newton stalls.
    p_in = p_s - ic.cracking - 0.3 * ic.full_open
    p_r = jnp.minimum(a.supply.return_pressure + rc.cracking + 0.3 * rc.full_open, p_s)
    r = a.reservoir
    frac = jnp.clip((p_r - r.precharge) / (r.full_pressure - r.precharge), 0.05, 1.0)
    p_mid = 0.5 * (p_in + p_r)
    x_v = jnp.clip(ehsv.static_gain(a.ehsv) * (d.current + a.ehsv.null_bias), -a.ehsv.spool_stroke, a.ehsv.spool_stroke)
    zero = jnp.zeros_like(p_s)
    return ActuatorState(
        supply_line=line.steady_state(ks, p_s), return_line=line.steady_state(kr, a.supply.return_pressure),
        p_inlet=p_in, p_return=p_r, v_reservoir=frac * r.capacity, p_a=p_mid, p_b=p_mid,
        x_p=x_att + zero, v_p=zero, theta=zero, omega=zero, x_v=x_v, v_v=zero, p_pilot=zero,
        mode=mode_valve.target(a.mode_valve, d.solenoid, p_s, p_r),
        p_outlet=p_s + zero if accumulator else None,
        cavity=jnp.stack([zero, zero]) if cavity else None,
    )


# --------------------------------------------------------------------------------------------------
# The active-active surface
# --------------------------------------------------------------------------------------------------


class SurfaceState(eqx.Module):
    theta: jax.Array  # rad, surface angle
    omega: jax.Array  # rad/s


class State(eqx.Module):
    """State of the active-active system: ``actuators`` leaves have a leading axis of 2."""

    actuators: ActuatorState
    surface: SurfaceState


class PlantInputs(eqx.Module):
    """Open-loop inputs of the active-active plant: valve currents (A), hinge moment (N m), failures."""

    current: tuple = (Constant(0.0), Constant(0.0))
    hinge_moment: Signal = Constant(0.0)
    failures: Failures = Failures()

    def jump_times(self):
        return jnp.concatenate([self.current[0].jump_times(), self.current[1].jump_times(),
                                self.hinge_moment.jump_times(), self.failures.jump_times()])


class ActiveActive(eqx.Module):
    """Two actuators, each with its own hydraulic system, driving one surface in parallel.

    ``line_modes``: quarter-wave modes of each pressure and return line (plus a tail mode; 3 states
    each), :data:`fcsjax.physics.components.line.N_MODES` by default. ``accumulator``: each hydraulic
    system's pump spins down after a loss and feeds its line through a gas-charged accumulator
    (components/supply.py; one more state per actuator), instead of the paper's fixed-pressure pump.
    ``line_friction``: the lines' steady friction, "laminar" (the paper's) or "blended" across laminar,
    transitional and turbulent flow (components/line.py). ``line_modulus``: each line's oil modulus
    taken at its "nominal" pressure (the pump's, the return's: the paper's) or at its "local" mean
    pressure, entrained air included. ``line_cavity``: the vapour cavity at each line's port a
    "flow" source only, whose flow is never given back (the paper's), or a "volume" state, which the
    line refills and whose collapse is a water hammer (two more states per actuator). All structural, so
    that the default's Jacobian keeps its sparsity pattern.
    """

    line_modes: int = eqx.field(static=True, default=line.N_MODES)
    # The lines' coefficients for the parameters of one solve (:meth:`prepare`); None: computed at
    # every evaluation of the field.
    lines: tuple | None = None
    accumulator: bool = eqx.field(static=True, default=False)
    line_friction: str = eqx.field(static=True, default="laminar")
    line_modulus: str = eqx.field(static=True, default="nominal")
    line_cavity: str = eqx.field(static=True, default="flow")

    def __check_init__(self):
        _check_line_options(self.line_friction, self.line_modulus, self.line_cavity)

    def prepare(self, params: Params) -> ActiveActive:
        """This system with its lines' coefficients computed for ``params``: they depend on the
        parameters only, so a solve computes them (and their derivatives) once instead of at every
        evaluation of the field, and compiles them once."""
        acts = stack([params.actuator_1, params.actuator_2])
        return ActiveActive(self.line_modes, jax.vmap(lambda a: line_coefficients(a, self.line_modes))(acts),
                            self.accumulator, self.line_friction, self.line_modulus, self.line_cavity)

    def drives(self, t, params: Params, inputs: PlantInputs) -> Drive:
        ds = [drive(a, inputs.failures, k, t, inputs.current[k](t), self.accumulator)
              for k, a in enumerate((params.actuator_1, params.actuator_2))]
        return stack(ds)

    def _parts(self, t, y: State, params: Params, inputs: PlantInputs):
        acts = stack([params.actuator_1, params.actuator_2])
        x_att, v_att = jax.vmap(surface.attachment_motion, (0, None, None))(acts.attachment, y.surface.theta, y.surface.omega)
        rates, aux = jax.vmap(lambda *u: actuator_rates(*u, line_friction=self.line_friction,
                                                  line_modulus=self.line_modulus))(
            acts, y.actuators, self.drives(t, params, inputs), x_att, v_att, self.lines)
        arm = jax.vmap(surface.effective_arm, (0, None))(acts.attachment, y.surface.theta)
        torque = jnp.sum(aux["force"] * arm)
        hm = inputs.hinge_moment(t)
        domega = surface.acceleration(params.surface, torque, y.surface.theta, y.surface.omega, hm)
        return State(rates, SurfaceState(y.surface.omega, domega)), aux, x_att, hm

    def rates(self, t, y: State, params: Params, inputs: PlantInputs) -> State:
        return self._parts(t, y, params, inputs)[0]

    def scales(self, params: Params) -> State:
        acts = stack([params.actuator_1, params.actuator_2])
        cavity = self.line_cavity == "volume"
        scales = jax.vmap(lambda a, k: actuator_scales(a, self.line_modes, k, self.accumulator, cavity))(acts, self.lines)
        return State(scales, SurfaceState(jnp.asarray(0.5), jnp.asarray(1.0)))

    def guess(self, t, params: Params, inputs: PlantInputs) -> State:
        acts = stack([params.actuator_1, params.actuator_2])
        x_att, _ = jax.vmap(surface.attachment_motion, (0, None, None))(acts.attachment, 0.0, 0.0)
        d = self.drives(t, params, inputs)
        cavity = self.line_cavity == "volume"
        a = jax.vmap(lambda a, d, x, k: actuator_guess(a, d, x, self.line_modes, k, self.accumulator, cavity))(
            acts, d, x_att, self.lines)
        return State(a, SurfaceState(jnp.asarray(0.0), jnp.asarray(0.0)))

    def outputs(self, t, y: State, params: Params, inputs: PlantInputs) -> dict:
        _, aux, x_att, hm = self._parts(t, y, params, inputs)
        s = y.actuators
        d = self.drives(t, params, inputs)
        out = {"theta_s": y.surface.theta, "omega_s": y.surface.omega, "hinge_moment": hm,
               "force_fight": 0.5 * (aux["force"][0] - aux["force"][1])}
        per = dict(current=d.current, xp=s.x_p, vp=s.v_p, xv=s.x_v, p_a=s.p_a, p_b=s.p_b, p_supply=aux["p_supply"],
                   p_inlet=s.p_inlet, p_return=s.p_return, q_supply=aux["q_supply"], q_return=aux["q_return"],
                   force=aux["force"], mode=s.mode)
        if s.cavity is not None:  # m^3, the ports' vapour cavities (line_cavity="volume")
            per.update(cavity_supply=s.cavity[:, 0], cavity_return=s.cavity[:, 1])
        for name, v in per.items():
            out[f"{name}_1"], out[f"{name}_2"] = v[0], v[1]
        return out

    def jump_times(self, inputs: PlantInputs):
        return inputs.jump_times()


# --------------------------------------------------------------------------------------------------
# Single actuator on a test rig (mass / spring / damper load)
# --------------------------------------------------------------------------------------------------


class Load(eqx.Module):
    """Test-rig load: a mass on a spring and damper, driven through the actuator's lug."""

    mass: float = param(50.0, "kg", "rig inertia referred to the rod", lo=0.0)
    damping: float = param(1000.0, "N s/m", "rig damping", lo=0.0, strict=False)
    stiffness: float = param(0.0, "N/m", "rig spring (0: pure inertia)", lo=0.0, strict=False)


class RigParams(eqx.Module):
    actuator: Actuator = Actuator()
    load: Load = Load()


class RigState(eqx.Module):
    actuator: ActuatorState
    x_load: jax.Array  # m
    v_load: jax.Array  # m/s


class RigInputs(eqx.Module):
    """Valve current (A), external force on the load (N, + pushes towards + x), failures (index 0)."""

    current: Signal = Constant(0.0)
    force: Signal = Constant(0.0)
    failures: Failures = Failures()

    def jump_times(self):
        return jnp.concatenate([self.current.jump_times(), self.force.jump_times(), self.failures.jump_times()])


class Rig(eqx.Module):
    """One actuator with its hydraulic system driving a mass/spring load on a test rig (``line_modes``,
    ``accumulator``, ``line_friction``, ``line_modulus`` and ``line_cavity`` as :class:`ActiveActive`'s)."""

    line_modes: int = eqx.field(static=True, default=line.N_MODES)
    lines: tuple | None = None  # as ActiveActive's
    accumulator: bool = eqx.field(static=True, default=False)
    line_friction: str = eqx.field(static=True, default="laminar")
    line_modulus: str = eqx.field(static=True, default="nominal")
    line_cavity: str = eqx.field(static=True, default="flow")

    def __check_init__(self):
        _check_line_options(self.line_friction, self.line_modulus, self.line_cavity)

    def prepare(self, params: RigParams) -> Rig:
        """As :meth:`ActiveActive.prepare`."""
        return Rig(self.line_modes, line_coefficients(params.actuator, self.line_modes), self.accumulator,
                   self.line_friction, self.line_modulus, self.line_cavity)

    def _parts(self, t, y: RigState, params: RigParams, inputs: RigInputs):
        a = params.actuator
        d = drive(a, inputs.failures, 0, t, inputs.current(t), self.accumulator)
        rates, aux = actuator_rates(a, y.actuator, d, y.x_load, y.v_load, self.lines, self.line_friction,
                                    self.line_modulus)
        L = params.load
        f_ext = inputs.force(t)
        acc = (aux["force"] + f_ext - L.damping * y.v_load - L.stiffness * y.x_load) / L.mass
        return RigState(rates, y.v_load, acc), aux, d, f_ext

    def rates(self, t, y: RigState, params: RigParams, inputs: RigInputs) -> RigState:
        return self._parts(t, y, params, inputs)[0]

    def scales(self, params: RigParams) -> RigState:
        a = actuator_scales(params.actuator, self.line_modes, self.lines, self.accumulator, self.line_cavity == "volume")
        return RigState(a, a.x_p, a.v_p)

    def guess(self, t, params: RigParams, inputs: RigInputs) -> RigState:
        d = drive(params.actuator, inputs.failures, 0, t, inputs.current(t), self.accumulator)
        guess = actuator_guess(params.actuator, d, jnp.asarray(0.0), self.line_modes, self.lines, self.accumulator,
                               self.line_cavity == "volume")
        return RigState(guess, jnp.asarray(0.0), jnp.asarray(0.0))

    def outputs(self, t, y: RigState, params: RigParams, inputs: RigInputs) -> dict:
        _, aux, d, f_ext = self._parts(t, y, params, inputs)
        s = y.actuator
        out = dict(current_1=d.current, xp_1=s.x_p, vp_1=s.v_p, xv_1=s.x_v, p_a_1=s.p_a, p_b_1=s.p_b,
                   p_supply_1=aux["p_supply"], p_inlet_1=s.p_inlet, p_return_1=s.p_return, q_supply_1=aux["q_supply"],
                   q_return_1=aux["q_return"], force_1=aux["force"], mode_1=s.mode, x_load=y.x_load,
                   external_force=f_ext)
        if s.cavity is not None:  # m^3, the ports' vapour cavities (line_cavity="volume")
            out.update(cavity_supply_1=s.cavity[0], cavity_return_1=s.cavity[1])
        return out

    def jump_times(self, inputs: RigInputs):
        return inputs.jump_times()
