"""The process set-up of the commands: JAX's persistent compilation cache, and error checks traced so
that their programs can be cached.

Compiled code is kept in ``$FCSJAX_CACHE_DIR`` or ``~/.cache/fcsjax/jax`` (an empty
``FCSJAX_CACHE_DIR=`` turns it off), so that running the same structure again does not compile again.
"""

from __future__ import annotations

import contextlib
import os
import sys
from pathlib import Path

PROG = "fcsjax"


def cache_dir() -> str | None:
    """Where compiled code is cached: ``$FCSJAX_CACHE_DIR`` (empty: no cache) or ``~/.cache/fcsjax/jax``."""
    d = os.environ.get("FCSJAX_CACHE_DIR")
    if d is None:
        return str(Path.home() / ".cache" / "fcsjax" / "jax")
    return d or None


def enable_compilation_cache() -> str | None:
    """Turn on JAX's persistent compilation cache (call before the first compile); returns its folder.

    With several local devices too: the hang once seen here with a warm cache on two CPU host devices
    was XLA's thread pool deadlocking (see :mod:`fcsjax.montecarlo.programs`), which importing fcsjax
    now avoids: a small 2-device Monte Carlo ran from a warm cache in 38 s against 85 s cold (2026-12-21,
    beside a test run).
    """
    import jax

    d = cache_dir()
    if d is None:
        return None
    try:
        Path(d).mkdir(parents=True, exist_ok=True)
    except OSError as e:
        print(f"{PROG}: warning: compilation cache off, cannot create {d}: {e.strerror or e}", file=sys.stderr)
        return None
    jax.config.update("jax_compilation_cache_dir", d)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return d


def _nan_on_error(x, pred, index, msgs, *, on_error):
    from equinox import _errors

    return _errors.branched_error_if_impl(x, pred, index, msgs, on_error="nan" if on_error == "default" else on_error)


_nan_on_error_jit = None


@contextlib.contextmanager
def cacheable_error_checks():
    """Meanwhile, trace equinox's runtime checks as NaN-returning conds instead of host callbacks.

    With equinox's default ``EQX_ON_ERROR=raise`` every ``eqx.error_if`` inside diffrax/optimistix
    becomes a ``pure_callback``, and JAX does not write an executable with host callbacks to the
    persistent cache, so a command would compile anew on every run. Here a tripped check yields NaN
    instead (the callers check the outputs for NaN). The checks are traced by a separate jitted
    function, so that error checks traced elsewhere in the process keep raising. A user's own
    ``EQX_ON_ERROR`` is respected.

    This is the one place in fcsjax that touches a library's private module (``equinox._errors``):
    equinox's public switch, ``EQX_ON_ERROR``, is read once when equinox is imported and would turn
    the checks into NaNs for the whole process, a library user's own code included. Where equinox's
    layout differs, nothing is changed and the cache simply is not written.
    """
    global _nan_on_error_jit
    try:
        import equinox as eqx
        from equinox import _errors
    except ImportError:  # pragma: no cover
        _errors = None
    original = getattr(_errors, "branched_error_if_impl_jit", None)
    if original is None or not hasattr(_errors, "branched_error_if_impl") or "EQX_ON_ERROR" in os.environ:
        yield  # another equinox layout, or the user's choice: no change
        return
    if _nan_on_error_jit is None:
        _nan_on_error_jit = eqx.filter_jit(_nan_on_error)
    _errors.branched_error_if_impl_jit = _nan_on_error_jit
    try:
        yield
    finally:
        _errors.branched_error_if_impl_jit = original
