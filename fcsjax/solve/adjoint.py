"""Reverse mode of an open-loop solve with the W-method ROS34PW2: its discrete adjoint.

Why. Reverse mode through diffrax's checkpointed loop (a checkpoint at every step) costs 5-7 forward
runs of the active-active main scenario: every step's backward pass is JAX's transpose of the whole
step, rejected steps included, and in it the field's vjp with respect to its arguments (about 200
parameter leaves) costs 237 us against 16 us for the field and 36 us for its vjp with respect to the
state alone, five times a step (measured 2026-12-23 in XLA's CPU loop: docs/benchmarks.md, "Reverse
mode").

What. :func:`solve` is ``diffeqsolve`` with ``SaveAt(ts=ts)`` for the primal (the same steps, the same
values as forward mode's solve). Under ``jax.grad`` the forward pass records each accepted step's end
state as well, and the backward pass runs over the accepted steps in reverse. For each it recomputes
the step's W (exact Jacobian, factors) and stage points, and takes the cotangent of the step's end
state and of its dense output (the cubic Hermite interpolant at the ``ts`` within the step) to its
start through the transpose of the W-method's linearisation with W, df/dt and the step sizes held
fixed: the derivative that forward mode takes (fcsjax.solve.rosenbrock.Ros34pw2), so that reverse and
forward mode agree to rounding. With u_i = W^-1 (f(x_i) + sum_j c_ij u_j / h + ...), x_i = v0 + sum_j
a_ij u_j, v1 = v0 + sum_i m_i u_i, stage by stage from the last:

    r_i* = W^-T u_i*,   u_j* += c_ij r_i* / h,   x_i* = f_v(x_i)^T r_i*,   u_j* += a_ij x_i*,   v0* += x_i*

(u_i* starting at m_i v1*). The field's vjps in this loop are with respect to the state only; at the
step's start f_v is the Jacobian the step formed (J^T, no vjp), and at its end the next step's where
no jump lies between them. The cotangents of the field's arguments (parameters, inputs) are the sum
over all stage points of f_args(x_i)^T r_i*: they are gathered over a chunk of :data:`CHUNK` steps and
taken as one vmapped vjp (7 us a point instead of 237, measured alone).
"""

from __future__ import annotations

from collections.abc import Callable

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
    """Whether :func:`solve` differentiates this solve: a W-method that evaluates the field at each
    step's start (no first-same-as-last), saving at given times only."""
    if not getattr(solver, "w_method", False) or getattr(solver, "fsal", False):
        return False
    sub = saveat.subs
    if not isinstance(sub, diffrax.SubSaveAt):
        return False
    return (sub.ts is not None and not sub.t0 and not sub.t1 and not sub.steps and not saveat.dense
            and sub.fn is diffrax.SubSaveAt(t1=True).fn)


def solve(field: Callable, solver, controller, t0, t1, dt0, z0, args, ts, jumps, max_steps: int):
    """``diffeqsolve`` of the flat field ``field(t, z, args)`` from ``z0`` at ``t0`` to ``t1``, saved at
    ``ts``, differentiable in reverse mode by the W-method's discrete adjoint (``jumps``: the
    controller's jump times, sorted). Returns ``(ys, result, num_steps)``."""
    fn, consts = jax.closure_convert(field, t0, z0, args)
    problem = _Problem(fn, solver, controller, jnp.asarray(t0, float), jnp.asarray(t1, float),
                       jnp.asarray(dt0, float), jnp.asarray(ts, float), jnp.asarray(jumps, float), max_steps)
    return _solve(((args, tuple(consts)), z0), problem)


class _Problem(eqx.Module):
    """What a solve is besides the differentiated ``(theta, z0)``: ``field(t, z, theta)`` with
    ``theta = (args, consts)``, the solver, the controller and the times."""

    field: Callable = eqx.field(static=True)
    solver: object
    controller: object
    t0: jax.Array
    t1: jax.Array
    dt0: jax.Array
    ts: jax.Array
    jumps: jax.Array
    max_steps: int = eqx.field(static=True)

    def f(self, t, z, theta):
        args, consts = theta
        return self.field(t, z, args, *consts)

    def diffeqsolve(self, theta, z0, saveat):
        return diffrax.diffeqsolve(
            diffrax.ODETerm(self.f), self.solver, self.t0, self.t1, dt0=self.dt0, y0=z0, args=theta, saveat=saveat,
            stepsize_controller=self.controller, max_steps=self.max_steps, throw=False,
            adjoint=diffrax.ForwardMode())  # nothing is differentiated inside: the plain loop


@eqx.filter_custom_vjp
def _solve(vjp_arg, problem):
    theta, z0 = vjp_arg
    sol = problem.diffeqsolve(theta, z0, diffrax.SaveAt(ts=problem.ts))
    return sol.ys, sol.result, sol.stats["num_steps"]


