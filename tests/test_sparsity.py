"""The structural Jacobian pattern read off a jaxpr, the column colouring, and the compressed jacfwd
(fcsjax.solve.sparsity), against hand-derived patterns and against jax.jacfwd on the plant."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

from fcsjax.solve import sparsity
from fcsjax.solve.simulate import equilibrium, prepared, scaled_field


def _toy(x):
    """Seven outputs of eight inputs, one per rule of the interpreter."""
    a = x[0] * x[1]  # elementwise
    b = jnp.where(x[2] > 0.0, x[3], 2.0)  # select_n: the predicate's x[2] has no tangent
    c = jnp.sum(x[4:6] ** 2)  # a slice and a reduction
    d = jax.jit(lambda u: jnp.sin(u) + 1.0)(x[6])  # a call
    e = jax.nn.softplus(x[7])  # custom_jvp
    f = jnp.floor(x[0]) + jnp.sign(x[1])  # zero tangent
    g = jax.lax.cond(x[0] > 0.0, lambda u: u[0], lambda u: u[1], x[6:8])  # union over the branches
    return jnp.concatenate([jnp.stack([a, b, c]), jnp.reshape(d, (1,)), jnp.stack([e, f, g])])


TOY = np.zeros((7, 8), bool)
for row, cols in enumerate([(0, 1), (3,), (4, 5), (6,), (7,), (), (6, 7)]):
    TOY[row, list(cols)] = True


def test_pattern_of_a_function_with_every_rule_is_the_hand_derived_one():
    pat = sparsity.pattern(lambda x: _toy(x), jnp.ones(8))
    np.testing.assert_array_equal(pat, TOY)


def test_padding_clipping_and_an_optimisation_barrier_keep_elements_apart():
    def f(x):
        a, b = jax.lax.optimization_barrier((x[:2] * 2.0, x[2:] + 1.0))
        padded = jnp.pad(jnp.concatenate([a, b])[:2], (1, 1), constant_values=2.0)  # [2, x0, x1, 2]
        return jnp.clip(x, 0.0, 1.0) * padded

    expected = np.array([[1, 0, 0, 0], [1, 1, 0, 0], [0, 1, 1, 0], [0, 0, 0, 1]], bool)
    np.testing.assert_array_equal(sparsity.pattern(f, jnp.ones(4)), expected)


def test_an_unknown_primitive_is_taken_conservatively():
    # cumsum has no rule: each output depends on every input of the equation (here x[0:3]), never fewer.
    pat = sparsity.pattern(lambda x: jnp.concatenate([jnp.cumsum(x[:3]), x[3:] * 2.0]), jnp.ones(5))
    expected = np.zeros((5, 5), bool)
    expected[:3, :3] = True
    expected[3, 3] = expected[4, 4] = True
    np.testing.assert_array_equal(pat, expected)


def test_extra_arguments_carry_no_dependence():
    pat = sparsity.pattern(lambda x, p: x * p[0] + p[1], jnp.ones(3), jnp.ones(2))
    np.testing.assert_array_equal(pat, np.eye(3, dtype=bool))


@pytest.mark.parametrize("seed", range(5))
def test_the_colouring_never_puts_two_columns_that_share_a_row_together(seed):
    rng = np.random.default_rng(seed)
    pat = rng.uniform(size=(30, 40)) < 0.1
    colours = sparsity.colour_columns(pat)
    for c in range(colours.max() + 1):
        assert pat[:, colours == c].sum(axis=1).max(initial=0) <= 1
    assert colours.max() + 1 >= pat.sum(axis=1).max()  # no colouring beats the densest row


def test_compressed_jacfwd_equals_jacfwd_on_a_dense_and_a_sparse_function():
    x = jnp.linspace(0.3, 1.1, 8)
    np.testing.assert_array_equal(np.asarray(sparsity.jacfwd(_toy, x)), np.asarray(jax.jacfwd(_toy)(x)))
    dense = lambda v: jnp.sin(v) * jnp.sum(v)  # noqa: E731  every column in every row: plain jacfwd
    np.testing.assert_array_equal(np.asarray(sparsity.jacfwd(dense, x)), np.asarray(jax.jacfwd(dense)(x)))
    # With value=True, the function's value from the same pass, on either path.
    for fun in (_toy, dense):
        y, jac = sparsity.jacfwd(fun, x, value=True)
        np.testing.assert_allclose(np.asarray(y), np.asarray(fun(x)), rtol=1e-15, atol=0)
        np.testing.assert_array_equal(np.asarray(jac), np.asarray(jax.jacfwd(fun)(x)))


def _plant(system, params, inputs):
    plant = prepared(system, params)
    scale = plant.scales(params)
    y0, ok = equilibrium(system, params, inputs, 0.0)
    assert bool(ok)
    z0, unravel = ravel_pytree(jax.tree.map(jnp.divide, y0, scale))
    field = scaled_field(plant)
    n = z0.size

    def g(x, args):  # the W-method's (state, time) function
        return ravel_pytree(field(x[n], unravel(x[:n]), args))[0]

    return g, jnp.concatenate([z0, jnp.zeros(1)]), (params, inputs, scale)


def _cases():
    from fcsjax.physics import units
    from fcsjax.physics.params import as_arrays
    from fcsjax.physics.signals import Step
    from fcsjax.physics.system import Rig, RigInputs, RigParams
    from fcsjax.scenario import default_scenario

    rig = RigParams()
    rig = eqx.tree_at(lambda q: (q.actuator.supply.pressure, q.load.stiffness), rig, (3000 * units.PSI, 2e6))
    sc = default_scenario()
    return [("rig", Rig(), as_arrays(rig), as_arrays(RigInputs(current=Step(0.1, 0.004)))),
            ("active-active", sc.system, as_arrays(sc.params), as_arrays(sc.inputs))]


@pytest.mark.parametrize("case", _cases(), ids=lambda c: c[0])
def test_the_plants_pattern_holds_every_nonzero_of_its_jacobian_and_the_compressed_one_is_equal(case):
    """At 60 random states far from the equilibrium (pistons into their stops, valves shut and open,
    cavitating ports): no nonzero of jax.jacfwd outside the structural pattern, and the compressed
    Jacobian equal to it bit for bit, from at most a fifth of the tangents on the active-active plant."""
    name, system, params, inputs = case
    g, x0, args = _plant(system, params, inputs)
    n = x0.size
    pat = sparsity.pattern(g, x0, args)
    colours = sparsity.colour_columns(pat)
    dense = jax.jit(jax.jacfwd(g))
    compressed = jax.jit(lambda x, a: sparsity.jacfwd(g, x, a))
    rng = np.random.default_rng(7)
    seen = np.zeros_like(pat)
    for _ in range(60):
        x = x0 * (1.0 + 0.8 * rng.normal(size=n)) + 0.5 * rng.normal(size=n)
        x = x.at[n - 1].set(rng.uniform(0.0, 1.0))
        jd = np.asarray(dense(x, args))
        assert np.all(np.isfinite(jd))
        np.testing.assert_array_equal(np.asarray(compressed(x, args)), jd)
        seen |= jd != 0
    assert not np.any(seen & ~pat), f"{name}: nonzeros outside the pattern at {np.argwhere(seen & ~pat)[:5]}"
    assert pat.sum() <= 1.2 * seen.sum()  # structural, yet close to what the values show
    if name == "active-active":
        assert colours.max() + 1 <= n // 5


@pytest.mark.slow
def test_a_batch_solved_by_the_sparse_lu_agrees_with_one_dense_lu_per_sample():
    """SolverConfig(batched=True) factorises W by the sparse LU (fcsjax.solve.sparselu); a vmapped rig run
    over four parameter sets gives the same trajectories as LAPACK's LU to rounding. The steps may differ
    by a few: a solve rounded differently can tip a step's acceptance."""
    import dataclasses

    from fcsjax.solve.simulate import SolverConfig, simulate_arrays

    name, system, params, inputs = _cases()[0]
    ts = jnp.linspace(0.0, 0.2, 201)
    k = jnp.asarray([1.0, 1.1, 0.9, 1.2]) * params.actuator.fluid.bulk_modulus

    def run(config):
        def one(b):
            p = eqx.tree_at(lambda q: q.actuator.fluid.bulk_modulus, params, b)
            tr = simulate_arrays(system, p, inputs, ts, None, config)
            return tr.outputs["xp_1"], tr.num_steps

        return jax.jit(jax.vmap(one))(k)

    xp_lu, steps_lu = run(SolverConfig())
    xp_sp, steps_sp = run(dataclasses.replace(SolverConfig(), batched=True))
    print("steps, dense LU:", np.asarray(steps_lu), "sparse LU:", np.asarray(steps_sp),
          "largest difference / stroke:", float(jnp.max(jnp.abs(xp_sp - xp_lu)) / jnp.max(jnp.abs(xp_lu))))
    np.testing.assert_allclose(np.asarray(steps_sp), np.asarray(steps_lu), rtol=0.02)
    np.testing.assert_allclose(np.asarray(xp_sp), np.asarray(xp_lu), rtol=0, atol=1e-10 * float(jnp.max(jnp.abs(xp_lu))))


