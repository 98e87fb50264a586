"""Rosenbrock (linearly implicit) stiff solvers as diffrax solvers: RODAS3 and the W-method ROS34PW2.

Why not Kvaerno5 alone: diffrax's ESDIRK solvers solve a nonlinear system per stage by a chord Newton
iteration with a linear solve per iteration. On this plant that machinery, not the physics, costs most
of each step, and its inexact Newton solves make the error estimate noisy so that a third of the steps
are rejected. A Rosenbrock method needs one Jacobian (forward mode, compressed by the field's structural
sparsity: fcsjax.solve.sparsity) and one factorisation per step and
then only triangular solves, with no iteration that can fail. Both stay diffrax solvers: diffeqsolve
drives them (step-size control, jump_ts, SaveAt, adjoints, throw=False), and the Kvaerno solvers remain
selectable.

Both are 4-stage methods of order 3 with an embedded order-2 solution, stiffly accurate and L-stable,
written in the transformed form of Hairer & Wanner (Solving ODEs II, IV.7), with W = I/(h g) - J:
    W u_i = f(t + alpha_i h, y + sum_j a_ij u_j) + sum_j (c_ij / h) u_j + h gamma_i df/dt,
    y1 = y + sum_i m_i u_i,   error estimate = sum_i e_i u_i.
Dense output between steps is the cubic Hermite interpolant through (y0, f0) and (y1, f1). The stages
run unrolled (Rodas3) or as one ``lax.scan`` (ROS34PW2), whichever measured cheaper for its use.

- :class:`Rodas3` (Sandu et al., Atmos. Environ. 31 (1997) 3459, Table 4): a Rosenbrock method, third
  order only with the exact Jacobian. Differentiated, the linear solves go through
  lax.custom_linear_solve with W's matrix-free form (x/(h g) - J x, a jvp of f), which is the exact
  derivative of the discrete step; it needs second derivatives of the field.
- :class:`Ros34pw2` (Rang & Angermann, BIT 45 (2005) 761): a *W-method*, third order with any matrix in
  place of J. That is what makes its derivatives cheap: differentiated, W is held fixed (its LU is a
  constant of the step), so the tangents are the same W-method applied to the forward sensitivity
  equations S' = f_y S + f_p, with the same steps and the same factorisation and no second derivatives:
  one jvp of the field per stage and tangent. This is not the derivative of the discrete map (that
  would differentiate W too) but a third-order integration of the exact sensitivities, as CVODES's
  forward sensitivities are; tests/test_rosenbrock.py checks its order on a problem with a known
  sensitivity.

Ros34pw2's ``jacobian_reuse`` (``SolverConfig(jacobian_reuse=N)``; 1, the default, is the behaviour above)
keeps the Jacobian and df/dt over up to N accepted steps, as CVODES does, since a W-method's order holds
with any matrix: evaluated afresh at the limit, after a jump and on a step shorter than the last accepted
one (see :meth:`_Rosenbrock._step`); W is factorised with each step's h. Measured on the peer benchmark's
rig at rtol = atol = 1e-6 (2026-12-25, 2 shared cores, one XLA thread): a compiled step (in a fori_loop)
takes 44 us, of which the compressed Jacobian pass 11 us (a quarter), W and its LU 6 us, the stages' loop
26 us (four fields 7 us, four solves 7 us); with N = 5 / 20 the forward run took 707 / 713 steps against
665 and 30.6 / 29.8 ms against 37.2 ms (0.82x / 0.80x; medians of 15 runs interleaved with CVODES's 22.5 ms
in one process: 1.36x / 1.33x CVODES against 1.65x), with the same errors against the benchmark's tight
reference (at 20, x_p 6.96e-8 of stroke and p 7.38e-6 of supply against 6.54e-8 and 7.94e-6), and the
trajectory with its 3-column jacfwd 69.7 against 81.5 ms (0.86x, 710 steps). Keeping the LU as well while
h stays within 10 % of its own (W then holds the matrix J + (1/(h' g) - 1/(h g)) I) took 918 steps
instead of 713: not done. Where the Jacobian changes within a few steps (Van der Pol's layer) reuse costs
steps (1988 against 1499 at rtol 1e-6) and accuracy. The discrete adjoint refuses it
(fcsjax.solve.adjoint); under vmap its cond is a select that evaluates the Jacobian anyway.
"""

