"""The W-method's discrete adjoint (fcsjax.solve.adjoint): reverse mode of a ROS34PW2 solve.

The derivative it takes is the transpose of the W-method's linearisation with W, df/dt and the step
sizes held fixed, which is what JAX's own reverse mode through diffrax's checkpointed loop and forward
mode through diffrax's plain loop compute for the same steps: so all three must agree to rounding,
on a problem with a jump in its input (the step before it ends just before the jump, the one after
starts just after) and save times between steps, at a step's end and at the jump itself.
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fcsjax
from fcsjax.physics.params import as_arrays
from fcsjax.physics.signals import Step
from fcsjax.physics.system import Rig, RigInputs, RigParams
from fcsjax.solve import adjoint
from fcsjax.solve.rosenbrock import Rodas3, Ros34pw2
from fcsjax.solve.simulate import SolverConfig, simulate_arrays

JUMP = 0.3
TS = jnp.sort(jnp.concatenate([jnp.linspace(0.0, 1.0, 23), jnp.array([JUMP])]))
WEIGHTS = jnp.asarray(np.random.default_rng(1).normal(size=(TS.size, 3)))
MAX_STEPS = 4096


def _field(t, y, args):
    """A damped oscillator forced by a step at JUMP, driving a stiff first-order lag of its square;
    ``args``: floating parameters and an integer leaf (which gets no cotangent)."""
    p, n = args
    u = jnp.where(t < JUMP, 0.0, p["b"]) * n
    return jnp.stack([y[1], -p["k"] * y[0] - p["c"] * y[1] + u, -p["tau"] * (y[2] - y[0] ** 2)])


def _controller():
    return diffrax.ClipStepSizeController(diffrax.PIDController(rtol=1e-6, atol=1e-8), jump_ts=jnp.array([JUMP]))


def _loss(theta, how, sparse=False, reuse=1):
    """sum(WEIGHTS * y(TS)) of the solve from theta = (parameters, y0); the field closes over a value
    computed from the parameters (a constant that closure conversion must hoist)."""
    p, y0 = theta
    gain = 1.0 + 0.01 * p["c"]

    def field(t, y, args):
        return _field(t, y, args) * jnp.stack([1.0, gain, 1.0])

    args = (p, jnp.asarray(2, jnp.int32))
    if how == "discrete":
        term = diffrax.ODETerm(eqx.filter_closure_convert(field, jnp.asarray(0.0), y0, args))
        how = adjoint.DiscreteAdjoint()
    else:
        term = diffrax.ODETerm(field)
        how = diffrax.ForwardMode() if how == "forward" else diffrax.RecursiveCheckpointAdjoint(MAX_STEPS)
    sol = diffrax.diffeqsolve(term, Ros34pw2(sparse=sparse, jacobian_reuse=reuse), 0.0, 1.0, 1e-3, y0, args=args,
                              saveat=diffrax.SaveAt(ts=TS), stepsize_controller=_controller(), max_steps=MAX_STEPS,
                              throw=False, adjoint=how)
    return jnp.sum(WEIGHTS * sol.ys), sol.result


THETA = ({"k": jnp.asarray(40.0), "c": jnp.asarray(3.0), "b": jnp.asarray(1.5), "tau": jnp.asarray(200.0)},
         jnp.array([0.1, -0.2, 0.05]))


def _flat(tree):
    return np.concatenate([np.ravel(np.asarray(x)) for x in jax.tree.leaves(tree)])


@pytest.fixture(scope="module")
def gradients():
    out = {}
    for how in ("discrete", "recursive"):
        out[how] = jax.jit(jax.grad(lambda th, how=how: _loss(th, how)[0]))(THETA)
    flat, unflat = jax.flatten_util.ravel_pytree(THETA)
    jac = jax.jit(jax.jacfwd(lambda v: _loss(unflat(v), "forward")[0]))(flat)
    out["forward"] = unflat(jac)
    return out


def test_the_primal_is_diffraxs_solve():
    ours, ok = jax.jit(lambda th: _loss(th, "discrete"))(THETA)
    ref, _ = jax.jit(lambda th: _loss(th, "forward"))(THETA)
    assert ok == diffrax.RESULTS.successful
    assert float(ours) == float(ref)


@pytest.mark.parametrize("other", ["recursive", "forward"])
def test_the_discrete_adjoint_is_the_derivative_of_the_same_steps(gradients, other):
    ours, ref = _flat(gradients["discrete"]), _flat(gradients[other])
    assert np.all(np.abs(ref) > 1e-9)  # every parameter and initial state matters
    np.testing.assert_allclose(ours, ref, rtol=1e-9, atol=1e-12 * np.max(np.abs(ref)))


def test_the_sparse_lu_gives_the_same_gradient(gradients):
    """W factorised by the sparse LU (SolverConfig(batched=True)): its transposed solves in the adjoint."""
    ours = jax.jit(jax.grad(lambda th: _loss(th, "discrete", sparse=True)[0]))(THETA)
    ref = _flat(gradients["recursive"])
    np.testing.assert_allclose(_flat(ours), ref, rtol=1e-9, atol=1e-12 * np.max(np.abs(ref)))


def test_the_jump_is_in_the_derivative(gradients):
    """The forcing's size enters only after the jump: its derivative is that of the steps after it (and
    the adjoint would be wrong if it put the jump at the wrong step's end)."""
    g = gradients["discrete"][0]["b"]
    late = jax.jit(jax.grad(lambda b: _loss(({**THETA[0], "b": b}, THETA[1]), "recursive")[0]))(THETA[0]["b"])
    assert float(g) == pytest.approx(float(late), rel=1e-9)


