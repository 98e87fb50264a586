"""The closed active-active system: both position loops sampled, the plant integrated between samples.

Each sample period T the two lanes of :mod:`fcsjax.physics.fcc` read the command and their LVDT, and put out
a valve current that is held (zero-order hold) while the stiff solver integrates the continuous plant
over [t_k, t_k + T]: one stepping loop over the whole run (:meth:`ClosedLoop.run`) drives the diffrax
solver and step-size controller, with every step ending on the next sample instant. The sampled-data behaviour (the
hold's half-period lag, the sample delay, quantisation) is therefore in the simulation itself, not
an approximation of it. The LVDT demodulators are continuous states of the plant.

Both lanes run on one clock (synchronous frames): real lanes are asynchronous, which only shifts
their relative phase by a fraction of a period.

``simulate_closed_loop(params, inputs, duration)`` starts from the closed-loop trim (plant at rest,
ram at the commanded position, integrators holding the current that keeps it there) and returns a
:class:`fcsjax.solve.simulate.Trajectory` at the sample instants. It compiles once per loop structure,
solver configuration, input structure and number of samples, and composes with vmap and with
forward-mode derivatives (``jax.jvp``, ``jax.jacfwd``: what the fits use); reverse mode (``jax.grad``)
through the stepping loop is not supported (:meth:`ClosedLoop.run`).
"""

from __future__ import annotations

import dataclasses

import diffrax
import equinox as eqx
import equinox.internal  # noqa: F401  (eqx.internal.while_loop)
import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

from fcsjax.files.cache import jit
from fcsjax.physics import fcc
from fcsjax.physics.params import Params, as_arrays, stack
from fcsjax.physics.signals import Constant, Failures, Signal
from fcsjax.physics.system import ActiveActive, PlantInputs, Rig, RigInputs, State
from fcsjax.solve import newton
from fcsjax.solve.simulate import SolverConfig, Trajectory, scaled_field, step_controller


class ClosedLoopInputs(eqx.Module):
    """Inputs of the closed loop: surface command (rad), hinge moment (N m, + opposes + theta), failures.

    ``seed`` seeds the LVDT noise (used only where ``lvdt.noise`` > 0).
    """

    theta_cmd: Signal = Constant(0.0)
    hinge_moment: Signal = Constant(0.0)
    failures: Failures = Failures()
    seed: float = 0.0


class HeldState(eqx.Module):
    """Continuous state between samples: the plant and the two LVDT demodulator outputs (m)."""

    plant: State
    lvdt: jax.Array


def held_inputs(inputs: ClosedLoopInputs, currents) -> PlantInputs:
    """The plant's inputs over one period with the lanes' ``currents`` (A, shape (2,)) held."""
    return PlantInputs(current=(Constant(currents[0]), Constant(currents[1])), hinge_moment=inputs.hinge_moment,
                       failures=inputs.failures)


def _actuators(params: Params):
    return stack([params.actuator_1, params.actuator_2])


class RigClosedLoopInputs(eqx.Module):
    """Inputs of one actuator's closed loop on the test rig: the lane's command (rad, the surface angle
    it stands for: the lane turns it into a ram position with its horn radius), the external force on
    the rig load (N), failures (index 0) and the LVDT noise seed."""

    theta_cmd: Signal = Constant(0.0)
    force: Signal = Constant(0.0)
    failures: Failures = Failures()
    seed: float = 0.0


def _rig_held_inputs(inputs: RigClosedLoopInputs, currents) -> RigInputs:
    return RigInputs(current=Constant(currents[0]), force=inputs.force, failures=inputs.failures)


def _lane_actuators(plant, params):
    """The actuators the lanes close their loops on, stacked (a leading axis of 2, or 1 on the rig)."""
    return stack([params.actuator]) if isinstance(plant, Rig) else _actuators(params)


def _ram_positions(plant, y):
    return jnp.atleast_1d(y.actuator.x_p) if isinstance(plant, Rig) else y.actuators.x_p


