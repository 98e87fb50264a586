"""Jacobians by compressed forward mode: the structural sparsity of a function, read off its jaxpr.

The plant's Jacobian is sparse: with respect to the active-active surface's 76 states and the time,
389 structural nonzeros of 76 x 77 (361 nonzero in value at 100 random states), and its columns fall
into 15 groups that share no row. ``jax.jacfwd`` pushes one tangent per column (77); :func:`jacfwd`
pushes one per group and scatters the result back, the same matrix from a fifth of the tangents
(Curtis, Powell & Reid, J. Inst. Maths Applics 13 (1974) 117).

The pattern is *structural*, not sampled: :func:`pattern` runs an abstract interpreter over the
function's jaxpr that carries, for every element of every intermediate value, the set of inputs its
tangent can depend on. A pattern read off values at a few states would miss an entry that happens to
be zero there (a check valve shut, a hard stop not touched) and give a wrong Jacobian once it is not.
The rules, all exact or conservative (an entry may be kept that is always zero, never dropped):

- elementwise primitives: the union of their operands, broadcast; ``select_n`` the union of its cases
  (its predicate has no tangent); outputs of integer or boolean type, and of the piecewise-constant
  floor, ceil, round and sign, depend on nothing;
- primitives that only move elements (reshape, slice, squeeze, broadcast, concatenate, stack, split,
  transpose, pad, rev, expand_dims): evaluated on arrays of element numbers, so each output element
  takes the set of the element it came from;
- sums and extrema along axes: the union over the axes reduced;
- calls (``jit``, ``cond``): their bodies, interpreted in turn (``cond``: the union over its
  branches); a function with a custom derivative (``custom_jvp``, ``custom_vjp``) by its primal body,
  which assumes its derivative rule mixes no elements that the function itself keeps apart (true of a
  rule that is the function's derivative, as jax.nn's and fcsjax's smooth functions are);
- anything else (loops, gathers, matrix products): every output element depends on every input of
  the equation, which is safe and only makes the pattern denser.

:func:`jacfwd` falls back to plain ``jax.jacfwd`` where the grouping would not save a tangent.

The same pattern plans the sparse LU of W that the Rosenbrock solvers use in batches
(:mod:`fcsjax.solve.sparselu`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

# Primitives whose output element i depends only on element i of each operand (after broadcasting).
_ELEMENTWISE = frozenset("""
    abs acos acosh add asin asinh atan atan2 atanh cbrt clamp convert_element_type copy copy_p cos cosh
    digamma div erf erf_inv erfc exp exp2 expm1 imag integer_pow is_finite lgamma log log1p logistic max
    min mul neg nextafter pow real reduce_precision rem rsqrt sin sinh sqrt square sub tan tanh
    bessel_i0e bessel_i1e
""".split())
# Primitives that only move or copy elements: evaluated on element numbers.
_MOVE = frozenset("""
    reshape slice squeeze broadcast_in_dim concatenate stack split transpose pad rev expand_dims
