"""Traced programs kept on disk beside the compiled ones (fcsjax.files.cache.traced_program): inside a
command a top-level program is traced once per structure and code; a second process, or this one
after its caches are dropped, loads it instead of tracing, and gets the same numbers to the bit."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fcsjax
from fcsjax.files import cache
from fcsjax.physics.params import as_arrays
from fcsjax.solve.simulate import simulate_arrays


@pytest.fixture
def command_cache(tmp_path, monkeypatch):
    """As inside a command: the compilation cache on in ``tmp_path``, the error checks cacheable; JAX's
    settings and this process's kept programs restored afterwards."""
    from jax.experimental.compilation_cache import compilation_cache

    names = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
             "jax_persistent_cache_min_entry_size_bytes")
    saved = {n: getattr(jax.config, n) for n in names}
    monkeypatch.setenv("FCSJAX_CACHE_DIR", str(tmp_path))
    cache.enable_compilation_cache()
    try:
        with cache.cacheable_error_checks():
            yield tmp_path / "traced"
    finally:
        cache.clear_kept_programs()
        for n, v in saved.items():
            jax.config.update(n, v)
        compilation_cache.reset_cache()


def _run(n=200, rtol=1e-6):
    """The test rig's step response: its outputs at ``n`` samples, solved at ``rtol``."""
    config = dataclasses.replace(fcsjax.SolverConfig(), rtol=rtol)
    inputs = fcsjax.RigInputs(current=fcsjax.Step(time=0.002, after=1e-3))
    tr = simulate_arrays(fcsjax.Rig(), as_arrays(fcsjax.RigParams()), as_arrays(inputs), jnp.linspace(0.0, 0.02, n),
                         None, config)
    return {k: np.asarray(v) for k, v in tr.outputs.items()}, bool(tr.ok)


def _counts():
    return dict(cache.TRACED_STATS)


def test_a_program_is_kept_once_per_structure_and_loaded_to_the_bit(command_cache):
    """Kept at its first call; read back (this process's programs dropped, as a second process has
    none) equal to the bit, and equal to the plain path's; another record length and another solver
    option each another entry; an unreadable entry traced and written afresh. (One test: each case
    compiles the rig's program.)"""
    before = _counts()
    first, ok = _run()
    assert ok and _counts()["exported"] == before["exported"] + 1
    (path,) = command_cache.glob("*.pkl")

    cache.clear_kept_programs()  # as a second process would
    jax.clear_caches()
    again, _ = _run()
    assert _counts()["loaded"] == before["loaded"] + 1 and _counts()["exported"] == before["exported"] + 1
    for k in first:
        np.testing.assert_array_equal(again[k], first[k], err_msg=k)

    saved = cache._checks_cacheable
    try:
        cache._checks_cacheable = 0  # outside a command: JAX's own path
        assert cache.traced_folder() is None
        plain, _ = _run()
    finally:
        cache._checks_cacheable = saved
    for k in first:
        np.testing.assert_array_equal(plain[k], first[k], err_msg=k)

    _run(n=300)  # another record length: another program
    _run(rtol=1e-7)  # another solver option (a static argument): another program
    assert len(list(command_cache.glob("*.pkl"))) == 3 and _counts()["exported"] == before["exported"] + 3

    path.write_bytes(b"not a program")
    cache.clear_kept_programs()
    _run()
    assert _counts()["exported"] == before["exported"] + 4 and path.read_bytes() != b"not a program"


def test_what_is_not_kept():
    """Closures, lambdas and code outside the two packages (which the fingerprint does not cover)
    have no key; nor has an argument that cannot be pickled."""
    leaves, treedef = jax.tree.flatten(((jnp.zeros(2),), {}))
    x = 2.0

    def local(a):
        return a * x

    assert cache._program_key(local, None, treedef, leaves, {}) is None
    assert cache._program_key(lambda a: a, None, treedef, leaves, {}) is None
    assert cache._program_key(np.sum, None, treedef, leaves, {}) is None
    assert cache._program_key(simulate_arrays.__wrapped__, ((None,), {"f": lambda: 0}), treedef, leaves, {}) is None
    key = cache._program_key(simulate_arrays.__wrapped__, ((None,), {}), treedef, leaves, {})
    assert key is not None and key != cache._program_key(simulate_arrays.__wrapped__, ((None,), {"n": 3}),
                                                         treedef, leaves, {})
