"""The record and its forward sensitivities as one solve (fcsjax.solve.simulate.simulate_sensitivities).

What it must be: the sensitivities that forward mode through the solve computes (the same steps, the
same W-method on the sensitivity equations), to rounding; the parameters' true derivatives, to the
solver's accuracy (central differences of tight solves); and, being a primal result, differentiable
by reverse mode (the discrete adjoint) to the value forward mode through it gives, and to central
differences. The rig (the single actuator, 40 ms, a current step and a 60 Hz tone that starts later)
for the first two; a forced Duffing oscillator (nonlinear, so that the sensitivities' own derivatives
have the field's second derivatives in them, and small enough to compile in seconds) for the third.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fcsjax.physics.params import as_arrays, get, param, replace
from fcsjax.physics.signals import Signal, Sine, Step, Sum
from fcsjax.physics.system import Rig, RigInputs, RigParams
from fcsjax.solve.simulate import SolverConfig, simulate_arrays, simulate_sensitivities

PATHS = ("actuator.fluid.bulk_modulus", "actuator.cylinder.internal_leak_area", "actuator.ehsv.area_gradient")
TS = jnp.linspace(0.0, 0.04, 41)
# The default tolerances for the comparison with forward mode (the same steps: at 1e-10 the two solves'
# rounding differs enough for an accept / reject to flip, 4637 steps against 4662 when this was
# written); tight ones for central differences, accurate to ~1e-6 of the sensitivities.
CONFIG = SolverConfig(adjoint="forward")
TIGHT = SolverConfig(adjoint="forward", rtol=1e-10, atol=1e-10, max_steps=200_000)
CHANNELS = ("xp_1", "p_a_1", "p_b_1")


def _base():
    p = RigParams()
    for k, v in {"actuator.supply.line_length": 2.0, "actuator.supply.return_line_length": 2.0,
                 "load.stiffness": 2e6}.items():
        p = replace(p, k, v)
    return as_arrays(p)


PARAMS = _base()
NOMINAL = jnp.asarray([float(get(PARAMS, p)) for p in PATHS])


def relative(params, nominal, paths, rel):
    for path, v, r in zip(paths, nominal, rel):
        params = replace(params, path, v * r)
    return params


MAKE = eqx.Partial(relative, PARAMS, NOMINAL, PATHS)
INPUTS = as_arrays(RigInputs(current=Sum((Step(0.002, 0.5e-3), Sine(amplitude=0.3e-3, frequency=60.0, start=0.01)))))
THETA = jnp.asarray([1.1, 0.9, 1.05])


def _run(config):
    return jax.jit(lambda th: simulate_arrays(Rig(), MAKE(th), INPUTS, TS, None, config))


def test_the_sensitivities_are_forward_modes_through_the_solve_to_rounding():
    tr, sens = simulate_sensitivities(Rig(), MAKE, THETA, INPUTS, TS, CONFIG)
    run = _run(CONFIG)
    assert bool(tr.ok)
    plain = run(THETA)
    jac = jax.jit(jax.jacfwd(lambda th: run(th).outputs))(THETA)
    assert int(tr.num_steps) == int(plain.num_steps)
    for c in CHANNELS:
        np.testing.assert_allclose(tr.outputs[c], plain.outputs[c], rtol=1e-11, atol=1e-9 * np.max(np.abs(plain.outputs[c])))
        a, b = np.asarray(sens[c]), np.asarray(jac[c])
        assert a.shape == (TS.size, 3)
        scale = np.max(np.abs(b), axis=0)
        assert np.all(scale > 0)
        assert np.max(np.abs(a - b) / scale) < 1e-9, c


def test_the_sensitivities_are_the_parameters_derivatives():
    """Against central differences of solves at rtol = atol = 1e-10, the sensitivities solved alike."""
    _, sens = simulate_sensitivities(Rig(), MAKE, THETA, INPUTS, TS, TIGHT)
    run = _run(TIGHT)
    for j in range(3):
        e = jnp.zeros(3).at[j].set(1e-4)
        hi, lo = run(THETA + e).outputs, run(THETA - e).outputs
        for c in CHANNELS:
            fd = (np.asarray(hi[c]) - np.asarray(lo[c])) / 2e-4
            a = np.asarray(sens[c])[:, j]
            assert np.max(np.abs(a - fd)) < 1e-5 * np.max(np.abs(fd)), (c, j)


class DuffingParams(eqx.Module):
    mass: float = param(1.0, "kg", "mass", lo=0.0)
    stiffness: float = param((2 * np.pi * 10.0) ** 2, "N/m", "linear spring: 10 Hz with the mass", lo=0.0)
    cubic: float = param(4e7, "N/m^3", "hardening spring")
    damping: float = param(6.0, "N s/m", "about 5 % of critical", lo=0.0)


class DuffingState(eqx.Module):
    x: jax.Array
    v: jax.Array


class DuffingInputs(eqx.Module):
    force: Signal

    def jump_times(self):
        return self.force.jump_times()


class Duffing(eqx.Module):
    """m x'' + c x' + k x + k3 x^3 = F(t), at rest at t = 0."""

    def rates(self, t, y, p, inputs):
        return DuffingState(y.v, (inputs.force(t) - p.damping * y.v - p.stiffness * y.x - p.cubic * y.x ** 3) / p.mass)

    def scales(self, p):
        one = jnp.ones_like(p.mass)
        return DuffingState(1e-3 * one, 0.1 * one)

    def guess(self, t, p, inputs):
        return DuffingState(jnp.asarray(0.0), jnp.asarray(0.0))

    def outputs(self, t, y, p, inputs):
        return dict(x=y.x, v=y.v)

    def jump_times(self, inputs):
        return inputs.jump_times()


