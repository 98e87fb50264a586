"""Steady states: Newton's method on a flat residual, with least-squares steps and implicit derivatives.

Every steady state in fcsjax (a plant's powered equilibrium, the closed loop's trim) is a root of a
residual on the O(1)-scaled state. :func:`root` finds it by Newton's method:

- Each iteration takes the residual and its Jacobian from one forward-mode pass (``jax.jacfwd`` with the
  residual as auxiliary output), and steps by the least-squares solution of ``J d = -F``.
- The step is solved without an SVD: the rows of ``J`` are equilibrated (each divided by its largest
  entry; Newton's step does not change), and the damped normal equations
  ``(Jr^T Jr + lam I) d = -Jr^T Fr`` (``lam`` = 1e-12 of their mean diagonal) are solved by LU with one
  step of iterative refinement against ``Jr`` itself. On the rig's Jacobian (row-scaled condition number
  3.3e3) the step agrees with numpy's ``lstsq`` to 2e-11. Where ``J`` is singular (a free load leaves
  the position neutral) the damping keeps the step out of the null space, as a pseudo-inverse would, up
  to about eps / lam (1e-4) of the step, which vanishes with the step as Newton converges.
- It is converged when every component of the step is within ``atol + rtol |x|`` and the row-scaled
  residual within ``n`` times that: a least-squares point that is not a root (a depressurised actuator,
  which has no steady state) is not reported as converged.
- The root is differentiable with respect to whatever the residual closes over, by the implicit
  function theorem (a ``custom_jvp``): one linear solve with the Jacobian at the root, the same
  least-squares solve, and no derivative through the iterations.

Why not optimistix's Newton with lineax's least-squares solver, as before: that solver is an SVD, whose
batched LAPACK kernel waits on XLA's CPU thread pool and hung two host devices (docs/montecarlo.md,
Devices), and its machinery was about a third of the equilibrium's compiled program (21.4k lines of
optimised HLO, against 4.9k for the field and 9.4k for its Jacobian alone).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl

DAMPING = 1e-12  # lam, relative to the mean diagonal of the row-scaled normal matrix


def lstsq(J, b):
    """The least-squares solution of ``J x = b`` (square ``J``, possibly singular) without an SVD: row
    equilibration, damped normal equations by LU, one step of iterative refinement."""
    n = J.shape[-1]
    rows = jnp.max(jnp.abs(J), axis=1)
    rows = jnp.where(rows > 0, rows, 1.0)
    Jr, br = J / rows[:, None], b / rows
    A = Jr.T @ Jr
    A = A + (DAMPING * jnp.trace(A) / n) * jnp.eye(n, dtype=J.dtype)
    lu = jsl.lu_factor(A)
    x = jsl.lu_solve(lu, Jr.T @ br)
    return x + jsl.lu_solve(lu, Jr.T @ (br - Jr @ x))


def _newton(residual, x0, rtol, atol, max_steps):
    """Newton iterations from ``x0``: ``(x, converged)``."""
    n = x0.size
    bound = lambda x: atol + rtol * jnp.abs(x)

    def with_value(v):
        r = residual(v)
        return r, r

    value_and_jac = jax.jacfwd(with_value, has_aux=True)

    def cond(state):
        _, k, done = state
        return (k < max_steps) & ~done

    def body(state):
        x, k, _ = state
        J, F = value_and_jac(x)
        d = -lstsq(J, F)
        rows = jnp.max(jnp.abs(J), axis=1)
        scaled = F / jnp.where(rows > 0, rows, 1.0)
        done = jnp.all(jnp.abs(d) <= bound(x)) & (jnp.max(jnp.abs(scaled)) <= n * jnp.max(bound(x)))
        return x + d, k + 1, done

    x, _, done = jax.lax.while_loop(cond, body, (x0, jnp.asarray(0), jnp.asarray(False)))
    finite = jnp.all(jnp.isfinite(x))
    return x, done & finite


def root(residual, x0, *, rtol=1e-10, atol=1e-10, max_steps=60):
    """A root of ``residual`` (a flat array to a flat array of the same size) near ``x0``: ``(x, ok)``.

    ``ok`` is False where Newton did not converge within ``max_steps`` or the iterate is not finite; ``x``
    is then the last iterate (callers fall back to their guess). Differentiable with respect to what
    ``residual`` closes over (implicit function theorem), in forward and reverse mode; not with respect
    to the guess ``x0``."""
    # The values the residual closes over become explicit arguments of a custom_jvp: its derivative
    # rule is traced only where the root is differentiated (lax.custom_root traced its tangent solve
    # into every program, about a tenth of a plain simulation's tracing).
    f, consts = jax.closure_convert(residual, x0)
    x, ok = _root(f, float(rtol), float(atol), int(max_steps), jax.lax.stop_gradient(x0), *consts)
    return x, jax.lax.stop_gradient(ok) > 0.5


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1, 2, 3))
def _root(f, rtol, atol, max_steps, x0, *consts):
    x, ok = _newton(lambda v: f(v, *consts), x0, rtol, atol, max_steps)
    return x, ok.astype(x.dtype)


@_root.defjvp
def _root_jvp(f, rtol, atol, max_steps, primals, tangents):
    # F(x(c), c) = 0, so F_x dx = -F_c dc: one forward-mode pass for F_c dc, the Jacobian at the root,
    # and the same least-squares solve as Newton's steps.
    x0, *consts = primals
    _, *dconsts = tangents
    x, ok = _root(f, rtol, atol, max_steps, x0, *consts)
    _, rhs = jax.jvp(lambda *c: f(x, *c), tuple(consts), tuple(dconsts))
    J = jax.jacfwd(lambda v: f(v, *consts))(x)
    return (x, ok), (-lstsq(J, rhs), jnp.zeros_like(ok))