from __future__ import annotations

import functools
from typing import ClassVar

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np
from jax.flatten_util import ravel_pytree

from fcsjax.solve import sparselu, sparsity


class Tableau:
    """The transformed coefficients of a Rosenbrock method (plain floats, fixed at import)."""

    def __init__(self, gamma, a, c, alpha, gamma_sum, m, e):
        self.gamma = float(gamma)
        self.a = [[float(x) for x in row] for row in a]  # strictly lower: a[i][j], j < i
        self.c = [[float(x) for x in row] for row in c]
        self.alpha = [float(x) for x in alpha]
        self.gamma_sum = [float(x) for x in gamma_sum]
        self.m = [float(x) for x in m]
        self.e = [float(x) for x in e]
        self.stages = len(self.m)

    @classmethod
    def from_standard(cls, alpha_ij, gamma_ij, b, b_hat):
        """From the standard form's coefficients (alpha_ij strictly lower, gamma_ij lower with the
        method's gamma on the diagonal, weights b and embedded weights b_hat) by the transformation
        u_i = sum_j gamma_ij k_j: a = alpha Gamma^-1, C = diag(1/gamma) - Gamma^-1, m = b Gamma^-1."""
        A, G = np.asarray(alpha_ij, float), np.asarray(gamma_ij, float)
        g = G[0, 0]
        Gi = np.linalg.inv(G)
        a = A @ Gi
        C = np.diag(1.0 / np.diag(G)) - Gi
        m, m_hat = np.asarray(b) @ Gi, np.asarray(b_hat) @ Gi
        s = len(b)
        G_sum = np.where(np.abs(G.sum(axis=1)) < 1e-14, 0.0, G.sum(axis=1))  # gamma_4 = 0 up to rounding
        return cls(g, [a[i, :i] for i in range(s)], [C[i, :i] for i in range(s)], A.sum(axis=1), G_sum,
                   m, m - m_hat)


# RODAS3 (Sandu et al. 1997, Table 4; as in KPP's rosenbrock integrator), already in transformed form.
RODAS3 = Tableau(
    gamma=0.5,
    a=[[], [0.0], [2.0, 0.0], [2.0, 0.0, 1.0]],
    c=[[], [4.0], [1.0, -1.0], [1.0, -1.0, -8.0 / 3.0]],
    alpha=[0.0, 0.0, 1.0, 1.0],
    gamma_sum=[0.5, 1.5, 0.0, 0.0],
    m=[2.0, 0.0, 1.0, 1.0],
    e=[0.0, 0.0, 0.0, 1.0],
)

# ROS34PW2 (Rang & Angermann 2005, Table 2), from its standard-form coefficients.
_G = 0.43586652150845900
ROS34PW2 = Tableau.from_standard(
    alpha_ij=[[0, 0, 0, 0],
              [0.87173304301691801, 0, 0, 0],
              [0.84457060015369423, -0.11299064236484185, 0, 0],
              [0, 0, 1.0, 0]],
    gamma_ij=[[_G, 0, 0, 0],
              [-0.87173304301691801, _G, 0, 0],
              [-0.90338057013044082, 0.054180672388095326, _G, 0],
              [0.24212380706095346, -1.2232505839045147, 0.54526025533510214, _G]],
    b=[0.24212380706095346, -1.2232505839045147, 1.54526025533510214, _G],
    b_hat=[0.37810903145819369, -0.096042292212423178, 0.5, 0.21793326075422950],
)


