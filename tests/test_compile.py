"""fcsjax.files.cache.jit: fcsjax's XLA options on its outermost programs only, since JAX refuses them on a
nested jit; every way of calling it gives the plain function's values."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from fcsjax.files import cache


@cache.jit
def _f(x, n: int = 2):
    return jnp.sin(x) * n


def test_the_options_are_known_to_this_jaxlib():
    """The probe keeps the options (they are what the forward programs' compile times were measured
    with); where a jaxlib dropped one, this is where it shows."""
    assert cache.compiler_options() == cache.COMPILER_OPTIONS


def test_jit_with_options_is_callable_every_way():
    """Top level (options), inside jit with a traced and with an untraced argument (plain, nested),
    under vmap and grad: the values of the plain function, static arguments included."""
    x = jnp.asarray(0.7)
    expected = 3 * np.sin(0.7)
    np.testing.assert_allclose(float(_f(x, 3)), expected, rtol=1e-15)
    np.testing.assert_allclose(float(jax.jit(lambda y: _f(y, 3))(x)), expected, rtol=1e-15)
    np.testing.assert_allclose(np.asarray(jax.jit(lambda: _f(jnp.full(2, 0.7), 3))()), [expected] * 2, rtol=1e-15)
    np.testing.assert_allclose(np.asarray(jax.vmap(lambda y: _f(y, 3))(jnp.full(3, 0.7))), [expected] * 3,
                               rtol=1e-15)
    np.testing.assert_allclose(float(jax.grad(lambda y: _f(y, 3))(x)), 3 * np.cos(0.7), rtol=1e-15)
