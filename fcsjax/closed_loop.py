"""The closed active-active system: both position loops sampled, the plant integrated between samples.

Each sample period T the two lanes of :mod:`fcsjax.fcc` read the command and their LVDT, and put out
a valve current that is held (zero-order hold) while :func:`fcsjax.simulate.solve_segment` integrates
the continuous plant over [t_k, t_k + T] with the stiff solver. The sampled-data behaviour (the
hold's half-period lag, the sample delay, quantisation) is therefore in the simulation itself, not
an approximation of it. The LVDT demodulators are continuous states of the plant.

Both lanes run on one clock (synchronous frames): real lanes are asynchronous, which only shifts
their relative phase by a fraction of a period.

``simulate_closed_loop(params, inputs, duration)`` starts from the closed-loop trim (plant at rest,
ram at the commanded position, integrators holding the current that keeps it there) and returns a
:class:`fcsjax.simulate.Trajectory` at the sample instants. It compiles once per loop structure,
solver configuration, input structure and number of samples, and composes with vmap and grad.
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import optimistix as optx
from jax.flatten_util import ravel_pytree

from . import fcc
from .params import Params, as_arrays, stack
from .signals import Constant, Failures, Signal
from .simulate import SolverConfig, Trajectory, _scaled_field, solve_segment
from .system import ActiveActive, PlantInputs, Rig, RigInputs, State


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
    ``max_steps_per_sample`` bounds the solver's steps within one period.
    """

    sample_rate: float = eqx.field(static=True, default=1000.0)
    max_steps_per_sample: int = eqx.field(static=True, default=64)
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
        held = self.held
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
        field = _scaled_field(held)

        def residual(w, _):
            z, u = w[:-n], w[-n:] * rated
            y = unravel(z)
            dz = ravel_pytree(field(t0, y, (params, self.held_inputs(inputs, u), scale)))[0]
            error = x_cmd - y.lvdt * scale.lvdt
            closing = jnp.where(lanes.ki > 0, error / scale.lvdt, (u - lanes.kp * error) / rated)
            return jnp.concatenate([dz, closing])

        newton = optx.Newton(rtol=1e-10, atol=1e-10, linear_solver=lx.AutoLinearSolver(well_posed=False))
        w0 = jnp.concatenate([z0, jnp.zeros(n)])
        sol = optx.root_find(residual, newton, w0, None, max_steps=60, throw=False)
        ok = (sol.result == optx.RESULTS.successful) & jnp.all(jnp.isfinite(sol.value))
        w = jnp.where(ok, sol.value, w0)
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
        """Run ``n`` samples from ``t0``. Returns ``(ts, states, outputs, result, num_steps, trim_ok)``."""
        T = self.period
        lanes = self.lanes(params)
        if start is None:
            y0, lane0, trim_ok = self.trim(params, inputs, t0)
        else:
            (y0, lane0), trim_ok = start, jnp.asarray(True)
        noise = self.noise(params, inputs, n)
        seg_config = SolverConfig(solver=config.solver, rtol=config.rtol, atol=config.atol,
                                  max_steps=self.max_steps_per_sample, dtmax=config.dtmax, adjoint=config.adjoint)

        def sample(carry, k):
            y, lane, result, steps = carry
            t = t0 + k * T
            theta_cmd = inputs.theta_cmd(t)
            lane, sig = jax.vmap(fcc.lane_step, (0, 0, None, 0, 0, None))(lanes, lane, theta_cmd, y.lvdt, noise[k], T)
            plant_in = self.held_inputs(inputs, sig.current)
            out = self.held.outputs(t, y, params, plant_in)
            out["theta_cmd"] = theta_cmd
            out["theta_ref"] = sig.reference[0]
            for name, v in (("ram_cmd", sig.ram_command), ("lvdt", sig.measured), ("error", sig.error)):
                for j in range(self.n_lanes):
                    out[f"{name}_{j + 1}"] = v[j]
            sol = solve_segment(self.held, params, plant_in, y, t, t + T, diffrax.SaveAt(t1=True), seg_config, dt0=T)
            y_next = jax.tree.map(lambda a: a[0], sol.ys)
            failed = result != diffrax.RESULTS.successful
            result = diffrax.RESULTS.where(failed, result, sol.result)
            return (y_next, lane, result, steps + sol.stats["num_steps"]), (y, out)

        init = (y0, lane0, diffrax.RESULTS.successful, jnp.asarray(0))
        (_, _, result, steps), (states, outputs) = jax.lax.scan(sample, init, jnp.arange(n))
        ts = t0 + T * jnp.arange(n)
        return ts, states, outputs, result, steps, trim_ok


def rig_loop(sample_rate: float = 1000.0) -> ClosedLoop:
    """One actuator's position loop closed on the single-actuator test rig (:class:`fcsjax.Rig`): its
    lane reads :class:`RigClosedLoopInputs`' command and its LVDT, and drives its valve; the rig's
    parameters are :class:`fcsjax.RigParams` (the lane is ``actuator.controller``)."""
    return ClosedLoop(sample_rate=sample_rate, held=HeldPlant(Rig()))


@eqx.filter_jit
def _simulate_closed(loop, params, inputs, n, config, start):
    ts, states, outputs, result, steps, ok = loop.run(params, inputs, n, config, start)
    return Trajectory(ts=ts, states=states, outputs=outputs, result=result, num_steps=steps, equilibrium_ok=ok)


def samples(loop: ClosedLoop, duration: float) -> int:
    """Number of sample instants in [0, duration]."""
    return int(round(duration * loop.sample_rate)) + 1


def simulate_closed_loop(params, inputs: ClosedLoopInputs, duration: float, *, loop: ClosedLoop | None = None,
                         config: SolverConfig = SolverConfig(), start=None) -> Trajectory:
    """Simulate the closed loop for ``duration`` seconds from its trim at t = 0; outputs at the samples.

    Outputs (SI) are the plant's (:meth:`fcsjax.system.ActiveActive.outputs`) plus ``theta_cmd``,
    ``theta_ref`` (after rate limiter and stop limit), and per lane ``ram_cmd_k``, ``lvdt_k`` (after the
    ADC) and ``error_k``; ``current_k`` is the held DAC output.
    """
    loop = ClosedLoop() if loop is None else loop
    n = samples(loop, duration)
    return _simulate_closed(loop, as_arrays(params), as_arrays(inputs), n, config, start)
