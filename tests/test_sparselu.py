"""The sparse LU planned on W's pattern (fcsjax.solve.sparselu): against numpy's dense solves on random
sparse matrices and on the plants' W over the step sizes the solvers take, its fill and depth on the
active-active plant, and its check: a factorisation that needs row exchanges is refused, and the
Rosenbrock step refuses the step."""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fcsjax.solve import sparselu, sparsity
from fcsjax.solve.rosenbrock import Ros34pw2

GAMMA = 0.435866521508459  # ROS34PW2's and Rodas3's diagonal coefficient: W = I / (h gamma) - J


def _random_sparse(rng, n, density, kind):
    pat = rng.uniform(size=(n, n)) < density
    if kind == "banded":
        i, j = np.indices((n, n))
        pat = np.abs(i - j) <= 2
    elif kind == "arrow":
        pat = np.zeros((n, n), bool)
        pat[:, -2:] = pat[-2:, :] = True
    w = np.where(pat, rng.normal(size=(n, n)), 0.0)
    w += np.diag(np.abs(w).sum(axis=1) + 1.0)  # diagonally dominant: no exchange needed
    perm = rng.permutation(n)
    return w[np.ix_(perm, perm)]


@pytest.mark.parametrize("n, density, kind", [(1, 1.0, "random"), (7, 0.3, "random"), (30, 0.1, "random"),
                                              (40, 0.0, "random"), (25, 0.0, "banded"), (20, 0.0, "arrow")])
def test_solves_equal_numpy_both_ways_and_the_factors_rebuild_the_matrix(n, density, kind):
    rng = np.random.default_rng(n)
    w = _random_sparse(rng, n, density, kind)
    p = sparselu.plan(w != 0)
    factors = sparselu.factor(p, jnp.asarray(w))
    assert bool(factors.ok)
    vals = np.asarray(factors.vals)[:-1]
    # L U rebuilt from the stored entries equals W in the plan's order.
    s = sparselu.symbolic_fill((w != 0)[np.ix_(p.order, p.order)])
    rows, cols = np.nonzero(s)
    lu = np.zeros((n, n))
    lu[rows, cols] = vals
    lower, upper = np.tril(lu, -1) + np.eye(n), np.triu(lu)
    np.testing.assert_allclose(lower @ upper, w[np.ix_(p.order, p.order)], rtol=0, atol=1e-12 * np.abs(w).max())
    b = rng.normal(size=n)
    for trans, m in ((0, w), (1, w.T)):
        x = np.asarray(sparselu.solve(p, factors, jnp.asarray(b), trans=trans))
        np.testing.assert_allclose(x, np.linalg.solve(m, b), rtol=1e-12, atol=1e-14)


def test_a_factorisation_that_needs_a_row_exchange_is_refused_and_stays_finite():
    w = np.array([[0.0, 2.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 3.0]])  # a zero pivot in any order
    p = sparselu.plan(w != 0)
    factors = sparselu.factor(p, jnp.asarray(w))
    assert not bool(factors.ok)
    assert np.all(np.isfinite(np.asarray(sparselu.solve(p, factors, jnp.ones(3)))))
    # A tiny pivot with large entries beside it: elimination without exchange loses the solve.
    w = np.array([[1e-13, 1.0], [1.0, 1.0]])
    assert not bool(sparselu.factor(sparselu.plan(w != 0), jnp.asarray(w)).ok)


@pytest.fixture(scope="module", params=[0, 1], ids=["rig", "active-active"])
def plant(request):
    """A plant's name, its scaled state at equilibrium, its Jacobian (jitted, vmapped) and its pattern."""
    from test_sparsity import _cases, _plant

    name, system, params, inputs = _cases()[request.param]
    g, x0, args = _plant(system, params, inputs)
    n = x0.size - 1

    def f(z):
        return g(jnp.concatenate([z, jnp.full((1,), 0.01)]), args)

    pat = sparsity.pattern(g, x0, args)[:, :n]
    return name, x0[:n], jax.jit(jax.vmap(jax.jacfwd(f))), pat