class HeldPlant(eqx.Module):
    """The plant with its LVDTs, driven by held currents: what is integrated between two samples (the
    active-active surface, or one actuator on the test rig)."""

    plant: ActiveActive | Rig = ActiveActive()

    def prepare(self, params) -> HeldPlant:
        """The plant's :meth:`fcsjax.ActiveActive.prepare`."""
        return HeldPlant(self.plant.prepare(params))

    def rates(self, t, y: HeldState, params, inputs) -> HeldState:
        lv = _lane_actuators(self.plant, params).lvdt
        sensed = (1.0 + lv.gain_error) * _ram_positions(self.plant, y.plant) + lv.offset
        return HeldState(self.plant.rates(t, y.plant, params, inputs), (sensed - y.lvdt) / lv.time_constant)

    def scales(self, params) -> HeldState:
        return HeldState(self.plant.scales(params), _lane_actuators(self.plant, params).cylinder.half_stroke)

    def outputs(self, t, y: HeldState, params, inputs) -> dict:
        return self.plant.outputs(t, y.plant, params, inputs)

    def jump_times(self, inputs):
        return inputs.jump_times()


class ClosedLoop(eqx.Module):
    """The closed active-active system. ``sample_rate`` (Hz) is the lanes' frame rate.

    1 kHz: actuator control electronics close the ram loop at 1 to 2 kHz; 1 kHz is 10x the 100 Hz of
    the force-fight analysis and 12x the pilot stage's 79.8 Hz, and the hold's half-period delay
    (0.5 ms) costs 360 f T / 2: 0.65 deg at the loop's 3.6 Hz gain crossover, 9 deg at its 50 Hz
    phase crossover.
    ``max_steps_per_sample`` bounds the solver's steps within one period; ``None`` (the default) takes
    the :class:`SolverConfig`'s (``[solver] max_steps_per_sample`` in a file, 256 by default).
    ``fsal``: whether a Rosenbrock step takes the field at its start from the step before (first same
    as last; :class:`fcsjax.solve.rosenbrock.Rodas3`'s ``fsal``). Off by default: here most steps
    start a sample period, after the current's jump, and on, the main scenario ran 0.41, 0.45 and
    0.77 s against 0.36-0.38 s (2026-12-22, interleaved, min of 5). tests/test_closed_loop.py turns
    it on to check the loop's jump bookkeeping.
    """

    sample_rate: float = eqx.field(static=True, default=1000.0)
    max_steps_per_sample: int | None = eqx.field(static=True, default=None)
    fsal: bool = eqx.field(static=True, default=False)
    held: HeldPlant = HeldPlant()

    @property
    def period(self) -> float:
        return 1.0 / self.sample_rate

    def lanes(self, params: Params) -> fcc.Controller:
        return _lane_actuators(self.held.plant, params).controller

    @property
    def n_lanes(self) -> int:
        return 1 if isinstance(self.held.plant, Rig) else 2

    def held_inputs(self, inputs, currents):
        """The plant's inputs over one period with the lanes' ``currents`` held."""
        if isinstance(self.held.plant, Rig):
            return _rig_held_inputs(inputs, currents)
        return held_inputs(inputs, currents)

    def trim(self, params: Params, inputs: ClosedLoopInputs, t0=0.0):
        """Closed-loop steady state at ``t0``: ``(HeldState, LaneState (stacked), ok)``.

        Unknowns: the scaled plant state and the two held currents; equations: the plant at rest and,
        for a lane with integral action, zero error (else the current equal to Kp times the error).
        """
        lanes = self.lanes(params)
        held = self.held.prepare(params)
        scale = held.scales(params)
        theta_cmd = inputs.theta_cmd(t0)
        x_cmd = jax.vmap(lambda c: fcc.reference_to_ram(c, jnp.clip(theta_cmd, -c.angle_limit, c.angle_limit)))(lanes)
        acts = _lane_actuators(held.plant, params)
        rated = acts.ehsv.rated_current
        n = self.n_lanes

        plant_in = self.held_inputs(inputs, jnp.zeros(n))
        guess_plant = held.plant.guess(t0, params, plant_in)
        lv = acts.lvdt
        guess = HeldState(guess_plant, (1.0 + lv.gain_error) * _ram_positions(held.plant, guess_plant) + lv.offset)
        z0, unravel = ravel_pytree(jax.tree.map(jnp.divide, guess, scale))
        field = scaled_field(held)

        def residual(w):
            z, u = w[:-n], w[-n:] * rated
            y = unravel(z)
            dz = ravel_pytree(field(t0, y, (params, self.held_inputs(inputs, u), scale)))[0]
            error = x_cmd - y.lvdt * scale.lvdt
            closing = jnp.where(lanes.ki > 0, error / scale.lvdt, (u - lanes.kp * error) / rated)
            return jnp.concatenate([dz, closing])

        w0 = jnp.concatenate([z0, jnp.zeros(n)])
        w, ok = newton.root(residual, w0, rtol=1e-9, atol=1e-9, max_steps=60)
        w = jnp.where(ok, w, w0)
        y = jax.tree.map(jnp.multiply, unravel(w[:-n]), scale)
        u = w[-n:] * rated
        error = x_cmd - y.lvdt
        # A lane whose integrator would have to hold more than its clamp has no steady state.
        ok = ok & jnp.all(jnp.abs(u - lanes.kp * error) <= lanes.integrator_limit * (1 + 1e-9))
        lane = jax.vmap(fcc.lane_trim, (0, None, 0, 0))(lanes, theta_cmd, u, error)
        return y, lane, ok

    def noise(self, params: Params, inputs: ClosedLoopInputs, n: int):
        """LVDT noise (m) per sample and lane, shape (n, lanes)."""
        key = jax.random.PRNGKey(jnp.asarray(inputs.seed).astype(jnp.uint32))
        return jax.random.normal(key, (n, self.n_lanes)) * _lane_actuators(self.held.plant, params).lvdt.noise

    def run(self, params: Params, inputs: ClosedLoopInputs, n: int, config: SolverConfig, start=None, t0=0.0):
        """Run ``n`` samples from ``t0``. Returns ``(ts, states, outputs, result, num_steps, trim_ok)``.

        One stepping loop for the whole run (not one ``diffeqsolve`` per period): the diffrax solver's
        ``step`` and the PID controller's ``adapt_step_size`` are driven directly, every step is
        clipped to the next sample instant and the next input discontinuity, and at a sample instant
        the lanes update and the new currents are held. The step size carries over from one period to
        the next, so that a busy period does not start again from a full period and step down through
        rejected steps; and under vmap each sample of a batch steps on its own, so that the batch
        costs the most steps any of its samples needs over the run, not the sum over periods of the
        most any needs in that period. ``max_steps_per_sample`` bounds the steps (rejected ones
        included) within one period; past it the run stops with ``max_steps_reached``, and the samples
        it did not reach are NaN.

        Differentiable in forward mode (``jax.jvp``, ``jax.jacfwd``, as the fits use it); reverse mode
        (``jax.grad``) through the stepping loop is not supported, whatever ``config.adjoint`` says.
        """
        T = self.period
        held = self.held.prepare(params)
        cap = config.max_steps_per_sample if self.max_steps_per_sample is None else self.max_steps_per_sample
        lanes = self.lanes(params)
        n_lanes = self.n_lanes
        if start is None:
            y0, lane0, trim_ok = self.trim(params, inputs, t0)
        else:
            (y0, lane0), trim_ok = start, jnp.asarray(True)
        noise = self.noise(params, inputs, n)
        t0 = jnp.asarray(t0, dtype=float)

        scale = held.scales(params)
        z0, unravel = ravel_pytree(jax.tree.map(jnp.divide, y0, scale))
        field = scaled_field(held)
        term = diffrax.ODETerm(lambda t, z, args: ravel_pytree(field(t, unravel(z), args))[0])
        solver = config.make_solver(closed_loop=True)
        if hasattr(solver, "fsal"):  # the Rosenbrock solvers
            solver = dataclasses.replace(solver, fsal=self.fsal)
        order = solver.error_order(term)
        # What the plant sees besides the held currents (hinge moment, failures) sets the jumps and
        # the largest step, with the same controller as fcsjax.solve.simulate.solve_segment.
        fixed = self.held_inputs(inputs, jnp.zeros(n_lanes))
        jumps = held.jump_times(fixed)
        controller = step_controller(config, fixed)

        def args_with(current):
            return params, self.held_inputs(inputs, current), scale

        def next_jump(t):
            return jnp.min(jnp.where(jumps > t, jumps, jnp.inf), initial=jnp.inf)

        _, ctrl0 = controller.init(term, t0, t0 + T, z0, T, args_with(lane0.current), solver.func, order)
        solver_state0 = solver.init(term, t0, t0 + T, z0, args_with(lane0.current))
        signal_names = [f.name for f in dataclasses.fields(fcc.LaneSignals)]
        signals0 = {name: jnp.zeros((n, n_lanes)) for name in signal_names}
        init = dict(t=t0, z=z0, k=jnp.asarray(0), lane=lane0, dt=jnp.asarray(T, dtype=float), ctrl=ctrl0,
                    solver_state=solver_state0, made_jump=jnp.asarray(False), steps=jnp.asarray(0),
                    period_steps=jnp.asarray(0), result=diffrax.RESULTS.successful,
                    buffers=dict(z=jnp.zeros((n, z0.size), z0.dtype), signals=signals0, theta_cmd=jnp.zeros(n)))

        def cond(c):
            return (c["k"] < n) & (c["result"] == diffrax.RESULTS.successful)

        def body(c):
            # The lanes' frame at sample instant k (the step before was clipped to land on it).
            k = c["k"]
            t_k = t0 + k * T
            at_sample = c["t"] >= t_k
            theta_cmd = inputs.theta_cmd(t_k)
            y = unravel(c["z"])
            lv = y.lvdt * scale.lvdt
            lane_k, sig = jax.vmap(fcc.lane_step, (0, 0, None, 0, 0, None))(lanes, c["lane"], theta_cmd, lv,
                                                                             noise[jnp.minimum(k, n - 1)], T)
            lane = jax.tree.map(lambda a, b: jnp.where(at_sample, a, b), lane_k, c["lane"])
            buffers = c["buffers"]
            idx = jnp.where(at_sample, k, n)  # out of range: the write is dropped
            buffers = dict(z=buffers["z"].at[idx].set(c["z"], mode="drop"),
                           signals={name: b.at[idx].set(getattr(sig, name), mode="drop")
                                    for name, b in buffers["signals"].items()},
                           theta_cmd=buffers["theta_cmd"].at[idx].set(theta_cmd, mode="drop"))
            k = k + at_sample
            running = k < n  # the last sample is recorded, not integrated past
            # Where the controller proposes at least half a period, a period tries one whole step first
            # (as a fresh solve per period would): in the quiet stretches the proposal settles a little
            # short of a period, and would then cost two steps per period where one is accepted.
            dt0 = jnp.where(at_sample & (c["dt"] >= 0.5 * T), jnp.maximum(c["dt"], T), c["dt"])
            period_steps = jnp.where(at_sample, 0, c["period_steps"])

            # One step from t, clipped to the next sample instant and the next discontinuity (which it
            # ends just before; the step after starts just after it, as diffrax's jump_ts do).
            t = c["t"]
            jump = next_jump(t)
            before_jump = jnp.nextafter(jump, -jnp.inf)
            t1 = jnp.minimum(jnp.minimum(t + dt0, t0 + k * T), before_jump)
            args = args_with(lane.current)
            made_jump = c["made_jump"] | at_sample
            z1, z_err, _, solver_state, _ = solver.step(term, t, t1, c["z"], args, c["solver_state"], made_jump)
            keep, nt0, nt1, _, ctrl, ctrl_result = controller.adapt_step_size(t, t1, c["z"], z1, args, z_err, order,
                                                                             c["ctrl"])
            keep = keep & running
            h, h_new = t1 - t, nt1 - nt0
            # A step cut short by a sample instant or a jump does not shrink the next one.
            clipped = t1 < t + dt0
            dt = jnp.where(keep & clipped & (h_new >= h), jnp.maximum(h_new, dt0), h_new)
            landed_on_jump = keep & (t1 == before_jump)
            t_next = jnp.where(keep, jnp.where(landed_on_jump, jnp.nextafter(jump, jnp.inf), t1), t)

            def choose(a, b):
                return jax.tree.map(lambda x, y: jnp.where(keep, x, y), a, b)

            period_steps = period_steps + running
            result = diffrax.RESULTS.where(running & (period_steps > cap),
                                           diffrax.RESULTS.max_steps_reached, c["result"])
            result = diffrax.RESULTS.where(running & (result == diffrax.RESULTS.successful), ctrl_result, result)
            return dict(t=t_next, z=jnp.where(keep, z1, c["z"]), k=k, lane=lane, dt=jnp.where(running, dt, c["dt"]),
                        ctrl=choose(ctrl, c["ctrl"]), solver_state=choose(solver_state, c["solver_state"]),
                        # A rejected step's retry starts where it did, after the same jump (a sample
                        # instant's new current included): the solvers that reuse the field from the
                        # step before (first same as last) must evaluate it afresh there too.
                        made_jump=jnp.where(keep, landed_on_jump, made_jump), steps=c["steps"] + running,
                        period_steps=period_steps, result=result, buffers=buffers)

        # A plain (forward-mode) loop with in-place writes to the records. Equinox's checkpointed kind
        # would give reverse mode too, but run once per device on two host devices its programs hung at
        # their second call (jax 0.10.2), and nothing here needs it: the fits take forward-mode
        # Jacobians, and the Monte Carlo's gradients are of the trim.
        final = eqx.internal.while_loop(cond, body, init, max_steps=n * (cap + 2),
                                        buffers=lambda c: c["buffers"], kind="lax")
        buffers = final["buffers"]
        ts = t0 + T * jnp.arange(n)
        # Samples the run did not reach (it stopped on a failure) are NaN, not the buffers' zeros.
        reached = (jnp.arange(n) < final["k"])[:, None]
        z = jnp.where(reached, buffers["z"], jnp.nan)
        states = jax.tree.map(jnp.multiply, jax.vmap(unravel)(z), scale)
        sig = fcc.LaneSignals(**buffers["signals"])

        def outputs_at(t, y, s, theta_cmd):
            out = held.outputs(t, y, params, self.held_inputs(inputs, s.current))
            out["theta_cmd"] = theta_cmd
            out["theta_ref"] = s.reference[0]
            for name, v in (("ram_cmd", s.ram_command), ("lvdt", s.measured), ("error", s.error)):
                for j in range(n_lanes):
                    out[f"{name}_{j + 1}"] = v[j]
            return out

        outputs = jax.vmap(outputs_at)(ts, states, sig, buffers["theta_cmd"])
        return ts, states, outputs, final["result"], final["steps"], trim_ok


