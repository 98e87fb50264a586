"""How fcsjax compiles: the XLA options of its programs (:func:`jit`), JAX's persistent compilation
cache, and error checks traced so that the commands' programs can be cached.

Compiled code is kept in ``$FCSJAX_CACHE_DIR`` or ``~/.cache/fcsjax/jax`` (an empty
``FCSJAX_CACHE_DIR=`` turns it off), so that running the same structure again does not compile again.

What an entry is keyed on (JAX's persistent cache): a hash of the program as lowered (its StableHLO:
the traced computation with every array's shape and dtype and every value baked in as a constant),
the compile options (:data:`COMPILER_OPTIONS` among them), the devices it runs on (platform, kind,
count) and the jaxlib / XLA version. So a run whose inputs differ only in values passed as arrays (a
parameter set, a tolerance set's draws, a record's samples) hits the entry of a run of the same
structure; a different record length, channel set, chunk size, number of line modes or solver
option, another fcsjax or JAX version, or another device count compiles anew. Every process of
``fcsjax montecarlo --processes P`` is a single-process JAX on one CPU device with the same key.

Beside it, in ``traced/``, each command keeps its top-level programs as traced (:func:`traced_program`:
the StableHLO that ``jax.export`` writes, with the output's tree), so that a second run neither traces
nor compiles them (the example fit's second run: 48.8 s before, 24.9 s after, docs/benchmarks.md).
What such an entry is keyed on: a hash of
every source file of fcsjax and ``identification`` and of the versions of JAX, jaxlib, equinox,
diffrax, lineax, optimistix, numpy and scipy (:func:`code_fingerprint`), the function's name (a Monte Carlo program: its key), JAX's
settings that change a trace (64-bit floats, matmul precision, promotion rules, debug checks), the
backend and its device count, the compiler options, every non-array argument pickled whole (each
option and Python number) and every array argument's shape, dtype, weak type and sharding. A program whose
arguments cannot be pickled, a closure, or one that JAX cannot export is not kept and is traced as
usual. A kept program is read back with pickle: the cache folder is as trusted as the code. The key
is the source, not the live objects: a monkeypatch of a function inside a kept program is not seen
by a later run from the same folder (as ``jax.jit``'s in-memory trace cache does not see one after
its first trace); a test that patches the inside of a program runs its command with
``FCSJAX_CACHE_DIR=`` or a folder of its own.
"""

from __future__ import annotations

import contextlib
import functools
import os
import sys
from pathlib import Path

PROG = "fcsjax"

# XLA's options for fcsjax's forward programs (simulate, the closed loop, the Monte Carlo's chunk).
# "xla_cpu_use_fusion_emitters": False has XLA's CPU backend emit its fused loops with the older
# elemental emitters instead of the MLIR fusion emitters. Measured (2026-12-21, same process, same
# lowered program, min of interleaved runs): the paper's closed loop compiled in 7.8-8.7 s against
# 13.9-15.1 s, running 362.8 against 361.4 ms; the peer benchmark's rig forward run in 7.9-9.1 s against
# 11.3-13.3 s, running 54.1 against 52.4 ms; results equal to 2e-14 rad and 4e-10 m. Not used for the
# derivative programs (the fits, the test design, multiple shooting): the rig's 3-column Jacobian
# compiled in 15.4 against 18.6 s but ran 132.2 against 121.1 ms, and the example fit took as long in
# all (123.1 against 122.4 s). It names a CPU option; other backends ignore it.
COMPILER_OPTIONS = {"xla_cpu_use_fusion_emitters": False}

_options = None


def compiler_options() -> dict:
    """:data:`COMPILER_OPTIONS`, or ``{}`` where this jaxlib does not know one of them (checked once, by
    compiling a trivial program: an unknown option is an error at compile time)."""
    global _options
    if _options is None:
        import jax
        import jax.numpy as jnp

        try:
            jax.jit(lambda: jnp.zeros(())).lower().compile(compiler_options=COMPILER_OPTIONS)
            _options = dict(COMPILER_OPTIONS)
        except Exception:  # noqa: BLE001  (jaxlib raises its own runtime error for an unknown option)
            _options = {}
    return _options