class _Rosenbrock(diffrax.AbstractAdaptiveSolver):
    """A 4-stage Rosenbrock method given by ``tableau``; ``w_method`` says how it is differentiated."""

    term_structure: ClassVar = diffrax.AbstractTerm
    interpolation_cls: ClassVar = diffrax.ThirdOrderHermitePolynomialInterpolation
    tableau: ClassVar[Tableau]
    w_method: ClassVar[bool]
    # Measured (2026-12-15): unrolled, Rodas3's forward step is ~20 % cheaper on the 30-state plant and
    # its reverse mode much cheaper; in a scan, the W-method's forward-mode Jacobian is ~15 % cheaper.
    scan_stages: ClassVar[bool]
    # W factorised by the sparse LU planned on its pattern (fcsjax.solve.sparselu) instead of LAPACK's
    # dense one. Measured per sample (2026-12-22), Rodas3's step: 158 -> 65 us on the active-active plant
    # in a vmapped batch of 64, 49 -> 30 us on the rig in one of 256; alone, the rig's 125 -> 152 us.
    # SolverConfig(batched=True) sets it.
    sparse: bool = eqx.field(static=True, default=False)
    # First same as last: a step takes the field at its start from the step before (which evaluated it
    # at its end for the dense output) instead of evaluating it again, except after a jump. Off by
    # default. Measured (2026-12-22, the peer benchmark's rig, interleaved with it off): the trajectory
    # + 3-column Jacobian 148-152 against 167-170 ms, the forward run unchanged (57-60 ms), but the
    # cond made the compile slower (the Jacobian's first call 31.6-37.5 s against 29.7-30.2 s, the
    # example fit's 42.4 s against 38.0 s) and, vmapped, it is a select that evaluates the field anyway.
    # (The W-method takes that value from its Jacobian's pass, and the tangents from the step before
    # with or without this flag: see :meth:`_step`.)
    fsal: bool = eqx.field(static=True, default=False)
    # The W-method only: the most steps one Jacobian (and df/dt) serves, as CVODES keeps its own; 1 (the
    # default) evaluates it at every step's start, as before. Kept in the solver's state with its age,
    # and evaluated afresh when the age reaches this or after a jump; W is factorised with each step's
    # own h either way. See :meth:`_step`.
    jacobian_reuse: int = eqx.field(static=True, default=1)

    def __check_init__(self):
        if not isinstance(self.jacobian_reuse, int) or self.jacobian_reuse < 1:
            raise ValueError(f"jacobian_reuse must be an integer >= 1, not {self.jacobian_reuse!r}")
        if self.jacobian_reuse > 1 and not self.w_method:
            raise ValueError(f"jacobian_reuse={self.jacobian_reuse} needs a W-method (Ros34pw2): "
                             f"{type(self).__name__} is third order only with the Jacobian of each step's start")

    def order(self, terms):
        return 3

    def error_order(self, terms):
        return 3  # the embedded solution is second order: local error O(h^3)

    def init(self, terms, t0, t1, y0, args):
        # The state is the field at the step's start, which the step before evaluated at its end (for
        # the dense output): with fsal the step reuses it; the W-method reuses its tangents. With
        # jacobian_reuse, also the Jacobian kept, its df/dt, its age in steps (here the limit: the first
        # step evaluates it) and the last accepted step's size.
        if not (self.fsal or self.w_method):
            return None
        f0 = ravel_pytree(terms.vf(t0, y0, args))[0]
        if self.jacobian_reuse == 1:
            return f0
        n = f0.size
        return (f0, jnp.zeros((n, n), f0.dtype), jnp.zeros(n, f0.dtype), jnp.asarray(self.jacobian_reuse, jnp.int32),
                jnp.asarray(jnp.inf, f0.dtype))

    def approximate_jacobian(self, jac):
        """The matrix in W, given the exact Jacobian (a W-method would take any; tests perturb it)."""
        return jac

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        # Traced once (_traced_step); made_jump is a Python False in diffrax's first traces and an array
        # in the last: one type for all, so that they share the trace.
        return _traced_step(self, terms, t0, t1, y0, args, solver_state, jnp.asarray(made_jump))

    def _step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        tb = self.tableau
        h = t1 - t0
        v0, unravel = ravel_pytree(y0)
        n = v0.size

        def f(t, v, args=args):
            return ravel_pytree(terms.vf(t, unravel(v), args))[0]

        # The field at (t0, y0) is the last step's f1 (diffrax keeps a rejected step's state), except
        # after a jump in the inputs at t0. Under vmap the cond is a select and evaluates both.
        # (A caller that steps by hand may pass no state: the field is then evaluated.)
        fsal = self.fsal and solver_state is not None
        if fsal:
            f0 = jax.lax.cond(made_jump, lambda: f(t0, v0), lambda: solver_state)
        elif not self.w_method:
            f0 = f(t0, v0)
        if self.w_method:
            # W (and the df/dt column of the autonomised system's W) held fixed: the tangents are the
            # W-method on the sensitivity equations, with this step's factorisation.
            reuse = self.jacobian_reuse > 1 and solver_state is not None
            if reuse:
                # The Jacobian kept from an earlier step (a W-method's order holds with any matrix),
                # evaluated afresh (a cond: under vmap a select that evaluates it anyway) when its age
                # reaches the limit, after a jump, or where this step is shorter than the last accepted
                # one: the controller shrinks the step after a rejection or where the error grows, which
                # a stale matrix may be causing (CVODES too evaluates its Jacobian anew after failures).
                # The solver cannot tell a retry from a fresh step (diffrax drops a rejected step's state,
                # so the age counts accepted steps); the step size tells it. Measured on the peer
                # benchmark's rig (2026-12-25), jacobian_reuse 20: 715 steps and 69 Jacobians with that
                # rule, 867 steps and 49 Jacobians without it (663 steps, 663 Jacobians at 1).
                # Where kept, the field at the step's start is the step before's f1 (the same point: no
                # jump in between).
                previous, kept_jac, kept_dfdt, age, h_last = solver_state
                fresh = made_jump | (age >= self.jacobian_reuse) | (h < h_last)
                lin = self.linearise(f, t0, h, v0, args, kept=(fresh, previous, kept_jac, kept_dfdt))
            else:
                previous = solver_state
                lin = self.linearise(f, t0, h, v0, args)
            if not fsal:
                # The field at the step's start: the value of the Jacobian's forward-mode pass (one
                # evaluation of the field a step fewer), with the field's tangents where differentiated:
                # those of the step before's end, the same point (solver_state), except after a jump.
                f0 = _with_tangents(terms, unravel, t0, v0, args, lin.f0, previous, made_jump)
            ok = lin.ok
            solve = lin.solve
            dfdt = lin.dfdt
        else:
            t0_, v0_, args_ = jax.lax.stop_gradient((t0, v0, args))

            def g(v, t, a):
                return f(t, v, a)

            dfdt = jax.jvp(lambda t: f(t, v0), (t0,), (jnp.ones_like(t0),))[1]
            pat = sparsity.pattern(g, v0_, t0_, args_)
            jac = jax.lax.stop_gradient(self.approximate_jacobian(sparsity.jacfwd(g, v0_, t0_, args_, pat=pat)))
            plan, lu, ok = _factor(self.sparse, pat, jnp.eye(n, dtype=v0.dtype) / (h * tb.gamma) - jac)

            def solve(b):
                return _exact_solve(terms, plan, tb.gamma, t0, h, y0, args, lu, b)

        s = tb.stages
        if self.scan_stages:
            # The field at the step's end (for the dense output and the next step's tangents) as the
            # loop's last pass: one copy of the field in the program fewer, and under forward mode its
            # tangents cost as a stage's do (the trajectory + 3-column Jacobian of the peer benchmark's
            # rig: 56.2 against 59.6 ms; its forward run 24.0 against 23.3 ms, 2026-12-24).
            U, f1 = self.stages(f, solve, t0, h, v0, f0, dfdt, t1)
        else:
            # Unrolled, each stage with only its nonzero coefficients, and f0 reused where a stage
            # sits at (t0, v0).
            us = []
            for i in range(s):
                if i == 0 or (tb.alpha[i] == 0.0 and not any(tb.a[i])):
                    fi = f0
                else:
                    fi = f(t0 + tb.alpha[i] * h, v0 + sum(a * u for a, u in zip(tb.a[i], us) if a != 0.0))
                rhs = fi + sum((c / h) * u for c, u in zip(tb.c[i], us) if c != 0.0)
                if tb.gamma_sum[i] != 0.0:
                    rhs = rhs + (h * tb.gamma_sum[i]) * dfdt
                us.append(solve(rhs))
            U = jnp.stack(us)
        v1 = v0 + jnp.asarray(tb.m, v0.dtype) @ U
        err = jnp.asarray(tb.e, v0.dtype) @ U
        if ok is not None:
            err = jnp.where(ok, err, jnp.inf)
        if not self.scan_stages:
            f1 = f(t1, v1)
        y1 = unravel(v1)
        dense_info = dict(y0=y0, y1=y1, k0=unravel(h * f0), k1=unravel(h * f1))
        state = f1 if (self.fsal or self.w_method) else None
        if self.w_method and self.jacobian_reuse > 1:
            age = jnp.asarray(1, jnp.int32) if not reuse else jnp.where(fresh, 1, age + 1).astype(jnp.int32)
            state = (f1, lin.jac, lin.dfdt, age, jnp.asarray(h, f1.dtype))
        return y1, unravel(err), dense_info, state, diffrax.RESULTS.successful

    def func(self, terms, t0, y0, args):
        return terms.vf(t0, y0, args)

    def linearise(self, f, t0, h, v0, args, kept=None) -> Linearisation:
        """A W-method step's constants at (t0, v0) with step ``h``, for the flat field ``f(t, v, args)``:
        the exact Jacobian df/dv and df/dt (one compressed forward-mode pass over (v, t), on values cut
        off from differentiation: fcsjax.solve.sparsity) and the factors of W = I/(h gamma) - J, J the
        :meth:`approximate_jacobian` of the exact one. All held fixed under differentiation.

        ``kept``: ``(fresh, f0, jac, dfdt)``, a Jacobian, df/dt and the field at (t0, v0) already known,
        used (a ``cond``) where ``fresh`` is False instead of the pass (``jacobian_reuse``)."""
        n = v0.size
        t0_, v0_, args_ = jax.lax.stop_gradient((t0, v0, args))

        def g(x, t, a):
            return f(t + x[n], x[:n], a)

        # One tangent per group of structurally independent columns (15 instead of 77 on the
        # active-active plant), the same matrix.
        vt = jnp.concatenate([v0_, jnp.zeros((1,), v0.dtype)])
        pat = sparsity.pattern(g, vt, t0_, args_)

        def evaluate():
            f0, jac_vt = sparsity.jacfwd(g, vt, t0_, args_, pat=pat, value=True)
            return f0, jac_vt[:, :n], jac_vt[:, n]

        if kept is None:
            f0, jac, dfdt = evaluate()
        else:
            fresh, *values = kept
            f0, jac, dfdt = jax.lax.cond(fresh, evaluate, lambda: tuple(jax.lax.stop_gradient(values)))
        w = jnp.eye(n, dtype=v0.dtype) / (h * self.tableau.gamma) - self.approximate_jacobian(jac)
        plan, lu, ok = _factor(self.sparse, pat[:, :n], w)
        return Linearisation(jac=jax.lax.stop_gradient(jac), dfdt=jax.lax.stop_gradient(dfdt), plan=plan,
                             lu=jax.lax.stop_gradient(lu), ok=ok, f0=jax.lax.stop_gradient(f0))

    def stages(self, f, solve, t0, h, v0, f0, dfdt, t1=None):
        """The stage increments U (stages x n) as one loop, the field traced once: stage i sits at
        (t0 + alpha_i h, v0 + sum_j a_ij u_j); stage 0 at (t0, v0), whose field ``f0`` is given.
        ``solve(b)`` is W^-1 b. The stage points are ``v0 + a @ U`` (:meth:`coefficients`). Given the
        step's end ``t1``, ``(U, f1)`` with f1 the field at (t1, v0 + m @ U), from the loop's last pass.
        Each pass solves for one stage and evaluates the field at the next stage's point."""
        A, C, alpha, gsum, m = self.coefficients(v0.dtype)
        s, n = self.tableau.stages, v0.size
        end = t1 is not None
        points = jnp.concatenate([A, m[None]]) if end else A
        times = t0 + alpha * h
        if end:
            times = jnp.concatenate([times, jnp.asarray(t1, times.dtype)[None]])

        def solve_stage(U, fi, i):
            return U.at[i].set(solve(fi + (C[i] @ U) / h + (h * gsum[i]) * dfdt))

        def stage(carry, i):
            U, fi = carry
            U = solve_stage(U, fi, i - 1)
            return (U, f(times[i], v0 + points[i] @ U)), None

        (U, fl), _ = jax.lax.scan(stage, (jnp.zeros((s, n), v0.dtype), f0), jnp.arange(1, s + end))
        return (U, fl) if end else solve_stage(U, fl, s - 1)

    def coefficients(self, dtype):
        """The tableau as arrays: a and c (stages x stages, strictly lower), alpha, gamma_sum, m."""
        tb = self.tableau
        s = tb.stages
        A = jnp.asarray(np.array([list(r) + [0.0] * (s - len(r)) for r in tb.a]), dtype)
        C = jnp.asarray(np.array([list(r) + [0.0] * (s - len(r)) for r in tb.c]), dtype)
        return A, C, jnp.asarray(tb.alpha, dtype), jnp.asarray(tb.gamma_sum, dtype), jnp.asarray(tb.m, dtype)