""".split())
# Piecewise constant: their tangent is zero.
_ZERO = frozenset("floor ceil round sign".split())
_REDUCE = frozenset("reduce_sum reduce_max reduce_min reduce_prod".split())
_CALL_PARAMS = ("jaxpr", "call_jaxpr", "fun_jaxpr")


def _is_float(aval) -> bool:
    return jnp.issubdtype(aval.dtype, jnp.inexact)


def _none(aval, n):
    return np.zeros(tuple(aval.shape) + (n,), bool)


def _open(jaxpr):
    """The open jaxpr of a ClosedJaxpr or Jaxpr parameter (its constants carry no dependence)."""
    return jaxpr.jaxpr if hasattr(jaxpr, "consts") else jaxpr


def _interpret(jaxpr, in_deps, n):
    """The dependency arrays (shape + (n,), bool) of ``jaxpr``'s outputs given its inputs'."""
    env = {}

    def read(v):
        if hasattr(v, "val"):  # a Literal
            return _none(v.aval, n)
        return env[v]

    for v in jaxpr.constvars:
        env[v] = _none(v.aval, n)
    for v, d in zip(jaxpr.invars, in_deps):
        env[v] = d
    for eqn in jaxpr.eqns:
        ins = [read(v) for v in eqn.invars]
        outs = _rule(eqn, ins, n)
        for v, d in zip(eqn.outvars, outs):
            if _is_float(v.aval):
                env[v] = np.broadcast_to(d, tuple(v.aval.shape) + (n,))
            else:
                env[v] = _none(v.aval, n)
    return [read(v) for v in jaxpr.outvars]


def _union_all(eqn, ins, n):
    """Conservative: every output element depends on every input element of the equation."""
    acc = np.zeros(n, bool)
    for v, d in zip(eqn.invars, ins):
        if _is_float(v.aval):
            acc |= d.reshape(-1, n).any(axis=0)
    return [np.broadcast_to(acc, tuple(v.aval.shape) + (n,)) for v in eqn.outvars]


def _rule(eqn, ins, n):
    name = eqn.primitive.name
    outs = eqn.outvars
    if name in _ELEMENTWISE:
        shape = tuple(outs[0].aval.shape)
        acc = np.zeros(shape + (n,), bool)
        for v, d in zip(eqn.invars, ins):
            if _is_float(v.aval):
                acc = acc | np.broadcast_to(d, shape + (n,))
        return [acc]
    if name == "optimization_barrier":  # the identity on each of its operands
        return ins
    if name in _ZERO:
        return [_none(v.aval, n) for v in outs]
    if name == "select_n":  # the predicate (operand 0) has no tangent
        shape = tuple(outs[0].aval.shape)
        acc = np.zeros(shape + (n,), bool)
        for d in ins[1:]:
            acc = acc | np.broadcast_to(d, shape + (n,))
        return [acc]
    if name in _MOVE:
        return _move(eqn, ins, n)
    if name in _REDUCE:
        axes = tuple(eqn.params["axes"])
        return [ins[0].any(axis=axes)]
    if name in ("jit", "pjit", "closed_call", "core_call", "remat", "checkpoint", "custom_jvp_call",
                "custom_vjp_call", "custom_vjp_call_jaxpr"):
        for key in _CALL_PARAMS:
            if key in eqn.params:
                body = _open(eqn.params[key])
                # custom_vjp_call's operands may carry the residual function's constants first
                args = ins[len(ins) - len(body.invars):] if len(ins) >= len(body.invars) else ins
                if len(args) != len(body.invars):
                    break
                return _interpret(body, args, n)
        return _union_all(eqn, ins, n)
    if name == "cond":
        branches = eqn.params["branches"]
        args = ins[1:]  # operand 0 is the branch index
        result = None
        for br in branches:
            body = _open(br)
            res = _interpret(body, args, n)
            result = res if result is None else [a | b for a, b in zip(result, res)]
        return result
    return _union_all(eqn, ins, n)


def _np_move(name, params, xs):
    """The data-movement primitive ``name`` on numpy arrays ``xs`` (None where it has no rule here)."""
    p = params
    if name == "reshape":
        return [np.reshape(xs[0], p["new_sizes"])]
    if name == "slice":
        strides = p["strides"] or (1,) * len(p["start_indices"])
        return [xs[0][tuple(slice(a, b, c) for a, b, c in zip(p["start_indices"], p["limit_indices"], strides))]]
    if name == "squeeze":
        return [np.squeeze(xs[0], axis=tuple(p["dimensions"]))]
    if name == "expand_dims":
        return [np.expand_dims(xs[0], tuple(p["dimensions"]))]
    if name == "broadcast_in_dim":
        shape, dims = tuple(p["shape"]), tuple(p["broadcast_dimensions"])
        placed = [1] * len(shape)
        for d, size in zip(dims, xs[0].shape):
            placed[d] = size
        return [np.broadcast_to(xs[0].reshape(placed), shape)]
    if name == "concatenate":
        return [np.concatenate(xs, axis=p["dimension"])]
    if name == "stack":
        return [np.stack(xs, axis=p["axis"])]
    if name == "split":
        return np.split(xs[0], np.cumsum(p["sizes"])[:-1], axis=p["axis"])
    if name == "transpose":
        return [np.transpose(xs[0], p["permutation"])]
    if name == "rev":
        return [np.flip(xs[0], axis=tuple(p["dimensions"]))]
    return None


def _move(eqn, ins, n):
    """A data-movement primitive on element numbers (0: an element from no float input), so that each
    output element takes the dependencies of the input element it came from."""
    ids, offset, flat = [], 0, [np.zeros((1, n), bool)]  # row 0 of the table: "nothing"
    for v, d in zip(eqn.invars, ins):
        size = int(np.prod(v.aval.shape, dtype=int))
        ids.append(np.arange(1 + offset, 1 + offset + size, dtype=np.int64).reshape(v.aval.shape))
        flat.append(d.reshape(size, n) if _is_float(v.aval) else np.zeros((size, n), bool))
        offset += size
    out_ids = _np_move(eqn.primitive.name, eqn.params, ids)
    if out_ids is None:  # pad and anything without a numpy rule: the primitive itself, on the numbers
        with jax.ensure_compile_time_eval():
            out_ids = eqn.primitive.bind(*[jnp.asarray(i) for i in ids], **eqn.params)
        if not eqn.primitive.multiple_results:
            out_ids = [out_ids]
    table = np.concatenate(flat, axis=0)
    return [table[np.asarray(o)] for o in out_ids]


def pattern(fun, x, *args) -> np.ndarray:
    """The structural pattern of ``d fun(x, *args) / dx`` (``x`` and the output flat vectors), a
    boolean (m, n) array; ``args`` are only shapes here (they may be tracers or arrays)."""
    x = jax.ShapeDtypeStruct(jnp.shape(x), jnp.result_type(x))
    args = jax.tree.map(lambda a: jax.ShapeDtypeStruct(jnp.shape(a), jnp.result_type(a)), args)
    closed = jax.make_jaxpr(fun)(x, *args)
    n = x.shape[0]
    deps = [np.eye(n, dtype=bool)] + [_none(v.aval, n) for v in closed.jaxpr.invars[1:]]
    (out,) = _interpret(closed.jaxpr, deps, n)
    return np.asarray(out).reshape(-1, n)


def colour_columns(pat: np.ndarray) -> np.ndarray:
    """A colour per column such that no two columns of one colour share a row (greedy, densest
    columns first); the number of colours is at least the densest row's count of nonzeros."""
    m, n = pat.shape
    colours = -np.ones(n, int)
    rows_of = [np.flatnonzero(pat[:, j]) for j in range(n)]
    taken = np.zeros((m, n), bool)  # taken[i, c]: row i already has a column of colour c
    for j in np.argsort(-pat.sum(axis=0), kind="stable"):
        busy = taken[rows_of[j]].any(axis=0)
        c = int(np.argmin(busy))  # the first free colour (there is one: at most n colours)
        colours[j] = c
        taken[rows_of[j], c] = True
    return colours