def jit(fun=None, *, xla_options: bool = True, **jitkwargs):
    """``equinox.filter_jit(fun, **jitkwargs)``, compiled with :func:`compiler_options` where it is the
    outermost program (``xla_options=False``: without them, as the derivative programs are); a
    decorator too.

    JAX accepts compiler options only on a top-level ``jit``, so a call with traced arguments (inside
    another ``jit``, ``vmap`` or ``grad``) goes to the plain ``filter_jit`` and is traced into its caller
    as usual; so does a call that JAX refuses for being nested although no argument is traced. The
    options are looked up at the first call, not at import, so that importing fcsjax starts no JAX
    backend (``fcsjax._host_device_threads`` must run first).

    Inside a command (the compilation cache on, the error checks cacheable) a top-level call's traced
    program is kept on disk too (:func:`traced_program`), so that a second run of the same structure
    neither traces nor compiles it again."""
    if fun is None:
        return functools.partial(jit, xla_options=xla_options, **jitkwargs)
    import equinox as eqx

    plain = eqx.filter_jit(fun, **jitkwargs)
    top = None
    programs = kept_store()  # key -> (compiled, output tree, static outputs), or None: not kept

    @functools.wraps(fun)
    def call(*args, **kwargs):
        nonlocal top
        import jax

        if any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves((args, kwargs))):
            return plain(*args, **kwargs)
        options = compiler_options() if xla_options else {}
        if not jitkwargs and traced_folder() is not None:
            kept = traced_program(fun, args, kwargs, options, programs)
            if kept is not None:
                return kept
        if top is None:
            top = eqx.filter_jit(fun, compiler_options=options, **jitkwargs) if options else plain
        try:
            return top(*args, **kwargs)
        except ValueError as e:
            if "compiler_options" not in str(e):
                raise
            return plain(*args, **kwargs)

    return call


# --------------------------------------------------------------------------------------------------
# Traced programs kept on disk beside the compiled ones
# --------------------------------------------------------------------------------------------------

TRACED_FORMAT = 1
"""The layout of a kept traced program (its file's ``format``); another is traced afresh."""

TRACED_STATS = {"loaded": 0, "exported": 0, "not_kept": 0}
"""How this process's top-level programs were had: read from disk, traced and written, or traced
without being kept (the program could not be exported; it runs as a plain ``filter_jit``)."""

_checks_cacheable = 0  # > 0 inside cacheable_error_checks (where it patched equinox)
_KEPT: list[dict] = []  # every jit's compiled kept programs in this process


def kept_store() -> dict:
    """A new store for :func:`traced_program`'s compiled programs, emptied by :func:`clear_kept_programs`."""
    store = {}
    _KEPT.append(store)
    return store


def clear_kept_programs() -> None:
    """Drop this process's compiled kept programs (as ``jax.clear_caches`` drops JAX's own); the files
    stay."""
    for programs in _KEPT:
        programs.clear()


def traced_folder() -> Path | None:
    """Where traced programs are kept: ``traced/`` in the compilation cache's folder, while that cache
    is on (:func:`enable_compilation_cache`) and the runtime checks are cacheable
    (:func:`cacheable_error_checks`), as inside every command; None elsewhere (a library user's own
    process keeps JAX's behaviour)."""
    import jax

    d = cache_dir()
    if d is None or not _checks_cacheable or jax.config.jax_compilation_cache_dir != d or jax.config.jax_disable_jit:
        return None
    return Path(d) / "traced"


_PACKAGES = ("fcsjax", "identification")
_DISTRIBUTIONS = ("jax", "jaxlib", "equinox", "diffrax", "lineax", "optimistix", "numpy", "scipy")
_SETTINGS = ("jax_enable_x64", "jax_default_matmul_precision", "jax_numpy_dtype_promotion", "jax_numpy_rank_promotion",
             "jax_enable_checks", "jax_debug_nans", "jax_debug_infs", "jax_default_prng_impl")


@functools.cache
def code_fingerprint() -> str:
    """A hash of every source file of fcsjax and ``identification`` and of the versions of JAX and the
    libraries traced into fcsjax's programs: any change to either traces every program afresh."""
    import hashlib
    from importlib import metadata

    h = hashlib.sha256()
    root = Path(__file__).resolve().parents[2]
    for pkg in _PACKAGES:
        for path in sorted((root / pkg).rglob("*.py")):
            h.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes() + b"\0")
    for dist in _DISTRIBUTIONS:
        try:
            h.update(f"{dist}={metadata.version(dist)};".encode())
        except metadata.PackageNotFoundError:
            h.update(f"{dist}=-;".encode())
    return h.hexdigest()


def _program_key(fun, static, treedef, leaves, options, identity=None) -> str | None:
    """The key of a traced program: the code (:func:`code_fingerprint`), the function's name, JAX's
    settings that change a trace, the device kind and count, the compiler options, every non-array
    argument (pickled whole: each option, each Python number) and the argument tree with every array's
    shape, dtype and weak type. None where an argument cannot be pickled, the function is a closure
    (its captured values are not arguments) or lies outside fcsjax and ``identification`` (whose
    source the fingerprint covers): such a program is not kept."""
    import hashlib
    import pickle

    import jax

    if identity is None:
        if getattr(fun, "__closure__", None) or "<" in fun.__qualname__:  # a closure, a lambda, a local function
            return None
        if fun.__module__.split(".")[0] not in _PACKAGES:  # code the fingerprint does not cover
            return None
        identity = f"{fun.__module__}.{fun.__qualname__}"
    try:
        pickled = pickle.dumps((identity, static), protocol=4)
    except Exception:  # noqa: BLE001 - whatever pickle raises, the program is simply not kept
        return None
    h = hashlib.sha256()
    h.update(code_fingerprint().encode())
    h.update(repr(tuple(getattr(jax.config, n, None) for n in _SETTINGS)).encode())
    h.update(f"{jax.default_backend()}:{jax.local_device_count()}:{sorted(options.items())}".encode())
    h.update(str(treedef).encode() + pickled)
    for x in leaves:
        h.update(f"{tuple(x.shape)}:{x.dtype}:{_weak(x)}:{_sharding(x)};".encode())
    return h.hexdigest()