class Linearisation(eqx.Module):
    """A W-method step's fixed part: the exact Jacobian ``jac`` and ``dfdt`` at the step's start, and
    the factors of its W (dense LAPACK where ``plan`` is None, else the sparse LU; ``ok`` False where
    the sparse LU's check failed)."""

    jac: jax.Array
    dfdt: jax.Array
    plan: object = eqx.field(static=True)
    lu: object
    ok: object
    f0: jax.Array  # the field at the step's start, from the Jacobian's pass (no tangents)

    def solve(self, b, trans=0):
        """W^-1 b (``trans`` 1: W^-T b)."""
        return _lin(self.plan, self.lu, b, trans)


def _with_tangents(terms, unravel, t, v, args, value, previous=None, made_jump=None):
    """The flat field at ``(t, v)``, whose ``value`` is known (held fixed): that value, with the field's
    tangents: a jvp of the field, or, given ``previous`` (the field at the same point, evaluated by the
    step before at its end), its tangents, except where ``made_jump`` (the inputs jumped in between),
    which a ``cond`` decides. The field's arrays, those of the terms and those it closes over, go in as
    arguments, so that none is captured from this trace into the derivative's."""
    dyn, static = eqx.partition(terms, eqx.is_array)

    def field(t, v, args, dyn):
        return ravel_pytree(eqx.combine(dyn, static).vf(t, unravel(v), args))[0]

    fn, consts = jax.closure_convert(field, t, v, args, dyn)
    if previous is None:
        return _given_value(fn, t, v, args, dyn, tuple(consts), value)
    return _given_value_or_previous(fn, t, v, args, dyn, tuple(consts), value, previous, made_jump)