def rig_loop(sample_rate: float = 1000.0, plant: Rig | None = None) -> ClosedLoop:
    """One actuator's position loop closed on the single-actuator test rig (``plant``, a
    :class:`fcsjax.Rig`): its lane reads :class:`RigClosedLoopInputs`' command and its LVDT, and drives
    its valve; the rig's parameters are :class:`fcsjax.RigParams` (the lane is ``actuator.controller``)."""
    return ClosedLoop(sample_rate=sample_rate, held=HeldPlant(Rig() if plant is None else plant))


@jit
def _simulate_closed(loop, params, inputs, n, config, start):
    ts, states, outputs, result, steps, ok = loop.run(params, inputs, n, config, start)
    return Trajectory(ts=ts, states=states, outputs=outputs, result=result, num_steps=steps, equilibrium_ok=ok)


def samples(loop: ClosedLoop, duration: float) -> int:
    """Number of sample instants in [0, duration]."""
    return int(round(duration * loop.sample_rate)) + 1


def simulate_closed_loop(params, inputs: ClosedLoopInputs, duration: float, *, loop: ClosedLoop | None = None,
                         config: SolverConfig = SolverConfig(), start=None) -> Trajectory:
    """Simulate the closed loop for ``duration`` seconds from its trim at t = 0; outputs at the samples.

    Outputs (SI) are the plant's (:meth:`fcsjax.physics.system.ActiveActive.outputs`) plus ``theta_cmd``,
    ``theta_ref`` (after rate limiter and stop limit), and per lane ``ram_cmd_k``, ``lvdt_k`` (after the
    ADC) and ``error_k``; ``current_k`` is the held DAC output.
    """
    loop = ClosedLoop() if loop is None else loop
    n = samples(loop, duration)
    return _simulate_closed(loop, as_arrays(params), as_arrays(inputs), n, config, start)