def _weak(x) -> bool:
    return bool(getattr(getattr(x, "aval", None), "weak_type", False))


def _sharding(x):
    """A JAX array's sharding where it spans several devices (part of the program), else None."""
    sharding = getattr(x, "sharding", None)
    return sharding if sharding is not None and len(sharding.device_set) > 1 else None


def traced_program(fun, args, kwargs, options: dict, programs: dict, identity=None):
    """``fun(*args, **kwargs)`` run by its program as kept on disk (:func:`traced_folder`), traced,
    exported (``jax.export``) and written there at its first call; None where it is not kept (the
    caller then runs it as a plain ``filter_jit``). The kept program is the one JAX would compile: its
    StableHLO as traced, with its output tree and its non-array outputs; compiling it again goes to
    the compilation cache. ``programs`` holds this process's compiled programs by key. ``identity``
    (picklable), where given, names the program in place of ``fun``'s own name, for a ``fun`` built
    by a function of fcsjax whose arguments ``identity`` holds (a closure over them): the caller
    vouches that the identity determines the function. Array arguments keep their sharding."""

    import equinox as eqx
    import jax

    dyn, static = eqx.partition((args, kwargs), eqx.is_array)
    leaves, treedef = jax.tree.flatten(dyn)
    key = _program_key(fun, static, treedef, leaves, options, identity)
    if key is None:
        return None
    if key not in programs:
        programs[key] = _kept_program(fun, static, treedef, leaves, options, traced_folder() / f"{key}.pkl")
    kept = programs[key]
    if kept is None:
        return None
    compiled, out_tree, out_static = kept
    return eqx.combine(jax.tree.unflatten(out_tree, compiled(*leaves)), out_static)


def _kept_program(fun, static, treedef, leaves, options, path: Path):
    """``(compiled, output tree, static outputs)`` of the program in ``path``, exported there first
    where it is missing or unreadable; None where it cannot be exported."""
    import pickle

    import equinox as eqx
    import jax

    exported = None
    try:
        entry = pickle.loads(path.read_bytes())
        if entry.get("format") == TRACED_FORMAT:
            exported, (positions, out_static) = jax.export.deserialize(entry["exported"]), entry["out"]
    except Exception:  # noqa: BLE001 - missing, partly written by an older layout, unreadable: trace afresh
        exported = None
    if exported is None:
        box = {}

        def flat(*lv):
            a, kw = eqx.combine(jax.tree.unflatten(treedef, lv), static)
            out_dyn, out_static = eqx.partition(fun(*a, **kw), eqx.is_array)
            out_leaves, out_tree = jax.tree.flatten(out_dyn)
            # the output tree as the tree of its leaves' positions: a tree definition itself does not
            # survive pickling (equinox's sentinels in its nodes come back as other objects)
            box["out"] = (jax.tree.unflatten(out_tree, range(len(out_leaves))), out_static)
            return tuple(out_leaves)

        specs = [jax.ShapeDtypeStruct(x.shape, x.dtype, weak_type=_weak(x), sharding=_sharding(x)) for x in leaves]
        try:
            exported = jax.export.export(jax.jit(flat))(*specs)
            blob = pickle.dumps({"format": TRACED_FORMAT, "exported": exported.serialize(), "out": box["out"]},
                                protocol=4)
        except Exception:  # noqa: BLE001 - a program JAX cannot export (a host callback, say) is not kept
            TRACED_STATS["not_kept"] += 1
            return None
        positions, out_static = box["out"]
        _write_atomically(path, blob)
        TRACED_STATS["exported"] += 1
    else:
        TRACED_STATS["loaded"] += 1
    order, out_tree = jax.tree.flatten(positions)
    if order != list(range(len(order))):
        return None
    lowered = jax.jit(exported.call).lower(*leaves)
    compiled = lowered.compile(compiler_options=options) if options else lowered.compile()
    return compiled, out_tree, out_static


def _write_atomically(path: Path, blob: bytes) -> None:
    """``blob`` to ``path`` by a rename (several processes may write the same entry); a folder that
    cannot be written leaves the program unkept on disk, not the run failed."""
    import tempfile

    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
        with os.fdopen(fd, "wb") as f:
            f.write(blob)
        os.replace(tmp, path)
    except OSError:
        pass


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
    global _nan_on_error_jit, _checks_cacheable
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
    _checks_cacheable += 1
    try:
        yield
    finally:
        _checks_cacheable -= 1
        _errors.branched_error_if_impl_jit = original