def _field_jvp(fn, x, dx):
    return jax.jvp(lambda t, v, a, d, c: fn(t, v, a, d, *c), tuple(x), tuple(dx))[1]


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _given_value(fn, t, v, args, dyn, consts, value):
    return value


# The rules return their primal through the function itself, not as the bare value: under nested
# forward mode (jacfwd of jacfwd) the outer derivative then sees the field's tangents at this point
# too. Returned bare (held fixed), the outer tangent of the step start's field was dropped: the
# design refinement's gradient, forward over forward through the solve, came out 1.96e-6 against
# 7.39e-6 by central differences (2026-12-25; tests/test_sensitivities.py).
@_given_value.defjvp
def _given_value_jvp(fn, primals, tangents):
    *x, value = primals
    *dx, _ = tangents
    return _given_value(fn, *x, value), _field_jvp(fn, x, dx)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _given_value_or_previous(fn, t, v, args, dyn, consts, value, previous, made_jump):
    return value


@_given_value_or_previous.defjvp
def _given_value_or_previous_jvp(fn, primals, tangents):
    *x, value, previous, made_jump = primals
    *dx, _, dprevious, _ = tangents
    return (_given_value_or_previous(fn, *x, value, previous, made_jump),
            jax.lax.cond(made_jump, lambda: _field_jvp(fn, x, dx), lambda: dprevious))


