"""The steady-state Newton solver (fcsjax.solve.newton) against independent answers: numpy's SVD-based
least squares for its linear step, a closed-form root and its derivative, and a residual with no root."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from fcsjax.solve import newton


def _badly_scaled(rng, n, rank=None):
    """A random n x n matrix with rows scaled over 8 decades (as the scaled field's rows are), of the
    given rank."""
    rank = n if rank is None else rank
    A = rng.normal(size=(n, rank)) @ rng.normal(size=(rank, n))
    return A * np.logspace(-2, 6, n)[:, None]


def test_lstsq_recovers_the_solution_of_a_badly_scaled_system():
    """Full rank, rows over 8 decades (condition number 4e8, 116 once the rows are equilibrated): the
    known solution to 1e-12, closer than numpy's SVD-based least squares on the unscaled matrix gets."""
    rng = np.random.default_rng(3)
    J = _badly_scaled(rng, 12)
    x_true = rng.normal(size=12)
    b = J @ x_true
    x = np.asarray(newton.lstsq(jnp.asarray(J), jnp.asarray(b)))
    x_np = np.linalg.lstsq(J, b, rcond=None)[0]
    err, err_np = np.max(np.abs(x - x_true)), np.max(np.abs(x_np - x_true))
    assert err <= 1e-12 * np.max(np.abs(x_true))
    assert err <= err_np


def test_lstsq_on_a_singular_system_stays_out_of_its_null_space():
    """Rank 11 of 12 with a consistent right-hand side: a solution (residual at rounding level) that
    differs from numpy's minimum-norm one only by a component in the null space of about eps / lam
    (1e-4) of its size, the price of the damping, which shrinks with the step as Newton converges."""
    rng = np.random.default_rng(3)
    J = _badly_scaled(rng, 12, rank=11)
    b = J @ rng.normal(size=12)
    x = np.asarray(newton.lstsq(jnp.asarray(J), jnp.asarray(b)))
    x_np = np.linalg.lstsq(J, b, rcond=None)[0]
    assert np.max(np.abs(J @ x - b)) <= 1e-12 * np.max(np.abs(b))
    null = np.linalg.svd(J)[2][-1]
    assert abs(null @ x) <= 1e-3 * np.linalg.norm(x_np)
    np.testing.assert_allclose(x - (null @ x) * null, x_np, atol=1e-9 * np.linalg.norm(x_np))


def test_root_and_its_derivative_against_closed_form():
    """x^3 + c x - d = 0 component-wise with a coupling row, a root known in closed form; its derivative
    with respect to d by the implicit function theorem, in forward and reverse mode, against the
    closed-form dx/dd = 1 / (3 x^2 + c)."""
    c = jnp.array([1.0, 2.0, 0.5])

    def solve(d):
        def residual(x):
            return x**3 + c * x - d

        return newton.root(residual, jnp.zeros(3))

    d = jnp.array([2.0, 12.0, 1.0e3])
    x, ok = jax.jit(solve)(d)
    assert bool(ok)
    np.testing.assert_allclose(np.asarray(x**3 + c * x), np.asarray(d), rtol=1e-12)
    exact = 1.0 / (3 * x**2 + c)
    fwd = jax.jit(jax.jacfwd(lambda d: solve(d)[0]))(d)
    rev = jax.jit(jax.jacrev(lambda d: solve(d)[0]))(d)
    np.testing.assert_allclose(np.asarray(fwd), np.diag(np.asarray(exact)), rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(np.asarray(rev), np.diag(np.asarray(exact)), rtol=1e-10, atol=1e-14)


def test_neutral_direction_is_left_alone():
    """A residual that does not depend on x[1] (a free load's position): Newton converges, x[1] stays
    at its guess, and the root's derivative exists (zero in the neutral direction)."""

    def solve(a):
        return newton.root(lambda x: jnp.stack([x[0] ** 2 - a, 0.0 * x[1]]), jnp.array([1.0, 0.3]))

    x, ok = jax.jit(solve)(4.0)
    assert bool(ok)
    np.testing.assert_allclose(np.asarray(x), [2.0, 0.3], rtol=1e-12)
    dx = jax.jit(jax.jacfwd(lambda a: solve(a)[0]))(4.0)
    np.testing.assert_allclose(np.asarray(dx), [0.25, 0.0], rtol=1e-10, atol=1e-14)


def test_no_root_is_not_converged():
    """x^2 + 1 = 0 has no real root: Newton's least-squares steps settle nowhere near a root, and ``ok``
    is False (a least-squares point is not reported as a steady state)."""
    x, ok = jax.jit(lambda x0: newton.root(lambda x: x**2 + 1.0, x0, max_steps=60))(jnp.array([0.7]))
    assert not bool(ok)


def test_root_under_vmap_and_its_batched_derivatives():
    """The root of x^3 + c x - d = 0 for a batch of d under vmap, with its derivative by vmapped
    jacfwd and by vmapped grad: each against the closed form 1 / (3 x^2 + c) of its own sample."""
    c = jnp.array([1.0, 2.0, 0.5])

    def solve(d):
        return newton.root(lambda x: x**3 + c * x - d, jnp.zeros(3))[0]

    ds = jnp.array([[2.0, 12.0, 1.0e3], [0.1, -3.0, 7.0]])
    xs = jax.jit(jax.vmap(solve))(ds)
    np.testing.assert_allclose(np.asarray(xs**3 + c * xs), np.asarray(ds), rtol=1e-12, atol=1e-12)
    exact = 1.0 / (3 * xs**2 + c)
    fwd = jax.jit(jax.vmap(jax.jacfwd(solve)))(ds)
    rev = jax.jit(jax.vmap(jax.grad(lambda d: jnp.sum(solve(d)))))(ds)
    np.testing.assert_allclose(np.asarray(jnp.diagonal(fwd, axis1=1, axis2=2)), np.asarray(exact), rtol=1e-10)
    np.testing.assert_allclose(np.asarray(rev), np.asarray(exact), rtol=1e-10)