def jacfwd(fun, x, *args, pat=None, value=False):
    """``jax.jacfwd(fun)(x, *args)`` (x and the output flat vectors) from one tangent per colour of
    :func:`colour_columns` on the structural :func:`pattern` (``pat``, if the caller has it); plain
    ``jax.jacfwd`` where that would not save a tangent. With ``value``, ``(fun(x, *args), jacobian)``
    from the same pass."""
    pat = pattern(fun, x, *args) if pat is None else pat
    n = pat.shape[1]
    colours = colour_columns(pat)
    k = int(colours.max()) + 1 if n else 0
    if k >= n:
        jac, y = jax.jacfwd(lambda v: (fun(v, *args),) * 2, has_aux=True)(x)
        return (y, jac) if value else jac
    seeds = jnp.asarray(np.eye(k)[colours].T, dtype=jnp.result_type(x))  # (k, n): seed c has 1 at columns of colour c
    # (k, m); the value is the same for every seed, unbatched
    y, compressed = jax.vmap(lambda s: jax.jvp(lambda v: fun(v, *args), (x,), (s,)), out_axes=(None, 0))(seeds)
    jac = jnp.where(jnp.asarray(pat), compressed[jnp.asarray(colours)].T, jnp.zeros((), compressed.dtype))
    return (y, jac) if value else jac