def _factor(sparse, pat, w):
    """W's factors ``(plan, lu, ok)``: in a batch (``sparse``) the sparse LU without row exchanges,
    checked on a probe (sparselu.factor; where the check fails, the step's error is infinite, so that
    the controller rejects it); else LAPACK's dense LU (plan and ok None)."""
    if sparse:
        plan = sparselu.plan_for(pat)
        lu = sparselu.factor(plan, w)
        return plan, lu, lu.ok
    return None, jsl.lu_factor(w), None


class _Static:
    """A pytree's non-array part as a static jit argument: equal where its structure and leaves are."""

    def __init__(self, tree):
        self.tree = tree
        self._leaves, self._treedef = jax.tree.flatten(tree)

    def __hash__(self):
        def key(x):
            try:
                return hash(x)
            except TypeError:
                return id(x)

        return hash((self._treedef, tuple(map(key, self._leaves))))

    def __eq__(self, other):
        def same(x, y):
            if x is y:
                return True
            if type(x) is not type(y):
                return False
            eq = x == y
            return eq if isinstance(eq, bool) else False

        return (isinstance(other, _Static) and self._treedef == other._treedef
                and len(self._leaves) == len(other._leaves)
                and all(same(x, y) for x, y in zip(self._leaves, other._leaves)))


