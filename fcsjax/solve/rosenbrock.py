"""A Rosenbrock (linearly implicit) stiff solver, RODAS3, as a diffrax solver.

Why not Kvaerno5 alone: diffrax's ESDIRK solvers solve a nonlinear system per stage by a chord Newton
iteration with a linear solve per iteration. On this plant (32 states, a vector field that costs ~2 us
and a Jacobian ~18 us on the CPU) that machinery, not the physics, costs ~230 us per step, and its
inexact Newton solves make the error estimate noisy so that a third of the steps are rejected. A
Rosenbrock method needs one exact Jacobian (jax.jacfwd) and one LU factorisation per step and then
only triangular solves, with no iteration that can fail; the exact Jacobian is exactly what JAX gives
for free. It stays a diffrax solver: diffeqsolve drives it (step-size control, jump_ts, SaveAt,
adjoints, throw=False), and the Kvaerno solvers remain selectable.

RODAS3: 4 stages, order 3, embedded order 2, stiffly accurate and L-stable (Sandu et al., Atmos.
Environ. 31 (1997) 3459-3472, Table 4; the coefficients as in KPP's rosenbrock integrator):
    (I/(h g) - J) K_i = f(t + alpha_i h, y + sum_j a_ij K_j) + sum_j (c_ij / h) K_j + h gamma_i df/dt
    y1 = y + sum_i m_i K_i,   error estimate = K_4.
Dense output between steps is the cubic Hermite interpolant through (y0, f0) and (y1, f1), third
order like the method.
"""

from __future__ import annotations

from typing import ClassVar

import diffrax
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
from jax.flatten_util import ravel_pytree

_GAMMA = 0.5  # diagonal of the method


class Rodas3(diffrax.AbstractAdaptiveSolver):
    """RODAS3 Rosenbrock method: order 3, L-stable, one Jacobian and one LU per step."""

    term_structure: ClassVar = diffrax.AbstractTerm
    interpolation_cls: ClassVar = diffrax.ThirdOrderHermitePolynomialInterpolation

    def order(self, terms):
        return 3

    def error_order(self, terms):
        return 3  # the embedded solution is second order: local error O(h^3)

    def init(self, terms, t0, t1, y0, args):
        return None

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        del solver_state, made_jump
        h = t1 - t0
        v0, unravel = ravel_pytree(y0)

        def f(t, v):
            return ravel_pytree(terms.vf(t, unravel(v), args))[0]

        f0 = f(t0, v0)
        dfdt = jax.jvp(lambda t: f(t, v0), (t0,), (jnp.ones_like(t0),))[1]
        # The stage solves with W = I/(h g) - J. Forward, one LU of the exact Jacobian serves all four.
        # Differentiated, lax.custom_linear_solve goes through W's matrix-free form (x/(h g) - J x, a
        # jvp of f): the exact derivative of the discrete step with one jvp-vjp per stage instead of
        # the transpose of the whole jacfwd. (On this plant the measured gradient cost barely moved:
        # the backward pass is dominated by per-op overhead of the transposed vector field.)
        jac = jax.lax.stop_gradient(jax.jacfwd(lambda v: f(t0, v))(v0))
        lu = jsl.lu_factor(jnp.eye(v0.size, dtype=v0.dtype) / (h * _GAMMA) - jac)

        def matvec(x):
            return x / (h * _GAMMA) - jax.jvp(lambda v: f(t0, v), (v0,), (x,))[1]

        def solve(b):
            return jax.lax.custom_linear_solve(
                matvec, b, solve=lambda _, r: jsl.lu_solve(lu, r), transpose_solve=lambda _, r: jsl.lu_solve(lu, r, trans=1)
            )

        k1 = solve(f0 + h * 0.5 * dfdt)
        k2 = solve(f0 + (4.0 / h) * k1 + h * 1.5 * dfdt)  # a_21 = 0: same point as stage 1
        f3 = f(t0 + h, v0 + 2.0 * k1)
        k3 = solve(f3 + (k1 - k2) / h)
        f4 = f(t0 + h, v0 + 2.0 * k1 + k3)
        k4 = solve(f4 + (k1 - k2 - (8.0 / 3.0) * k3) / h)
        v1 = v0 + 2.0 * k1 + k3 + k4
        f1 = f(t1, v1)
        y1 = unravel(v1)
        dense_info = dict(y0=y0, y1=y1, k0=unravel(h * f0), k1=unravel(h * f1))
        return y1, unravel(k4), dense_info, None, diffrax.RESULTS.successful

    def func(self, terms, t0, y0, args):
        return terms.vf(t0, y0, args)