@pytest.mark.parametrize("method", [pytest.param("rodas3", marks=pytest.mark.slow), "ros34pw2"])
def test_a_vmapped_step_with_the_sparse_lu_equals_the_dense_lu_step(method):
    """One Rosenbrock step of the active-active plant, vmapped over four states, with W factorised by the
    sparse LU and by LAPACK's: the new states and error estimates agree to rounding."""
    import diffrax

    from fcsjax.solve.simulate import SolverConfig

    name, system, params, inputs = _cases()[1]
    g, x0, args = _plant(system, params, inputs)
    n = x0.size - 1
    term = diffrax.ODETerm(lambda t, z, a: g(jnp.concatenate([z, jnp.reshape(t, (1,))]), a))
    zs = x0[:n] * (1.0 + 0.05 * jnp.linspace(-1.0, 1.0, 4))[:, None]

    def step(sparse):
        solver = SolverConfig(solver=method, batched=sparse).make_solver()
        assert solver.sparse is sparse
        one = lambda z: solver.step(term, 0.01, 0.01 + 2e-4, z, args, None, False)[:2]  # noqa: E731
        return jax.jit(jax.vmap(one))(zs)

    (y_lu, e_lu), (y_bl, e_bl) = step(False), step(True)
    np.testing.assert_allclose(np.asarray(y_bl), np.asarray(y_lu), rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(np.asarray(e_bl), np.asarray(e_lu), rtol=1e-8, atol=1e-13)