def _traced_once(fn):
    """``fn`` as an inlined jit of its arguments' arrays, the rest of them static: traced once per
    structure within a trace, each further call reusing that jaxpr (and JAX's cached transformations of
    it), with no call left in the program for XLA to compile."""
    jitted = jax.jit(lambda dynamic, static: fn(*eqx.combine(dynamic, static.tree)), static_argnums=1, inline=True)

    @functools.wraps(fn)
    def call(*args):
        dynamic, static = eqx.partition(args, eqx.is_array)
        return jitted(dynamic, _Static(static))

    return call


def _lin(plan, lu, r, trans=0):
    """W^-1 r (``trans`` 1: W^-T r) from W's factors: dense LAPACK (``plan`` None) or the sparse LU."""
    if plan is None:
        return jsl.lu_solve(lu, r, trans=trans)
    return sparselu.solve(plan, lu, r, trans)


@_traced_once
def _exact_solve(terms, plan, gamma, t0, h, y0, args, lu, b):
    """W^-1 b with W = I/(h gamma) - df/dy at (t0, y0), differentiated exactly: lax.custom_linear_solve
    with W's matrix-free form (a jvp of the field), the factors for the solve and its transpose."""
    v0, unravel = ravel_pytree(y0)

    def matvec(x):
        return x / (h * gamma) - jax.jvp(lambda v: ravel_pytree(terms.vf(t0, unravel(v), args))[0], (v0,), (x,))[1]

    return jax.lax.custom_linear_solve(matvec, b, solve=lambda _, r: _lin(plan, lu, r),
                                       transpose_solve=lambda _, r: _lin(plan, lu, r, trans=1))