DUFFING_PATHS = ("stiffness", "cubic", "damping")
DUFFING_NOMINAL = jnp.asarray([float(getattr(DuffingParams(), p)) for p in DUFFING_PATHS])
DUFFING = eqx.Partial(relative, as_arrays(DuffingParams()), DUFFING_NOMINAL, DUFFING_PATHS)
DUFFING_TS = jnp.linspace(0.0, 0.3, 151)
DUFFING_THETA = jnp.asarray([1.05, 0.9, 1.1])


def _information(amplitude, theta, config):
    """A Fisher information's log-determinant from the sensitivities (a design criterion), the force
    two tones of ``amplitude`` (N; the peak displacement reaches ~5 mm, where the cubic term is ~40 %
    of the linear one)."""
    force = Sum((Sine(amplitude=amplitude, frequency=8.0, start=0.01), Sine(amplitude=0.5 * amplitude, frequency=23.0)))
    _, sens = simulate_sensitivities(Duffing(), DUFFING, theta, DuffingInputs(force), DUFFING_TS, config)
    jac = jnp.concatenate([sens[c] / s for c, s in (("x", 1e-3), ("v", 0.1))])
    return jnp.linalg.slogdet(jac.T @ jac)[1]


AMPLITUDE = jnp.asarray(15.0)


def test_reverse_mode_through_the_sensitivities_is_forward_modes_and_the_derivative():
    reverse = jax.jit(jax.grad(_information, argnums=(0, 1)), static_argnums=2)
    forward = jax.jit(jax.jacfwd(_information, argnums=(0, 1)), static_argnums=2)
    got, want = reverse(AMPLITUDE, DUFFING_THETA, dataclasses.replace(TIGHT, adjoint="checkpoint")), \
        forward(AMPLITUDE, DUFFING_THETA, TIGHT)
    got, want = (np.concatenate([np.ravel(g[0]), np.asarray(g[1])]) for g in (got, want))
    assert np.all(np.isfinite(got)) and np.all(np.abs(got) > 1e-3 * np.max(np.abs(got)))
    np.testing.assert_allclose(got, want, rtol=1e-8)
    # central differences, in the force's amplitude (the design's variable) and the parameters
    f = jax.jit(_information, static_argnums=2)
    h = 1e-4 * AMPLITUDE
    fd = [(f(AMPLITUDE + h, DUFFING_THETA, TIGHT) - f(AMPLITUDE - h, DUFFING_THETA, TIGHT)) / (2 * h)]
    for j in range(3):
        e = jnp.zeros(3).at[j].set(1e-4)
        fd.append((f(AMPLITUDE, DUFFING_THETA + e, TIGHT) - f(AMPLITUDE, DUFFING_THETA - e, TIGHT)) / 2e-4)
    np.testing.assert_allclose(got, np.asarray(fd), rtol=1e-5)


@pytest.mark.parametrize("config, why", [(SolverConfig(solver="rodas3"), "W-method"),
                                         (SolverConfig(jacobian_reuse=5), "jacobian_reuse"),
                                         (SolverConfig(batched=True), "batched")])
def test_another_solver_is_refused(config, why):
    with pytest.raises(ValueError, match=why):
        simulate_sensitivities(Rig(), MAKE, THETA, INPUTS, TS, config)


def _information_nested(amplitude, theta, config):
    """:func:`_information` from forward mode through the plain solve instead (``jax.jacfwd`` of
    :func:`simulate_arrays`): differentiated by forward mode again, the nested forward mode through
    the W-method."""
    force = Sum((Sine(amplitude=amplitude, frequency=8.0, start=0.01), Sine(amplitude=0.5 * amplitude, frequency=23.0)))
    sens = jax.jacfwd(lambda th: simulate_arrays(Duffing(), DUFFING(th), DuffingInputs(force), DUFFING_TS, None,
                                                 config).outputs)(theta)
    jac = jnp.concatenate([sens[c] / s for c, s in (("x", 1e-3), ("v", 0.1))])
    return jnp.linalg.slogdet(jac.T @ jac)[1]


def test_nested_forward_mode_through_the_solve_is_reverse_mode_through_the_sensitivities():
    """jacfwd of jacfwd through the W-method: the derivative of the same discrete sensitivities (until
    2026-12-25 it dropped the outer tangent of each step start's field: a third of the design
    refinement's gradient)."""
    nested = jax.jit(jax.jacfwd(_information_nested, argnums=(0, 1)), static_argnums=2)(AMPLITUDE, DUFFING_THETA,
                                                                                         CONFIG)
    reverse = jax.jit(jax.grad(_information, argnums=(0, 1)), static_argnums=2)(
        AMPLITUDE, DUFFING_THETA, dataclasses.replace(CONFIG, adjoint="checkpoint"))
    got, want = (np.concatenate([np.ravel(g[0]), np.asarray(g[1])]) for g in (nested, reverse))
    np.testing.assert_allclose(got, want, rtol=1e-8)