@_solve.def_fwd
def _solve_fwd(perturbed, vjp_arg, problem):
    del perturbed
    theta, z0 = vjp_arg
    saveat = diffrax.SaveAt(subs=[diffrax.SubSaveAt(ts=problem.ts), diffrax.SubSaveAt(steps=True)])
    sol = problem.diffeqsolve(theta, z0, saveat)
    # steps=True records, per accepted step, the next step's start (past a jump where one lies at the
    # step's end) and the state there.
    residuals = (sol.ts[1], sol.ys[1], sol.stats["num_accepted_steps"])
    return (sol.ys[0], sol.result, sol.stats["num_steps"]), residuals


def _step_end(next_t0, jumps):
    """A step's end from the next step's start: diffrax's jump clipping ends a step just before a jump
    (prevbefore) and starts the next two ulps on (nextafter of nextafter), the clip in
    diffrax._step_size_controller.clip._bump_next_t0 undone."""
    before = eqxi.prevbefore(next_t0)
    bumped = jnp.any(before[:, None] == jumps[None, :], axis=1)
    return jnp.where(bumped, eqxi.prevbefore(before), next_t0)


def _hermite(s):
    """Weights of (y0, k0, y1, k1) in the cubic Hermite interpolant at s in [0, 1] (k = h f)."""
    s2, s3 = s * s, s * s * s
    return jnp.stack([2 * s3 - 3 * s2 + 1, s3 - 2 * s2 + s, -2 * s3 + 3 * s2, s3 - s2], axis=-1)


@_solve.def_bwd
def _solve_bwd(residuals, grad_obj, perturbed, vjp_arg, problem):
    del perturbed
    theta, z0 = vjp_arg
    next_t0, V1, K = residuals
    ybar = grad_obj[0]
    ts = problem.ts
    if ybar is None:
        ybar = jnp.zeros((ts.shape[0], z0.size), z0.dtype)
    solver = problem.solver
    A, C, alpha, _, m = solver.coefficients(z0.dtype)
    s, n = A.shape[0], z0.size

    def f(t, v, th=theta):
        return problem.f(t, v, th)

    # Each accepted step k: [t0s[k], t1s[k]] from V0[k] to V1[k].
    t0s = jnp.concatenate([problem.t0[None], next_t0[:-1]])
    t1s = _step_end(next_t0, problem.jumps)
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
        t0 = jnp.where(valid, t0s[kk], problem.t0)
        t1 = jnp.where(valid, t1s[kk], problem.t0 + 1.0)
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

        lin = solver.linearise(f, t0, h, v0, theta)
        U = solver.stages(f, lin.solve, t0, h, v0, lin.f0, lin.dfdt)
        X = v0 + A @ U
        T = t0 + alpha * h

        # The end: k1 = h f(t1, v1); f_v there is the next step's Jacobian unless a jump lies between.
        c1 = h * kbar1
        lam1 = lam + ybar1 + jax.lax.cond(
            t0_next == t1, lambda: jac_next.T @ c1, lambda: jax.vjp(lambda x: f(t1, x), v1)[1](c1)[0])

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

    # The arguments' cotangents: those of their floating-point arrays (None for the rest).
    diff, nondiff = eqx.partition(theta, eqx.is_inexact_array)

    def args_cotangent(points):
        T, X, Cb = (p.reshape((-1,) + p.shape[2:]) for p in points)
        return jax.vjp(lambda d: jax.vmap(lambda t, x: f(t, x, eqx.combine(d, nondiff)))(T, X), diff)[1](Cb)[0]

    def chunk(carry):
        done, lam, j, jac_next, t0_next, theta_bar = carry
        count = jnp.minimum(CHUNK, K - done)  # steps K-1-done down to K-done-count

        def one(inner):
            i, lam, j, jac_next, t0_next, points = inner
            lam, j, jac_next, t0_next, p = step_back(K - 1 - done - i, lam, j, jac_next, t0_next)
            points = jax.tree.map(lambda buf, x: buf.at[i].set(x), points, p)
            return i + 1, lam, j, jac_next, t0_next, points

        # Rows not reached keep a valid point (the initial state) and a zero cotangent.
        empty = (jnp.full((CHUNK, s + 1), problem.t0), jnp.broadcast_to(z0, (CHUNK, s + 1, n)),
                 jnp.zeros((CHUNK, s + 1, n), z0.dtype))
        _, lam, j, jac_next, t0_next, points = jax.lax.while_loop(
            lambda c: c[0] < count, one, (jnp.asarray(0), lam, j, jac_next, t0_next, empty))
        theta_bar = jax.tree.map(jnp.add, theta_bar, args_cotangent(points))
        return done + count, lam, j, jac_next, t0_next, theta_bar

    init = (jnp.asarray(0, K.dtype), jnp.zeros(n, z0.dtype), j0, jnp.zeros((n, n), z0.dtype),
            jnp.asarray(jnp.inf, t0s.dtype), jax.tree.map(jnp.zeros_like, diff))
    _, lam, _, _, _, theta_bar = jax.lax.while_loop(lambda c: c[0] < K, chunk, init)
    return theta_bar, lam