# diffrax traces a solver's step three times (the state's shape, then the loop body twice, the second
# for which carries vmap or jvp batches): traced once instead, the others reuse its jaxpr.
_traced_step = _traced_once(lambda solver, *args: solver._step(*args))


class Rodas3(_Rosenbrock):
    """RODAS3 Rosenbrock method: order 3, L-stable; differentiated exactly through the discrete step."""

    tableau: ClassVar[Tableau] = RODAS3
    w_method: ClassVar[bool] = False
    scan_stages: ClassVar[bool] = False


class Ros34pw2(_Rosenbrock):
    """ROS34PW2 Rosenbrock W-method: order 3 with any Jacobian approximation, L-stable, stiffly
    accurate; differentiated as the W-method on the sensitivity equations (W held fixed)."""

    tableau: ClassVar[Tableau] = ROS34PW2
    w_method: ClassVar[bool] = True
    scan_stages: ClassVar[bool] = True


class Ros34pw2Sensitivity(Ros34pw2):
    """ROS34PW2 on a state and its forward sensitivities stacked in one flat vector ``[z, Z_1, ...,
    Z_p]`` (``blocks = 1 + p`` blocks of equal size), the field being ``[f(z), f_z Z_j + f_theta_j]``:
    the W-method with W = blockdiag(I/(h g) - f_z) and the blocks' df/dt zero, which is what forward
    mode through :class:`Ros34pw2` computes (its tangents are the W-method on the sensitivity equations
    with W and df/dt held fixed), here as a primal solve, so that reverse mode (the discrete adjoint,
    fcsjax.solve.adjoint) can differentiate the sensitivities themselves. One factorisation of the
    state's block serves every block. The error estimate covers every block; a controller whose norm
    reads the state's block alone (:func:`fcsjax.solve.simulate.simulate_sensitivities` passes one)
    takes the plain solve's steps, as forward mode does."""

    blocks: int = eqx.field(static=True, default=1)
    # The Linearisation's ``jac`` is the state's block only, not the whole field's Jacobian: the
    # discrete adjoint takes vjps of the field where it would multiply by J^T.
    exact_jacobian: ClassVar[bool] = False

    def __check_init__(self):
        super().__check_init__()
        if self.jacobian_reuse != 1 or self.sparse or self.fsal:
            raise ValueError("Ros34pw2Sensitivity: jacobian_reuse, sparse and fsal are not supported")

    def linearise(self, f, t0, h, v0, args, kept=None):
        if kept is not None:
            raise ValueError("Ros34pw2Sensitivity keeps no Jacobian")
        n = v0.size // self.blocks
        rest = jax.lax.stop_gradient(v0[n:])

        def state_field(t, v, a):  # the state's own rates, which do not depend on the sensitivities
            return f(t, jnp.concatenate([v, rest]), a)[:n]

        lin = super().linearise(state_field, t0, h, v0[:n], args)
        dfdt = jnp.concatenate([lin.dfdt, jnp.zeros(v0.size - n, v0.dtype)])
        # The whole field at the step's start, apart. Measured (2026-12-25, the gradient of the
        # shortened example design's objective, 0.3 s): evaluated instead as a first pass of the
        # stages' loop, one copy of the field fewer, the program compiled in 92 against 82 s but ran
        # 9.2-9.4 against 4.8-6.7 s.
        f0 = jax.lax.stop_gradient(f(t0, v0, args))
        return BlockLinearisation(jac=lin.jac, dfdt=dfdt, plan=lin.plan, lu=lin.lu, ok=lin.ok, f0=f0,
                                  blocks=self.blocks)


class BlockLinearisation(Linearisation):
    """A :class:`Linearisation` of :class:`Ros34pw2Sensitivity`'s step: ``jac``, ``lu`` the state's
    block; W^-1 applied block by block with the one factorisation."""

    blocks: int = eqx.field(static=True, default=1)

    def solve(self, b, trans=0):
        cols = b.reshape(self.blocks, -1).T
        return _lin(self.plan, self.lu, cols, trans).T.reshape(-1)
