"""JAX -> CasADi: a function traced by JAX rebuilt in ``casadi.SX`` by interpreting its jaxpr, over
numpy object arrays of SX scalars (:func:`to_casadi`), so that a CasADi integrator (CVODES) or
optimiser runs exactly the model fcsjax does. The peer benchmark (benchmarks/peers.py) transcribes
the rig's scaled vector field with it; tests/test_peers.py checks the transcription and its
Jacobian against JAX's. Needs casadi (the project's ``bench`` extra), imported on first use.

Handled: the elementwise, comparison and logic primitives, ``select_n``, ``clamp``, the shape
primitives, ``dot_general``, the reductions, fixed-length loops (``scan``, unrolled), and call-like
primitives (``jit``, ``closed_call``, ``remat``, the custom-derivative calls by their primal
computation). Any other primitive is refused by name.
"""

from __future__ import annotations

import jax
import numpy as np
from jax.extend.core import Literal


def _ca():
    import casadi

    return casadi


def _obj(shape, elems):
    """An object array of ``shape`` holding ``elems`` (assigned one by one: numpy would try to iterate SX)."""
    out = np.empty(int(np.prod(shape, dtype=int)), dtype=object)
    for k, e in enumerate(elems):
        out[k] = e
    return out.reshape(shape)


def _const(value):
    """A numeric constant (numpy or JAX array, Python number) as an object array of SX constants."""
    ca = _ca()
    v = np.asarray(value)
    return _obj(v.shape, [ca.SX(float(x)) for x in v.reshape(-1)])


def _elementwise(fn, *args):
    args = np.broadcast_arrays(*args)
    flat = [a.reshape(-1) for a in args]
    return _obj(args[0].shape, [fn(*xs) for xs in zip(*flat)])


def _reduce(fn, x, axes):
    axes = tuple(axes)
    keep = [d for d in range(x.ndim) if d not in axes]
    moved = np.transpose(x, keep + list(axes))
    out_shape = moved.shape[: len(keep)]
    rows = moved.reshape(int(np.prod(out_shape, dtype=int)), -1)
    vals = []
    for r in rows:
        acc = r[0]
        for e in r[1:]:
            acc = fn(acc, e)
        vals.append(acc)
    return _obj(out_shape, vals)


def _select_n(pred, *cases):
    ca = _ca()

    def pick(p, *cs):
        # select_n(p, c0, c1, ...) is c_p; for a boolean p, c0 where False and c1 where True.
        out = cs[-1]
        for k in range(len(cs) - 2, -1, -1):
            out = ca.if_else(ca.eq(p, k), cs[k], out)
        return out

    return _elementwise(pick, pred, *cases)


def _dot_general(x, y, dimension_numbers):
    (lc, rc), (lb, rb) = dimension_numbers
    if lb or rb:
        if list(lb) != list(range(len(lb))) or list(rb) != list(range(len(rb))):
            raise NotImplementedError("dot_general with batch dimensions not leading")
        out = [_dot_general(x[i], y[i], (([c - 1 for c in lc], [c - 1 for c in rc]), ((), ())))
               for i in range(x.shape[0])]
        return np.stack(out)
    return np.tensordot(x, y, axes=(list(lc), list(rc)))


def _unary(name):
    ca = _ca()
    return {
        "neg": lambda x: -x, "exp": ca.exp, "log": ca.log, "log1p": ca.log1p, "expm1": ca.expm1,
        "sqrt": ca.sqrt, "rsqrt": lambda x: 1.0 / ca.sqrt(x), "cbrt": lambda x: ca.sign(x) * ca.fabs(x) ** (1.0 / 3.0),
        "tanh": ca.tanh, "logistic": lambda x: 1.0 / (1.0 + ca.exp(-x)), "abs": ca.fabs, "sign": ca.sign,
        "sin": ca.sin, "cos": ca.cos, "tan": ca.tan, "asin": ca.asin, "acos": ca.acos, "atan": ca.atan,
        "sinh": ca.sinh, "cosh": ca.cosh, "asinh": ca.asinh, "acosh": ca.acosh, "atanh": ca.atanh,
        "floor": ca.floor, "ceil": ca.ceil, "erf": ca.erf, "square": lambda x: x * x,
        "not": ca.logic_not, "exp2": lambda x: 2.0 ** x,
    }.get(name)


