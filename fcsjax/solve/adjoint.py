"""Reverse mode of an open-loop solve with the W-method ROS34PW2: its discrete adjoint.

Why. Reverse mode through diffrax's checkpointed loop (a checkpoint at every step) costs 5-7 forward
runs of the active-active main scenario: every step's backward pass is JAX's transpose of the whole
step, rejected steps included, and in it the field's vjp with respect to its arguments (about 200
parameter leaves) costs 237 us against 16 us for the field and 36 us for its vjp with respect to the
state alone, five times a step (measured 2026-12-23 in XLA's CPU loop: docs/benchmarks.md, "Reverse
mode").

What. :class:`DiscreteAdjoint` is a ``diffrax.AbstractAdjoint``, passed to ``diffeqsolve`` as
``adjoint=`` (built as diffrax's ``BacksolveAdjoint`` is: a custom vjp around the solve's loop). The
primal is diffrax's loop unchanged (the same steps, the same values as forward mode's solve). Under
``jax.grad`` the forward pass runs the same loop saving each accepted step's end state as well, and the
backward pass runs over the accepted steps in reverse. For each it recomputes the step's W (exact
Jacobian, factors) and stage points, and takes the cotangent of the step's end state and of its dense
output (the cubic Hermite interpolant at the ``ts`` within the step) to its start through the
transpose of the W-method's linearisation with W, df/dt and the step sizes held fixed: the derivative
that forward mode takes (fcsjax.solve.rosenbrock.Ros34pw2), so that reverse and forward mode agree to
rounding. With u_i = W^-1 (f(x_i) + sum_j c_ij u_j / h + ...), x_i = v0 + sum_j a_ij u_j,
v1 = v0 + sum_i m_i u_i, stage by stage from the last:

    r_i* = W^-T u_i*,   u_j* += c_ij r_i* / h,   x_i* = f_v(x_i)^T r_i*,   u_j* += a_ij x_i*,   v0* += x_i*

(u_i* starting at m_i v1*). The field's vjps in this loop are with respect to the state only; at the
step's start f_v is the Jacobian the step formed (J^T, no vjp), and at its end the next step's where
no jump lies between them. The cotangents of the field's arguments (parameters, inputs) are the sum
over all stage points of f_args(x_i)^T r_i*: they are gathered over a chunk of :data:`CHUNK` steps and
taken as one vmapped vjp (7 us a point instead of 237, measured alone).

What it relies on in diffrax (0.7, the pinned range), as an adjoint outside diffrax must: the loop
protocol of ``AbstractAdjoint.loop`` (``self._loop``, the base class's door to diffrax's loop, and the
loop state's ``y``, ``save_state.ts`` / ``.ys`` and ``num_accepted_steps``), and where the jump
clipping puts a step's end (just before a jump, the next step's start two ulps on), which
:func:`_step_end` inverts. tests/test_adjoint.py checks the primal and the gradient against diffrax's
own loop and reverse mode, a jump inside the record included.
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import equinox.internal as eqxi
import jax
import jax.numpy as jnp

# Steps whose stage points share one batched vjp for the cotangents of the field's arguments. Measured
# on the active-active main scenario (2299 steps, 2026-12-23, min of 7, the backward pass alone): 1.39 s
# with 32, 0.93-1.05 s with 128, 0.90 s with 256, 1.07 s with 512 (forward run 0.57-0.62 s).
CHUNK = 256


def applies(solver, saveat) -> bool:
    """Whether :class:`DiscreteAdjoint` differentiates this solve: a W-method that evaluates the field
    at each step's start (no first-same-as-last), saving at given times only."""
    if not getattr(solver, "w_method", False) or getattr(solver, "fsal", False):
        return False
    sub = saveat.subs
    if not isinstance(sub, diffrax.SubSaveAt):
        return False
    return (sub.ts is not None and not sub.t0 and not sub.t1 and not sub.steps and not saveat.dense
            and sub.fn is diffrax.SubSaveAt(t1=True).fn)