def test_under_vmap_each_sample_gets_its_own_gradient():
    ks = jnp.array([20.0, 40.0, 80.0])

    def grad_k(k):
        return jax.grad(lambda th: _loss(th, "discrete")[0])(({**THETA[0], "k": k}, THETA[1]))

    batched = jax.jit(jax.vmap(grad_k))(ks)
    for i, k in enumerate(ks):
        one = jax.jit(grad_k)(k)
        np.testing.assert_allclose(_flat(jax.tree.map(lambda x: x[i], batched)), _flat(one), rtol=1e-10)


def test_a_closure_over_a_differentiated_value_is_refused_not_dropped():
    """The custom vjp differentiates the term's leaves and the arguments: a field closing over a traced
    parameter must be closure-converted, and JAX refuses the gradient where it is not (rather than
    treating the value as a constant)."""
    def loss(c):
        def field(t, y, args):
            return _field(t, y, args) * c
        sol = diffrax.diffeqsolve(diffrax.ODETerm(field), Ros34pw2(), 0.0, 1.0, 1e-3, THETA[1],
                                  args=(THETA[0], jnp.asarray(2, jnp.int32)), saveat=diffrax.SaveAt(ts=TS),
                                  stepsize_controller=_controller(), max_steps=MAX_STEPS, throw=False,
                                  adjoint=adjoint.DiscreteAdjoint())
        return jnp.sum(WEIGHTS * sol.ys)

    with pytest.raises(Exception, match="closed-over value"):
        jax.grad(loss)(1.0)


def test_other_solves_are_refused_by_name():
    with pytest.raises(NotImplementedError, match="DiscreteAdjoint needs a W-method"):
        diffrax.diffeqsolve(diffrax.ODETerm(lambda t, y, a: -y), Rodas3(), 0.0, 1.0, 1e-3, jnp.ones(2),
                            saveat=diffrax.SaveAt(ts=TS), adjoint=adjoint.DiscreteAdjoint())


def test_applies_to_the_w_method_saving_at_times_only():
    assert adjoint.applies(Ros34pw2(), diffrax.SaveAt(ts=TS))
    assert not adjoint.applies(Rodas3(), diffrax.SaveAt(ts=TS))  # differentiated exactly, by diffrax
    assert not adjoint.applies(Ros34pw2(fsal=True), diffrax.SaveAt(ts=TS))
    assert not adjoint.applies(Ros34pw2(), diffrax.SaveAt(ts=TS, t1=True))
    assert not adjoint.applies(Ros34pw2(), diffrax.SaveAt(steps=True))