def test_the_plants_w_is_factorised_and_solved_as_numpy_does_over_the_step_sizes(plant):
    """At 30 random states far from equilibrium and h from 1 us to 10 ms: every factorisation passes
    its check and solves W x = b and W^T x = b as numpy's dense LU does (measured: 3.7e-14 relative on
    the rig, 4.9e-15 on the active-active plant)."""
    name, z0, jac, pat = plant
    n = z0.size
    rng = np.random.default_rng(0)
    zs = z0 * (1 + 0.3 * rng.uniform(-1, 1, (30, n))) + 0.05 * rng.normal(size=(30, n))
    js = np.asarray(jac(jnp.asarray(zs)))
    p = sparselu.plan_for(pat)
    ws = np.concatenate([np.eye(n) / (h * GAMMA) - js for h in (1e-6, 1e-5, 1e-4, 1e-3, 1e-2)])
    bs = rng.normal(size=(ws.shape[0], n))
    factors = jax.jit(jax.vmap(lambda w: sparselu.factor(p, w)))(jnp.asarray(ws))
    assert bool(jnp.all(factors.ok))
    for trans in (0, 1):
        xs = np.asarray(jax.vmap(lambda f, b: sparselu.solve(p, f, b, trans))(factors, jnp.asarray(bs)))
        ref = np.linalg.solve(np.swapaxes(ws, 1, 2) if trans else ws, bs[..., None])[..., 0]
        err = np.max(np.abs(xs - ref), axis=1) / np.max(np.abs(ref), axis=1)
        print(f"{name}, trans {trans}: worst relative error {err.max():.2e} over {len(err)} matrices")
        assert err.max() < 1e-12, f"{name}: worst relative error {err.max():.2e}"


def test_the_plants_lu_fills_in_little_and_takes_few_levels(plant):
    """What makes it cheap: few stored entries beyond the pattern, and few levels (array operations)."""
    name, z0, jac, pat = plant
    n = z0.size
    p = sparselu.plan_for(pat)
    sym = (pat | pat.T | np.eye(n, dtype=bool)).sum()
    lu_levels, solve_levels = p.n_ops
    print(f"{name}: n {n}, symmetrised pattern {sym}, stored {p.nnz}, levels: LU {lu_levels}, solve {solve_levels}")
    assert p.nnz <= 1.3 * sym  # measured: 462 of 430 (active-active), 221 of 217 (rig)
    assert lu_levels <= n / 3 and solve_levels <= 0.6 * n  # measured: 16, 32 of 76; 11, 22 of 39


def test_a_rosenbrock_step_whose_factorisation_is_refused_has_an_infinite_error():
    """y' = A y with A's first diagonal entry 1 / (h gamma): W's first pivot is zero at that h. The
    sparse step reports an infinite error (the controller rejects it); the dense LU's step is finite."""
    h = 1e-3
    a = jnp.array([[1.0 / (h * GAMMA), 5.0], [-5.0, -2.0]])
    term = diffrax.ODETerm(lambda t, y, args: a @ y)
    y0 = jnp.array([1.0, 0.5])
    _, err, *_ = Ros34pw2(sparse=True).step(term, 0.0, h, y0, None, None, False)
    assert bool(jnp.all(jnp.isinf(err)))
    y1, err_dense, *_ = Ros34pw2().step(term, 0.0, h, y0, None, None, False)
    assert bool(jnp.all(jnp.isfinite(err_dense)) & jnp.all(jnp.isfinite(y1)))


def test_a_batch_whose_every_factorisation_is_refused_reports_failure_not_numbers(monkeypatch):
    """With the probe's tolerance below zero every factorisation is refused: every step is rejected, so
    the vmapped solve ends on its step budget and says so (ok False), instead of returning numbers."""
    import equinox as eqx
    from test_sparsity import _cases

    from fcsjax.solve.simulate import SolverConfig, simulate_arrays

    monkeypatch.setattr(sparselu, "PROBE_TOL", -1.0)
    name, system, params, inputs = _cases()[0]
    ts = jnp.linspace(0.0, 0.01, 11)
    k = jnp.asarray([1.0, 1.1]) * params.actuator.fluid.bulk_modulus
    config = SolverConfig(batched=True, max_steps=50)

    def one(b):
        tr = simulate_arrays(system, eqx.tree_at(lambda q: q.actuator.fluid.bulk_modulus, params, b), inputs, ts,
                             None, config)
        return tr.ok, tr.result, tr.num_steps

    ok, result, steps = jax.jit(jax.vmap(one))(k)
    assert not bool(jnp.any(ok))
    assert bool(jnp.all(result == diffrax.RESULTS.max_steps_reached)), [diffrax.RESULTS[r] for r in result]