_LAX_LOOP = eqx.Partial(eqxi.while_loop, kind="lax")


class DiscreteAdjoint(diffrax.AbstractAdjoint):
    """Reverse mode of a ``diffeqsolve`` with a W-method (:class:`fcsjax.solve.rosenbrock.Ros34pw2`),
    saving at given times only (:func:`applies`), by the method's discrete adjoint (the module's
    docstring). The vector field must not close over values being differentiated: pass them in
    ``args`` or closure-convert it (``equinox.filter_closure_convert``); JAX says so if one is.
    Reverse mode only: forward mode (``jax.jvp``) through it is refused by JAX (use
    ``diffrax.ForwardMode()``)."""

    def loop(self, *, args, terms, solver, stepsize_controller, event, saveat, t0, t1, dt0, max_steps, throw,
             init_state, passed_solver_state, passed_controller_state, progress_meter):
        del throw
        if not applies(solver, saveat):
            raise NotImplementedError("DiscreteAdjoint needs a W-method without first-same-as-last (Ros34pw2) "
                                      "and SaveAt(ts=...) alone")
        if event is not None:
            raise NotImplementedError("DiscreteAdjoint does not support events")
        if not eqx.is_array(init_state.y):
            raise NotImplementedError("DiscreteAdjoint needs a state that is one array (ravel the tree)")
        y = init_state.y
        init_state = eqx.tree_at(lambda s: s.y, init_state, object())
        # The solver's and controller's states are not differentiated (as in diffrax's own adjoints);
        # passed in by the caller, a derivative through them is refused rather than dropped.
        for name, passed in (("solver_state", passed_solver_state), ("controller_state", passed_controller_state)):
            fn = (lambda x, name=name: eqxi.nondifferentiable(x, name=f"DiscreteAdjoint's {name}")) if passed \
                else jax.lax.stop_gradient
            init_state = eqx.tree_at(lambda s, name=name: getattr(s, name), init_state, replace_fn=fn,
                                     is_leaf=lambda x: x is None)
        return _loop((y, args, terms), self=self, solver=solver, stepsize_controller=stepsize_controller,
                     saveat=saveat, t0=t0, t1=t1, dt0=dt0, max_steps=max_steps, init_state=init_state,
                     progress_meter=progress_meter)


@eqx.filter_custom_vjp
def _loop(y_args_terms, *, self, init_state, **kwargs):
    y, args, terms = y_args_terms
    init_state = eqx.tree_at(lambda s: s.y, init_state, y)
    return self._loop(args=args, terms=terms, init_state=init_state, event=None, inner_while_loop=_LAX_LOOP,
                      outer_while_loop=_LAX_LOOP, **kwargs)


@_loop.def_fwd
def _loop_fwd(perturbed, y_args_terms, *, self, saveat, init_state, max_steps, **kwargs):
    del perturbed
    y, args, terms = y_args_terms
    # The same loop, saving besides the given times every accepted step's end (SubSaveAt(steps=True)
    # records, per accepted step, the next step's start, past a jump where one lies at the step's end,
    # and the state there): its save buffers made as the loop's own for the given times are.
    ts_state = init_state.save_state
    steps_state = eqx.tree_at(lambda s: (s.ts, s.ys), ts_state,
                              (jnp.full(max_steps, jnp.inf, ts_state.ts.dtype),
                               jnp.full((max_steps,) + y.shape, jnp.inf, y.dtype)))
    init_state = eqx.tree_at(lambda s: (s.y, s.save_state), init_state, (y, (ts_state, steps_state)))
    both = eqx.tree_at(lambda s: s.subs, saveat, (saveat.subs, diffrax.SubSaveAt(steps=True)))
    final_state, aux_stats = self._loop(args=args, terms=terms, saveat=both, init_state=init_state,
                                        max_steps=max_steps, event=None, inner_while_loop=_LAX_LOOP,
                                        outer_while_loop=_LAX_LOOP, **kwargs)
    ts_state, steps_state = final_state.save_state
    final_state = eqx.tree_at(lambda s: s.save_state, final_state, ts_state)
    residuals = (steps_state.ts, steps_state.ys, final_state.num_accepted_steps)
    return (final_state, aux_stats), residuals