# Two gradient programs of the plant to compile (165 s here): slow. tests/test_transforms.py checks the
# plant's gradient by the discrete adjoint against finite differences by default.
@pytest.mark.slow
def test_the_rigs_gradient_over_the_whole_tree_is_diffraxs():
    """On the plant (the rig, a current step inside the record): the gradient of a trajectory loss with
    respect to every parameter leaf, by the discrete adjoint ("checkpoint") and by JAX's reverse mode
    through diffrax's loop ("recursive"), the same to 1e-8 of each leaf's size."""
    p = as_arrays(RigParams())
    inputs = as_arrays(RigInputs(current=Step(0.01, 0.004)))
    ts = jnp.linspace(0.0, 0.04, 41)

    def loss(params, how):
        out = simulate_arrays(Rig(), params, inputs, ts, None, SolverConfig(adjoint=how)).outputs
        return jnp.mean((out["xp_1"] / 1e-3) ** 2) + jnp.mean((out["p_a_1"] / 1e7) ** 2)

    ours = jax.jit(jax.grad(lambda q: loss(q, "checkpoint")))(p)
    ref = jax.jit(jax.grad(lambda q: loss(q, "recursive")))(p)
    a, b = jax.tree.leaves(ours), jax.tree.leaves(ref)
    assert len(a) == len(b) > 50
    nonzero = 0
    for x, y in zip(a, b):
        x, y = np.asarray(x), np.asarray(y)
        assert np.all(np.isfinite(x))
        np.testing.assert_allclose(x, y, rtol=1e-8, atol=1e-8 * np.max(np.abs(y)))
        nonzero += bool(np.any(y != 0))
    assert nonzero > 20


def test_with_a_jacobian_kept_over_steps_reverse_mode_through_diffrax_is_forward_modes():
    """jacobian_reuse: JAX's reverse mode through diffrax's loop and forward mode take the same derivative
    (the W-method's, with the kept matrix held fixed), and it is not the default's (the steps differ)."""
    flat, unflat = jax.flatten_util.ravel_pytree(THETA)
    rev = jax.jit(jax.grad(lambda v: _loss(unflat(v), "recursive", reuse=10)[0]))(flat)
    fwd = jax.jit(jax.jacfwd(lambda v: _loss(unflat(v), "forward", reuse=10)[0]))(flat)
    default = jax.jit(jax.jacfwd(lambda v: _loss(unflat(v), "forward")[0]))(flat)
    np.testing.assert_allclose(np.asarray(rev), np.asarray(fwd), rtol=1e-9, atol=1e-12 * np.max(np.abs(fwd)))
    assert np.max(np.abs(fwd - default)) > 1e-9 * np.max(np.abs(default))
    # both integrate the same sensitivities: they agree to about the tolerance
    np.testing.assert_allclose(np.asarray(fwd), np.asarray(default), rtol=1e-3, atol=1e-4 * np.max(np.abs(default)))


def test_the_discrete_adjoint_refuses_a_kept_jacobian_by_name():
    """Its backward pass recomputes each step's Jacobian: with jacobian_reuse it would differentiate
    another map. The forward solve runs; the gradient is refused."""
    value, ok = jax.jit(lambda th: _loss(th, "discrete", reuse=5))(THETA)
    assert ok == diffrax.RESULTS.successful and np.isfinite(float(value))
    with pytest.raises(ValueError, match="jacobian_reuse=5"):
        jax.grad(lambda th: _loss(th, "discrete", reuse=5)[0])(THETA)


def test_an_unknown_adjoint_is_refused():
    with pytest.raises(ValueError, match="adjoint"):
        fcsjax.SolverConfig(adjoint="backsolve")
