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