def _step_end(next_t0, jumps):
    """A step's end from the next step's start: diffrax's jump clipping ends a step just before a jump
    (prevbefore) and starts the next two ulps on (nextafter of nextafter): that clip undone."""
    before = eqxi.prevbefore(next_t0)
    bumped = jnp.any(before[:, None] == jumps[None, :], axis=1)
    return jnp.where(bumped, eqxi.prevbefore(before), next_t0)


def _hermite(s):
    """Weights of (y0, k0, y1, k1) in the cubic Hermite interpolant at s in [0, 1] (k = h f)."""
    s2, s3 = s * s, s * s * s
    return jnp.stack([2 * s3 - 3 * s2 + 1, s3 - 2 * s2 + s, -2 * s3 + 3 * s2, s3 - s2], axis=-1)


@_loop.def_bwd
def _loop_bwd(residuals, grad_obj, perturbed, y_args_terms, *, self, solver, stepsize_controller, saveat, t0,
              init_state, **kwargs):
    del self, init_state, kwargs
    reuse = getattr(solver, "jacobian_reuse", 1)
    if reuse > 1:
        # The backward pass recomputes each step's W from the Jacobian at that step's start: with a
        # Jacobian kept over steps it would differentiate another map than the one that ran.
        raise ValueError(f"jacobian_reuse={reuse}: the discrete adjoint (reverse mode, adjoint 'checkpoint') "
                         "recomputes each step's Jacobian, so its gradient would not be that of the solve that ran; "
                         "use jacobian_reuse=1, forward mode (adjoint 'forward'), or adjoint 'recursive'")
    z0, args, terms = y_args_terms
    theta = (args, terms)
    next_t0, V1, K = residuals
    ybar = grad_obj[0].save_state.ys
    ts = saveat.subs.ts
    if ybar is None:
        ybar = jnp.zeros((ts.shape[0], z0.size), z0.dtype)
    jumps = getattr(stepsize_controller, "jump_ts", None)
    jumps = jnp.zeros(0, ts.dtype) if jumps is None else jnp.asarray(jumps, ts.dtype)
    start = jnp.asarray(t0, ts.dtype)
    A, C, alpha, _, m = solver.coefficients(z0.dtype)
    s, n = A.shape[0], z0.size
    # Whether the Linearisation's ``jac`` is the field's whole Jacobian (else a block of it:
    # fcsjax.solve.rosenbrock.Ros34pw2Sensitivity), used for J^T products.
    exact = getattr(solver, "exact_jacobian", True)

    # The field of (t, v, arrays): the term's static parts (its function) joined back inside.
    arrays, static = eqx.partition(theta, eqx.is_array)

    def f(t, v, a=arrays):
        args, terms = eqx.combine(a, static)
        return terms.vf(t, v, args)

    # Each accepted step k: [t0s[k], t1s[k]] from V0[k] to V1[k].
    t0s = jnp.concatenate([start[None], next_t0[:-1]])
    t1s = _step_end(next_t0, jumps)
    V0 = jnp.concatenate([z0[None], V1[:-1]])
    # Save time j lies in the first accepted step that ends at or after it (diffrax's save loop).
    kj = jnp.searchsorted(t1s, ts, side="left")
    kc = jnp.minimum(kj, K - 1)
    weights = _hermite((ts - t0s[kc]) / (t1s[kc] - t0s[kc]))
    j0 = jnp.searchsorted(kj, K, side="left") - 1  # the last save time within the accepted steps

    def step_back(k, lam, j, jac_next, t0_next):
        """The cotangent of step k's start from ``lam``, that of its end (the save times' share added
        here); and the points and cotangents for the arguments' vjp."""
        valid = (k >= 0) & (k < K)  # (under vmap, a sample whose loop has ended runs on, discarded)
        kk = jnp.clip(k, 0, jnp.maximum(K - 1, 0))
        t0 = jnp.where(valid, t0s[kk], start)
        t1 = jnp.where(valid, t1s[kk], start + 1.0)
        v0 = jnp.where(valid, V0[kk], z0)
        v1 = jnp.where(valid, V1[kk], z0)
        h = t1 - t0

        # The save times within the step: their cotangents on (y0, k0, y1, k1).
        def in_step(c):
            jj, _ = c
            return valid & (jj >= 0) & (kj[jnp.maximum(jj, 0)] == k)

        def take(c):
            jj, acc = c
            return jj - 1, acc + weights[jj][:, None] * ybar[jj][None, :]

        j, acc = jax.lax.while_loop(in_step, take, (j, jnp.zeros((4, n), z0.dtype)))
        ybar0, kbar0, ybar1, kbar1 = acc

        lin = solver.linearise(f, t0, h, v0, arrays)
        U = solver.stages(f, lin.solve, t0, h, v0, lin.f0, lin.dfdt)
        X = v0 + A @ U
        T = t0 + alpha * h
        c1 = h * kbar1
        if not exact:
            lam0, points = back_by_vjps(lam, ybar0, ybar1, c1, h * kbar0, lin, t0, t1, v0, v1, X, T, h)
            return (jnp.where(valid, lam0, lam), j, jac_next, jnp.where(valid, t0, t0_next),
                    (points[0], points[1], points[2] * valid))

        # The end: k1 = h f(t1, v1); f_v there is the next step's Jacobian unless a jump lies between.
        lam1 = lam + ybar1 + jax.lax.cond(t0_next == t1, lambda: jac_next.T @ c1,
                                          lambda: jax.vjp(lambda x: f(t1, x), v1)[1](c1)[0])

        def stage_back(carry, i):
            Ubar, lam0 = carry
            rbar = lin.solve(Ubar[i], trans=1)
            Ubar = Ubar + (C[i][:, None] / h) * rbar[None, :]
            xbar = jax.vjp(lambda x: f(T[i], x), X[i])[1](rbar)[0]
            Ubar = Ubar + A[i][:, None] * xbar[None, :]
            return (Ubar, lam0 + xbar), rbar

        (Ubar, lam0), rbars = jax.lax.scan(stage_back, (m[:, None] * lam1[None, :], lam1 + ybar0),
                                           jnp.arange(s - 1, 0, -1))
        c0 = lin.solve(Ubar[0], trans=1) + h * kbar0
        lam0 = lam0 + lin.jac.T @ c0

        points_t = jnp.concatenate([T[s - 1:0:-1], jnp.stack([t0, t1])])
        points_x = jnp.concatenate([X[s - 1:0:-1], jnp.stack([v0, v1])])
        points_c = jnp.concatenate([rbars, jnp.stack([c0, c1])]) * valid
        lam = jnp.where(valid, lam0, lam)
        jac_next = jnp.where(valid, lin.jac, jac_next)
        t0_next = jnp.where(valid, t0, t0_next)
        return lam, j, jac_next, t0_next, (points_t, points_x, points_c)

    def back_by_vjps(lam, ybar0, ybar1, c1, c0_extra, lin, t0, t1, v0, v1, X, T, h):
        """The step's backward pass where the solver's Jacobian is not the field's (a block of it): a
        vjp at the end, at each stage from the last, and at the start, as passes of one loop, so that
        the field's vjp is traced once. Pass q's cotangent r on its point: c1 at the end, W^-T u_i*
        at a stage, W^-T u_0* + h k0* at the start; then u_j* += c_qj r / h, x* = f_v^T r,
        u_j* += a_qj x*, v0* += x* (the end's row of a being m, those of c zero, the start's both
        zero)."""
        order = jnp.arange(s - 1, 0, -1)
        kind = jnp.concatenate([jnp.asarray([0]), jnp.ones(s - 1, int), jnp.asarray([2])])  # end, stages, start
        row = jnp.concatenate([jnp.asarray([0]), order, jnp.asarray([0])])
        coeff_a = jnp.concatenate([m[None], A[order], jnp.zeros((1, s), A.dtype)])
        coeff_c = jnp.concatenate([jnp.zeros((1, s), C.dtype), C[order], jnp.zeros((1, s), C.dtype)])
        points_t = jnp.concatenate([t1[None], T[order], t0[None]])
        points_x = jnp.concatenate([v1[None], X[order], v0[None]])

        def one(carry, q):
            Ubar, lam0 = carry
            r = jnp.where(kind[q] == 0, c1, lin.solve(Ubar[row[q]], trans=1) + jnp.where(kind[q] == 2, c0_extra, 0.0))
            Ubar = Ubar + (coeff_c[q][:, None] / h) * r[None, :]
            xbar = jax.vjp(lambda x: f(points_t[q], x), points_x[q])[1](r)[0]
            return (Ubar + coeff_a[q][:, None] * xbar[None, :], lam0 + xbar), r

        init = (m[:, None] * (lam + ybar1)[None, :], lam + ybar1 + ybar0)
        (_, lam0), rs = jax.lax.scan(one, init, jnp.arange(s + 1))
        return lam0, (points_t, points_x, rs)

    # The arguments' cotangents: those of their arrays being differentiated (None for the rest: a
    # design's gradient with respect to its inputs alone then takes no vjp with respect to the plant's
    # parameters).
    diff, rest = eqx.partition(theta, perturbed[1:])

    def args_cotangent(points):
        T, X, Cb = (p.reshape((-1,) + p.shape[2:]) for p in points)

        def field(d):
            args, terms = eqx.combine(d, rest)
            return jax.vmap(lambda t, x: terms.vf(t, x, args))(T, X)

        return jax.vjp(field, diff)[1](Cb)[0]

    def chunk(carry):
        done, lam, j, jac_next, t0_next, theta_bar = carry
        count = jnp.minimum(CHUNK, K - done)  # steps K-1-done down to K-done-count

        def one(inner):
            i, lam, j, jac_next, t0_next, points = inner
            lam, j, jac_next, t0_next, p = step_back(K - 1 - done - i, lam, j, jac_next, t0_next)
            points = jax.tree.map(lambda buf, x: buf.at[i].set(x), points, p)
            return i + 1, lam, j, jac_next, t0_next, points

        # Rows not reached keep a valid point (the initial state) and a zero cotangent.
        empty = (jnp.full((CHUNK, s + 1), start), jnp.broadcast_to(z0, (CHUNK, s + 1, n)),
                 jnp.zeros((CHUNK, s + 1, n), z0.dtype))
        _, lam, j, jac_next, t0_next, points = jax.lax.while_loop(
            lambda c: c[0] < count, one, (jnp.asarray(0), lam, j, jac_next, t0_next, empty))
        theta_bar = jax.tree.map(jnp.add, theta_bar, args_cotangent(points))
        return done + count, lam, j, jac_next, t0_next, theta_bar

    init = (jnp.asarray(0, K.dtype), jnp.zeros(n, z0.dtype), j0, jnp.zeros((n, n) if exact else (0, 0), z0.dtype),
            jnp.asarray(jnp.inf, t0s.dtype), jax.tree.map(jnp.zeros_like, diff))
    _, lam, _, _, _, theta_bar = jax.lax.while_loop(lambda c: c[0] < K, chunk, init)
    return (lam, *theta_bar)