def _binary(name):
    ca = _ca()
    return {
        "add": lambda a, b: a + b, "sub": lambda a, b: a - b, "mul": lambda a, b: a * b, "div": lambda a, b: a / b,
        "pow": ca.power, "max": ca.fmax, "min": ca.fmin, "atan2": ca.atan2, "rem": ca.fmod,
        "lt": ca.lt, "le": ca.le, "gt": ca.gt, "ge": ca.ge, "eq": ca.eq, "ne": ca.ne,
        "and": ca.logic_and, "or": ca.logic_or,
    }.get(name)


_IDENTITY = {"stop_gradient", "copy", "copy_p", "optimization_barrier", "reduce_precision"}
_CALLS = ("jaxpr", "call_jaxpr", "fun_jaxpr")  # where the call-like primitives keep their inner jaxpr


def _inner_jaxpr(eqn):
    for key in _CALLS:
        if key in eqn.params:
            j = eqn.params[key]
            if hasattr(j, "jaxpr") and hasattr(j, "consts"):  # ClosedJaxpr
                return j.jaxpr, list(j.consts)
            if hasattr(j, "eqns"):
                return j, []
    return None


def eval_jaxpr_casadi(jaxpr, consts, args):
    """Evaluate a jaxpr on object arrays of ``casadi.SX`` scalars; returns the list of outputs."""
    ca = _ca()
    env = {}

    def read(v):
        if isinstance(v, Literal):
            return _const(v.val)
        return env[v]

    for v, c in zip(jaxpr.constvars, consts):
        env[v] = _const(c)
    for v, a in zip(jaxpr.invars, args):
        env[v] = a
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        xs = [read(v) for v in eqn.invars]
        p = eqn.params
        inner = _inner_jaxpr(eqn) if name != "scan" else None
        if name == "scan":
            # A loop of fixed length (lax.fori_loop, lax.scan): unrolled into the SX graph.
            body = p["jaxpr"]
            nc, ncarry = int(p["num_consts"]), int(p["num_carry"])
            consts_, carry, xs_in = xs[:nc], xs[nc:nc + ncarry], xs[nc + ncarry:]
            ys = []
            order = range(int(p["length"]))
            for k in (reversed(order) if p["reverse"] else order):
                res = eval_jaxpr_casadi(body.jaxpr, list(body.consts), consts_ + carry + [x[k] for x in xs_in])
                carry, y = res[:ncarry], res[ncarry:]
                ys.append(y)
            if p["reverse"]:
                ys = ys[::-1]
            stacked = [np.stack([y[j] for y in ys]) for j in range(len(ys[0]))] if ys and ys[0] else []
            outs = list(carry) + stacked
        elif inner is not None:
            # jit / pjit / closed_call / remat: the inner jaxpr on the operands. custom_jvp_call and
            # custom_vjp_call: their primal computation, which CasADi then differentiates itself (the
            # custom rules of this model, e.g. softplus's, are for robustness at extreme arguments, and
            # the Jacobians are checked against jax.jacfwd in tests/test_peers.py).
            j, c = inner
            outs = eval_jaxpr_casadi(j, c, xs[len(xs) - len(j.invars):])
        elif (f := _unary(name)) is not None and len(xs) == 1:
            outs = [_elementwise(f, xs[0])]
        elif (f := _binary(name)) is not None and len(xs) == 2:
            outs = [_elementwise(f, xs[0], xs[1])]
        elif name == "integer_pow":
            y = int(p["y"])
            outs = [_elementwise(lambda x, y=y: x * x if y == 2 else (x if y == 1 else ca.constpow(x, y)), xs[0])]
        elif name in _IDENTITY:
            outs = list(xs) if len(xs) > 1 else [xs[0]]
        elif name == "convert_element_type":
            dt = np.dtype(p["new_dtype"])
            if dt.kind == "f":
                outs = [xs[0]]
            elif dt.kind == "b":
                outs = [_elementwise(lambda x: ca.ne(x, 0), xs[0])]
            elif dt.kind in "iu":
                outs = [_elementwise(lambda x: ca.sign(x) * ca.floor(ca.fabs(x)), xs[0])]
            else:
                raise NotImplementedError(f"convert_element_type to {dt}")
        elif name == "iota":
            shape, dim = tuple(p["shape"]), int(p["dimension"])
            idx = np.arange(shape[dim], dtype=float).reshape([-1 if d == dim else 1 for d in range(len(shape))])
            outs = [_const(np.broadcast_to(idx, shape))]
        elif name == "select_n":
            outs = [_select_n(*xs)]
        elif name == "clamp":
            lo, x, hi = xs
            outs = [_elementwise(lambda a, b, c: ca.fmin(ca.fmax(b, a), c), lo, x, hi)]
        elif name == "broadcast_in_dim":
            x = xs[0]
            shape, dims = tuple(p["shape"]), tuple(p["broadcast_dimensions"])
            expanded = [1] * len(shape)
            for k, d in enumerate(dims):
                expanded[d] = x.shape[k]
            outs = [np.broadcast_to(x.reshape(expanded), shape).copy()]
        elif name == "reshape":
            if p.get("dimensions") not in (None, ()):
                raise NotImplementedError("reshape with dimensions")
            outs = [xs[0].reshape(tuple(p["new_sizes"]))]
        elif name == "squeeze":
            outs = [np.squeeze(xs[0], axis=tuple(p["dimensions"]))]
        elif name == "expand_dims":
            outs = [np.expand_dims(xs[0], tuple(p["dimensions"]))]
        elif name == "transpose":
            outs = [np.transpose(xs[0], tuple(p["permutation"]))]
        elif name == "stack":
            outs = [np.stack(xs, axis=int(p["axis"]))]
        elif name == "concatenate":
            outs = [np.concatenate(xs, axis=int(p["dimension"]))]
        elif name == "split":
            cuts = np.cumsum(p["sizes"])[:-1]
            outs = list(np.split(xs[0], cuts, axis=int(p["axis"])))
        elif name == "slice":
            strides = p.get("strides") or (1,) * xs[0].ndim
            idx = tuple(slice(a, b, s) for a, b, s in zip(p["start_indices"], p["limit_indices"], strides))
            outs = [xs[0][idx]]
        elif name == "rev":
            idx = tuple(slice(None, None, -1) if d in p["dimensions"] else slice(None) for d in range(xs[0].ndim))
            outs = [xs[0][idx]]
        elif name == "dot_general":
            outs = [_dot_general(xs[0], xs[1], p["dimension_numbers"])]
        elif name == "reduce_sum":
            outs = [_reduce(lambda a, b: a + b, xs[0], p["axes"])]
        elif name == "reduce_max":
            outs = [_reduce(ca.fmax, xs[0], p["axes"])]
        elif name == "reduce_min":
            outs = [_reduce(ca.fmin, xs[0], p["axes"])]
        elif name == "reduce_prod":
            outs = [_reduce(lambda a, b: a * b, xs[0], p["axes"])]
        else:
            raise NotImplementedError(
                f"jaxpr primitive {name!r} is not handled by the CasADi transcription (benchmarks/casadi_jaxpr.py); "
                f"add a rule for it to eval_jaxpr_casadi")
        if not eqn.primitive.multiple_results and len(outs) != 1:
            raise RuntimeError(f"{name}: expected one result")
        for v, o in zip(eqn.outvars, outs):
            if type(v).__name__ == "DropVar":
                continue
            o = np.asarray(o, dtype=object) if not isinstance(o, np.ndarray) else o
            if o.shape != tuple(v.aval.shape):
                raise RuntimeError(f"{name}: shape {o.shape}, expected {tuple(v.aval.shape)}")
            env[v] = o
    return [read(v) for v in jaxpr.outvars]


def to_casadi(fn, *examples, names=None):
    """Trace ``fn(*examples)`` (arrays of floats) and rebuild it in casadi.SX.

    Returns ``(inputs, outputs)``: a column ``SX.sym`` per argument and the flattened outputs as SX columns.
    """
    ca = _ca()
    closed = jax.make_jaxpr(fn)(*examples)
    names = names or [f"a{k}" for k in range(len(examples))]
    syms, args = [], []
    for nm, ex in zip(names, examples):
        shape = np.shape(ex)
        s = ca.SX.sym(nm, int(np.prod(shape, dtype=int)))
        syms.append(s)
        args.append(_obj(shape, [s[k] for k in range(s.numel())]))
    outs = eval_jaxpr_casadi(closed.jaxpr, closed.consts, args)
    return syms, [ca.vertcat(*o.reshape(-1).tolist()) for o in outs]
