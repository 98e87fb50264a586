"""The Rosenbrock solvers (fcsjax.solve.rosenbrock: Rodas3, and the W-method Ros34pw2) on
problems with known answers, each test for both:

* order: on a linear stiff system y' = A y (exact solution expm(A t) y0) with constant steps the
  global error falls as h^3;
* the time-derivative terms (h gamma_i df/dt): y' = -k (y - sin t), closed-form solution, again h^3;
* adaptive stepping on stiff problems (Robertson, Van der Pol with mu ~ 1000) agrees with scipy's Radau
  at a much tighter tolerance, to within a small multiple of the tolerance asked for;
* the cubic Hermite dense output at SaveAt(ts) between steps is third-order accurate;
* the W-method keeps its order with a wrong matrix in W (Rodas3, checked alongside, does not);
* forward-mode derivatives through the solve converge at third order to the exact sensitivity
  (Ros34pw2's with W held fixed, Rodas3's of the discrete step);
* Ros34pw2 with its Jacobian kept over steps (``jacobian_reuse``): third order still, Radau's answer
  on the stiff problems, forward-mode derivatives against scipy's, and when it evaluates afresh.

Every solve is jitted with the step size as a traced argument, so that each problem compiles once.
"""

import functools
from typing import ClassVar

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate
import scipy.linalg

import fcsjax  # noqa: F401  (enables float64)
from fcsjax.solve.rosenbrock import Rodas3, Ros34pw2
from fcsjax.solve.simulate import SolverConfig

SOLVERS = [Rodas3(), Ros34pw2()]
IDS = ["rodas3", "ros34pw2"]
per_solver = pytest.mark.parametrize("solver", SOLVERS, ids=IDS)
jit_solver = functools.partial(jax.jit, static_argnames="solver")


def slope(hs, errs):
    """Least-squares slope of log(err) against log(h)."""
    return float(np.polyfit(np.log(hs), np.log(errs), 1)[0])


# --------------------------------------------------------------------------------------------------
# Linear stiff system: order 3 at the steps, and of the dense output between them
# --------------------------------------------------------------------------------------------------

T_LIN = 2.0
# an oscillatory slow pair (-1 +- 2i) coupled into a stiff mode (-1000): h lambda up to 100 below
A_LIN = np.array([[-1.0, 2.0, 0.0], [-2.0, -1.0, 0.0], [5.0, 3.0, -1000.0]])
Y0_LIN = np.array([1.0, 0.5, -1.0])  # off the slow manifold: a stiff initial transient
# save points that never fall on a step (the steps are T/N with N a power of 2 times 5)
TS_DENSE = np.array([0.173, 0.611, 1.037, 1.529, 1.913])


@jit_solver
def _solve_linear(dt, A, y0, solver):
    term = diffrax.ODETerm(lambda t, y, a: a @ y)
    return diffrax.diffeqsolve(term, solver, 0.0, T_LIN, dt, y0, args=A,
                               saveat=diffrax.SaveAt(ts=jnp.asarray(TS_DENSE), t1=True),
                               stepsize_controller=diffrax.ConstantStepSize(), max_steps=1000)


@pytest.fixture(scope="module", params=SOLVERS, ids=IDS)
def linear_errors(request):
    exact_t1 = scipy.linalg.expm(A_LIN * T_LIN) @ Y0_LIN
    exact_ts = np.stack([scipy.linalg.expm(A_LIN * t) @ Y0_LIN for t in TS_DENSE])
    hs = T_LIN / np.array([20, 40, 80, 160, 320, 640])
    e_t1, e_ts = [], []
    for h in hs:
        sol = _solve_linear(jnp.asarray(h), jnp.asarray(A_LIN), jnp.asarray(Y0_LIN), request.param)
        assert sol.result == diffrax.RESULTS.successful
        assert int(sol.stats["num_steps"]) == round(T_LIN / h)
        ys = np.asarray(sol.ys)
        e_t1.append(np.abs(ys[-1] - exact_t1).max())
        e_ts.append(np.abs(ys[:-1] - exact_ts).max())
    return hs, np.array(e_t1), np.array(e_ts)


def test_linear_stiff_convergence_order(linear_errors):
    hs, e_t1, _ = linear_errors
    p = slope(hs, e_t1)
    print(f"global error at t={T_LIN}: {e_t1}, fitted order {p:.3f}")
    assert 2.7 < p < 3.3
    assert np.all(np.diff(e_t1) < 0)
    # and the stiff mode is damped even at h lambda = -100 (L-stability): the error is small throughout
    assert e_t1[0] < 1e-3


def test_dense_output_is_third_order(linear_errors):
    hs, e_t1, e_ts = linear_errors
    # While h |lambda| >> 1 (N = 20, 40) the Hermite interpolant's derivative data h f(y) carry the stiff
    # mode's residual times h lambda, so the dense output converges only once h resolves it (h|lambda|
    # <= 25 from N = 80 on). From there it is third order, like the steps.
    fine = slice(2, None)
    p = slope(hs[fine], e_ts[fine])
    print(f"dense-output error between steps: {e_ts}, fitted order (N >= 80) {p:.3f}")
    assert p > 2.7
    assert np.all(e_ts[fine] < 10 * e_t1[fine] + 1e-12)


def _forced(t, y, k):
    return -k * (y - jnp.sin(t))


def _forced_exact(t, k, y0):
    b = -k / (1 + k * k)
    a = k * k / (1 + k * k)
    return (y0 - b) * np.exp(-k * t) + a * np.sin(t) + b * np.cos(t)


@jit_solver
def _solve_forced(dt, k, y0, solver):
    return diffrax.diffeqsolve(diffrax.ODETerm(_forced), solver, 0.0, T_LIN, dt, y0, args=k,
                               saveat=diffrax.SaveAt(ts=jnp.asarray(TS_DENSE), t1=True),
                               stepsize_controller=diffrax.ConstantStepSize(), max_steps=1000)


@per_solver
@pytest.mark.parametrize("k", [1.0, 10.0])
def test_time_dependent_term_order(k, solver):
    """y' = -k (y - sin t): the non-autonomous terms h gamma_i df/dt. Order 3 at the steps and between."""
    hs = T_LIN / np.array([20, 40, 80, 160, 320])
    e_t1, e_ts = [], []
    for h in hs:
        ys = np.asarray(_solve_forced(jnp.asarray(h), jnp.asarray(k), jnp.asarray(1.0), solver).ys)
        e_t1.append(abs(ys[-1] - _forced_exact(T_LIN, k, 1.0)))
        e_ts.append(np.abs(ys[:-1] - _forced_exact(TS_DENSE, k, 1.0)).max())
    p, q = slope(hs, e_t1), slope(hs, e_ts)
    print(f"k={k}: error at t1 {np.array(e_t1)} order {p:.3f}; dense {np.array(e_ts)} order {q:.3f}")
    assert 2.7 < p < 3.3
    assert 2.7 < q < 3.3


@jit_solver
def _solve_forced_adaptive(k, y0, solver):
    ts = jnp.linspace(0.0, 5.0, 21)
    return diffrax.diffeqsolve(diffrax.ODETerm(_forced), solver, 0.0, 5.0, 1e-4, y0, args=k,
                               saveat=diffrax.SaveAt(ts=ts),
                               stepsize_controller=diffrax.PIDController(rtol=1e-8, atol=1e-10), max_steps=100_000)


@per_solver
@pytest.mark.parametrize("k", [1.0, 1e3])
def test_time_dependent_adaptive(k, solver):
    sol = _solve_forced_adaptive(jnp.asarray(k), jnp.asarray(1.0), solver)
    assert sol.result == diffrax.RESULTS.successful
    err = np.abs(np.asarray(sol.ys) - _forced_exact(np.linspace(0.0, 5.0, 21), k, 1.0)).max()
    print(f"k={k}: {int(sol.stats['num_steps'])} steps, max error {err:.2e} (rtol 1e-8)")
    assert err < 1e-7


# --------------------------------------------------------------------------------------------------
# Stiff nonlinear problems, adaptive, against scipy's Radau
# --------------------------------------------------------------------------------------------------


def _robertson_np(t, y):
    return np.array([-0.04 * y[0] + 1e4 * y[1] * y[2], 0.04 * y[0] - 1e4 * y[1] * y[2] - 3e7 * y[1] ** 2,
                     3e7 * y[1] ** 2])


def _robertson_jac_np(t, y):
    return np.array([[-0.04, 1e4 * y[2], 1e4 * y[1]], [0.04, -1e4 * y[2] - 6e7 * y[1], -1e4 * y[1]],
                     [0.0, 6e7 * y[1], 0.0]])


def _robertson(t, y, args):
    return jnp.stack([-0.04 * y[0] + 1e4 * y[1] * y[2], 0.04 * y[0] - 1e4 * y[1] * y[2] - 3e7 * y[1] ** 2,
                      3e7 * y[1] ** 2])


EPS_VDP = 1e-6  # Van der Pol in the scaled form of Hairer & Wanner (VDPOL): mu = 1/sqrt(eps) = 1000


def _vdp_np(t, y):
    return np.array([y[1], ((1 - y[0] ** 2) * y[1] - y[0]) / EPS_VDP])


def _vdp_jac_np(t, y):
    return np.array([[0.0, 1.0], [(-2 * y[0] * y[1] - 1) / EPS_VDP, (1 - y[0] ** 2) / EPS_VDP]])


def _vdp(t, y, args):
    return jnp.stack([y[1], ((1 - y[0] ** 2) * y[1] - y[0]) / EPS_VDP])


PROBLEMS = {
    # name: (jax field, numpy field, numpy jacobian, y0, t1, save times, atol, bound on the global error in units
    # of the local tolerance: Robertson's solution is smooth after the initial layer; Van der Pol's error is
    # amplified across its fast transition (t ~ 0.8) by the local instability there)
    "robertson": (_robertson, _robertson_np, _robertson_jac_np, np.array([1.0, 0.0, 0.0]), 40.0,
                  np.array([1e-3, 1e-2, 0.1, 1.0, 4.0, 10.0, 40.0]), 1e-12, 20.0),
    "vanderpol": (_vdp, _vdp_np, _vdp_jac_np, np.array([2.0, -0.66]), 1.0, np.linspace(0.1, 1.0, 10), 1e-8, 300.0),
}


# ROS34PW2's embedded solution is not L-stable (|R(inf)| = 0.48), so where a very stiff component is
# far from its slow manifold (Van der Pol's initial layer, h / eps ~ 1e3) its error estimate under-reads:
# its global error there reaches ~2000 local tolerances at rtol 1e-6 (Rodas3 ~130), falling to ~500 at
# 1e-8; on the plant, which starts at its equilibrium, the two solvers' errors at a tolerance agree
# (docs/model.md). This is why Rodas3 stays selectable.
# With the Jacobian kept up to 20 steps (jacobian_reuse), more so: measured 3480 at 1e-6 and 710 at 1e-8
# against the default's 1940 and 480 (2026-12-25), with 1988 and 8602 steps against 1499 and 6437 (Van der
# Pol's Jacobian changes within a few steps in its layer: reuse does not pay there); Robertson stays
# within its bound (17 and 15 against 0.5 and 2.4).
VDP_LAYER_FACTOR = {("vanderpol", "Ros34pw2"): 8.0, ("vanderpol", "Ros34pw2", "reuse"): 16.0}


@pytest.mark.parametrize("solver", SOLVERS + [Ros34pw2(jacobian_reuse=20)], ids=IDS + ["ros34pw2-reuse20"])
@pytest.mark.parametrize("name", list(PROBLEMS))
def test_stiff_problem_matches_radau(name, solver):
    field, field_np, jac_np, y0, t1, ts, atol, bound = PROBLEMS[name]
    ref = scipy.integrate.solve_ivp(field_np, (0.0, t1), y0, method="Radau", rtol=1e-10, atol=atol * 1e-3,
                                    t_eval=ts, jac=jac_np)
    assert ref.success
    ref = ref.y.T

    @jax.jit
    def solve(rtol, atol):
        ctrl = diffrax.PIDController(rtol=rtol, atol=atol)
        return diffrax.diffeqsolve(diffrax.ODETerm(field), solver, 0.0, t1, 1e-6, jnp.asarray(y0),
                                   saveat=diffrax.SaveAt(ts=jnp.asarray(ts)), stepsize_controller=ctrl,
                                   max_steps=100_000)

    worst = {}
    for rtol in (1e-6, 1e-8):
        sol = solve(rtol, atol * rtol / 1e-8)
        assert sol.result == diffrax.RESULTS.successful
        ys = np.asarray(sol.ys)
        # error in units of the local tolerance asked for, component by component
        tol = rtol * np.abs(ref) + atol * rtol / 1e-8
        worst[rtol] = float((np.abs(ys - ref) / tol).max())
        print(f"{name}: rtol {rtol:g}: {int(sol.stats['num_steps'])} steps, "
              f"max |error| / (rtol |y| + atol) = {worst[rtol]:.1f}")
        # the global error stays within a small multiple of the local tolerance
        key = (name, type(solver).__name__) + (("reuse",) if getattr(solver, "jacobian_reuse", 1) > 1 else ())
        assert worst[rtol] < bound * VDP_LAYER_FACTOR.get(key, 1.0)
    # the tighter tolerance is much closer in absolute terms (tolerance 100x smaller, error >= 10x smaller)
    assert worst[1e-8] * 1e-8 < 0.1 * worst[1e-6] * 1e-6


# --------------------------------------------------------------------------------------------------
# The W-method: order with a wrong Jacobian, and the order of its derivatives
# --------------------------------------------------------------------------------------------------

# A mildly nonlinear, non-stiff problem with a forcing (h |lambda| < 0.2 over the step sizes below),
# where the order conditions, not stability, decide the error.
A_W = np.array([[-1.0, 2.0, 0.0], [-2.0, -1.0, 0.0], [5.0, 3.0, -3.0]])


def _w_field(t, y, a):
    return a @ y + jnp.stack([jnp.sin(t), 0.0 * t, 0.0 * t]) + 0.1 * y**2


class _WrongW(Ros34pw2):
    """The W-method with a matrix 30 % off the Jacobian plus a dense perturbation in W."""

    def approximate_jacobian(self, jac):
        return 0.7 * jac + 0.3


class _FrozenRodas3(Rodas3):
    """Rodas3 differentiated with W held fixed, as the W-method is: not a W-method, so inconsistent (and the
    W path lets it keep a Jacobian over steps: ``jacobian_reuse``)."""

    w_method: ClassVar[bool] = True


class _WrongRodas3(Rodas3):
    def approximate_jacobian(self, jac):
        return 0.7 * jac + 0.3


@jit_solver
def _solve_w(dt, y0, solver):
    return diffrax.diffeqsolve(diffrax.ODETerm(_w_field), solver, 0.0, T_LIN, dt, y0, args=jnp.asarray(A_W),
                               stepsize_controller=diffrax.ConstantStepSize(), max_steps=100_000).ys[-1]


def test_w_method_keeps_its_order_with_a_wrong_jacobian():
    y0 = jnp.array([1.0, 0.5, -1.0])
    ref = np.asarray(_solve_w(jnp.asarray(T_LIN / 10240), y0, Ros34pw2()))
    hs = T_LIN / np.array([40, 80, 160, 320, 640])
    orders = {}
    for name, solver in (("ros34pw2", Ros34pw2()), ("ros34pw2, wrong W", _WrongW()),
                         ("rodas3, wrong J", _WrongRodas3()), ("ros34pw2, J kept 10 steps", Ros34pw2(jacobian_reuse=10)),
                         ("ros34pw2, wrong W kept 10 steps", _WrongW(jacobian_reuse=10)),
                         ("rodas3, J kept 10 steps", _FrozenRodas3(jacobian_reuse=10))):
        errs = [np.abs(np.asarray(_solve_w(jnp.asarray(h), y0, solver)) - ref).max() for h in hs]
        orders[name] = slope(hs, errs)
        print(f"{name}: errors {np.array(errs)}, order {orders[name]:.2f}")
    assert 2.8 < orders["ros34pw2"] < 3.3
    assert 2.8 < orders["ros34pw2, wrong W"] < 3.3
    # a Jacobian 10 steps old (a matrix O(10 h) off): the W-method's order stays
    assert 2.8 < orders["ros34pw2, J kept 10 steps"] < 3.3
    assert 2.8 < orders["ros34pw2, wrong W kept 10 steps"] < 3.3
    # the check can fail: a Rosenbrock method that is not a W-method drops to first order, and with a
    # stale Jacobian loses an order
    assert orders["rodas3, wrong J"] < 1.5
    assert orders["rodas3, J kept 10 steps"] < 2.5


def _forced_exact_jnp(t, k, y0):
    b = -k / (1 + k * k)
    a = k * k / (1 + k * k)
    return (y0 - b) * jnp.exp(-k * t) + a * jnp.sin(t) + b * jnp.cos(t)


@pytest.mark.parametrize("solver", SOLVERS + [Ros34pw2(jacobian_reuse=10)], ids=IDS + ["ros34pw2-reuse10"])
@pytest.mark.parametrize("k", [2.0, 10.0])
def test_forward_sensitivity_order(k, solver):
    """d y(T) / d k of y' = -k (y - sin t) by jax.jvp through the solve, against the derivative of the
    closed-form solution. The Jacobian -k depends on k: the W-method's tangent, with W held fixed,
    leaves out dW/dk and must still converge at third order (at k = 10 the steps span h k = 0.5 to 0.03)."""
    exact = float(jax.grad(_forced_exact_jnp, argnums=1)(T_LIN, k, 1.0))

    def y_end(kk, h):
        return diffrax.diffeqsolve(diffrax.ODETerm(_forced), solver, 0.0, T_LIN, h, jnp.asarray(1.0), args=kk,
                                   stepsize_controller=diffrax.ConstantStepSize(), max_steps=1000,
                                   adjoint=diffrax.ForwardMode()).ys[-1]

    hs = T_LIN / np.array([40, 80, 160, 320, 640])
    dy_dk = jax.jit(lambda kk, h: jax.jvp(lambda x: y_end(x, h), (kk,), (jnp.ones_like(kk),))[1])
    errs = []
    for h in hs:
        dy = dy_dk(jnp.asarray(k), jnp.asarray(h))
        errs.append(abs(float(dy) - exact))
    # With df/dt kept 10 steps (a quarter of the run at the coarsest step) the coarsest error is not yet
    # asymptotic (measured at k = 10: 8.8e-7, 3.2e-7, 4.1e-8, 7.3e-9, 9.2e-10): the order from the finer four.
    fit = slice(1, None) if solver.jacobian_reuse > 1 else slice(None)
    p = slope(hs[fit], errs[fit])
    print(f"k={k}: d y(T)/dk exact {exact:.6e}; errors {np.array(errs)}; order {p:.2f}")
    assert 2.6 < p < 3.4
    assert errs[-1] < 1e-6 * max(abs(exact), 1e-3)


def test_holding_w_fixed_needs_a_w_method():
    """The check above can fail: Rodas3's tangents with W held fixed converge at first order only."""
    k = 2.0
    exact = float(jax.grad(_forced_exact_jnp, argnums=1)(T_LIN, k, 1.0))

    @jax.jit
    def dy_dk(kk, h):
        def y_end(x):
            return diffrax.diffeqsolve(diffrax.ODETerm(_forced), _FrozenRodas3(), 0.0, T_LIN, h, jnp.asarray(1.0),
                                       args=x, stepsize_controller=diffrax.ConstantStepSize(), max_steps=1000,
                                       adjoint=diffrax.ForwardMode()).ys[-1]
        return jax.jvp(y_end, (kk,), (jnp.ones_like(kk),))[1]

    hs = T_LIN / np.array([40, 80, 160, 320, 640])
    errs = [abs(float(dy_dk(jnp.asarray(k), jnp.asarray(h))) - exact) for h in hs]
    assert slope(hs, errs) < 1.5


# --------------------------------------------------------------------------------------------------
# Plumbing
# --------------------------------------------------------------------------------------------------


@per_solver
def test_solver_declares_its_orders(solver):
    assert solver.order(None) == 3 and solver.error_order(None) == 3
    # the default, "auto": the W-method in the open loop; in the closed loop Rodas3, and the W-method
    # where forward-mode derivatives are taken
    assert isinstance(SolverConfig().make_solver(), Ros34pw2)
    assert isinstance(SolverConfig(adjoint="forward").make_solver(), Ros34pw2)
    assert isinstance(SolverConfig().make_solver(closed_loop=True), Rodas3)
    assert isinstance(SolverConfig(adjoint="forward").make_solver(closed_loop=True), Ros34pw2)
    assert isinstance(SolverConfig(solver="rodas3", adjoint="forward").make_solver(), Rodas3)
    assert isinstance(SolverConfig(solver="rodas3").make_solver(closed_loop=True), Rodas3)
    assert isinstance(SolverConfig(solver="ros34pw2").make_solver(), Ros34pw2)
    with pytest.raises(ValueError, match="unknown solver"):
        SolverConfig(solver="euler").make_solver()


@per_solver
def test_pytree_state_and_jump(solver):
    """A dict state (raveled inside the step) and a discontinuous forcing declared by jump_ts."""

    def f(t, y, args):
        u = jnp.where(t < 0.5, 0.0, 1.0)
        return {"a": -10.0 * y["a"] + u, "b": jnp.stack([y["a"], -y["b"][1]])}

    y0 = {"a": jnp.asarray(0.0), "b": jnp.array([0.0, 1.0])}
    ts = jnp.array([0.25, 0.75, 1.0])
    ctrl = diffrax.ClipStepSizeController(diffrax.PIDController(rtol=1e-9, atol=1e-12), jump_ts=jnp.array([0.5]))
    sol = diffrax.diffeqsolve(diffrax.ODETerm(f), solver, 0.0, 1.0, 1e-3, y0, saveat=diffrax.SaveAt(ts=ts),
                              stepsize_controller=ctrl, max_steps=10_000)
    assert sol.result == diffrax.RESULTS.successful
    t = np.asarray(ts)
    s = np.clip(t - 0.5, 0.0, None)
    a = (1 - np.exp(-10 * s)) / 10
    b0 = np.where(t < 0.5, 0.0, s / 10 - (1 - np.exp(-10 * s)) / 100)
    np.testing.assert_allclose(np.asarray(sol.ys["a"]), a, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(sol.ys["b"][:, 0]), b0, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(sol.ys["b"][:, 1]), np.exp(-t), rtol=1e-8)


def _jump_problem(solver):
    def f(t, y, args):
        u = jnp.where(t < 0.5, 0.0, 1.0)
        return {"a": -10.0 * y["a"] + u, "b": jnp.stack([y["a"], -y["b"][1]])}

    y0 = {"a": jnp.asarray(0.0), "b": jnp.array([0.0, 1.0])}
    ctrl = diffrax.ClipStepSizeController(diffrax.PIDController(rtol=1e-9, atol=1e-12), jump_ts=jnp.array([0.5]))
    return diffrax.diffeqsolve(diffrax.ODETerm(f), solver, 0.0, 1.0, 1e-3, y0,
                               saveat=diffrax.SaveAt(ts=jnp.array([0.25, 0.75, 1.0])), stepsize_controller=ctrl,
                               max_steps=10_000, throw=False)


@per_solver
def test_first_same_as_last_is_the_fresh_evaluation(solver):
    """With ``fsal`` (off by default) a step takes the field at its start from the step before; without,
    it evaluates it. The two give the same steps and the same solution to rounding, through a jump (where
    the step after must evaluate afresh) and the rejected steps after it. A solver that takes the
    carried value after the jump too (made_jump ignored) is caught by its error estimate only by
    rejecting steps until the stale value is harmless: the count of steps tells it apart."""
    import dataclasses

    assert not solver.fsal and not SolverConfig().make_solver().fsal
    a, b = _jump_problem(dataclasses.replace(solver, fsal=True)), _jump_problem(solver)
    assert a.result == b.result == diffrax.RESULTS.successful
    assert int(a.stats["num_steps"]) == int(b.stats["num_steps"])
    assert int(a.stats["num_rejected_steps"]) > 0
    for x, y in zip(jax.tree.leaves(a.ys), jax.tree.leaves(b.ys)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-12, atol=1e-15)

    class IgnoresJumps(type(solver)):
        def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
            return super().step(terms, t0, t1, y0, args, solver_state, False)

    c = _jump_problem(IgnoresJumps(fsal=True))
    steps = [(int(x.stats["num_steps"]), int(x.stats["num_rejected_steps"])) for x in (a, b, c)]
    print(f"steps (rejected): fsal {steps[0]}, without {steps[1]}, made_jump ignored {steps[2]}")
    assert int(c.stats["num_rejected_steps"]) > int(a.stats["num_rejected_steps"])


def _count_primitive(jaxpr, name):
    """How often primitive ``name`` occurs in ``jaxpr``, its sub-jaxprs (loops, conds, jits) included."""
    from jax.extend.core import ClosedJaxpr, Jaxpr

    n = 0
    for eqn in jaxpr.eqns:
        n += eqn.primitive.name == name
        for v in eqn.params.values():
            for j in (v if isinstance(v, (tuple, list)) else (v,)):
                if isinstance(j, (ClosedJaxpr, Jaxpr)):
                    n += _count_primitive(getattr(j, "jaxpr", j), name)
    return n


def test_the_w_method_takes_the_field_at_its_start_from_its_jacobian_pass():
    """A ROS34PW2 step takes the field at its start from the value of its Jacobian's forward-mode pass
    (with the field's tangents where it is differentiated: the sensitivity and adjoint tests check
    those) instead of evaluating it once more, and the field at its end in the stages' loop: counted by
    the primitives of a field that calls ``sin`` once, its program holds the field twice (the
    Jacobian's pass, the loop's body)."""
    term = diffrax.ODETerm(lambda t, y, k: -k * (y - jnp.sin(t)))

    def step(y, k):
        return Ros34pw2().step(term, 0.0, 0.1, y, k, None, False)[0]

    assert _count_primitive(jax.make_jaxpr(step)(jnp.ones(3), jnp.asarray(2.0)).jaxpr, "sin") == 2


# --------------------------------------------------------------------------------------------------
# Tracing: one trace of the step per structure (compile time, not numbers)
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("solver_cls", [Rodas3, Ros34pw2], ids=IDS)
def test_the_step_is_traced_once_per_solve_and_anew_for_another_structure(solver_cls, monkeypatch):
    """diffrax calls a solver's ``step`` more than once while tracing one solve (shape inference, the
    loop body; three times in the plant's solves); the Rosenbrock step's Python runs once, the other
    calls reuse its trace (without that, twice here). Another
    structure (the sparse LU, a longer state) traces its own step, and every solve still gives the
    answer of a linear system's exact solution to the tolerance."""
    traced = []
    original = solver_cls._step

    def counting(self, *args):
        traced.append((self.sparse, args[3].shape))
        return original(self, *args)

    monkeypatch.setattr(solver_cls, "_step", counting)
    a = jnp.asarray(A_LIN)

    def solve(solver, y0):
        term = diffrax.ODETerm(lambda t, y, args: args @ y)  # a new field: nothing cached from other tests
        return diffrax.diffeqsolve(term, solver, 0.0, T_LIN, 1e-3, y0, args=a[: y0.size, : y0.size],
                                   saveat=diffrax.SaveAt(t1=True), max_steps=4096,
                                   stepsize_controller=diffrax.PIDController(rtol=1e-8, atol=1e-8)).ys[-1]

    y0 = jnp.asarray(Y0_LIN)
    y1 = jax.jit(functools.partial(solve, solver_cls()))(y0)
    assert traced == [(False, (3,))]
    y1_sparse = jax.jit(functools.partial(solve, solver_cls(sparse=True)))(y0)
    y1_two = jax.jit(functools.partial(solve, solver_cls()))(y0[:2])
    assert traced == [(False, (3,)), (True, (3,)), (False, (2,))]
    exact = scipy.linalg.expm(A_LIN * T_LIN) @ Y0_LIN
    exact_two = scipy.linalg.expm(A_LIN[:2, :2] * T_LIN) @ Y0_LIN[:2]
    for y, e in ((y1, exact), (y1_sparse, exact), (y1_two, exact_two)):
        np.testing.assert_allclose(np.asarray(y), e, rtol=0, atol=1e-6)


# --------------------------------------------------------------------------------------------------
# The Jacobian kept over steps (Ros34pw2's jacobian_reuse)
# --------------------------------------------------------------------------------------------------


def test_a_kept_jacobian_of_a_linear_system_is_its_jacobian():
    """y' = A y: the Jacobian is A at every state, so keeping it changes nothing but rounding; on the
    nonlinear problem of the order test it does change the answer (the option is not a no-op)."""
    hs = jnp.asarray(T_LIN / 160)
    a = np.asarray(_solve_linear(hs, jnp.asarray(A_LIN), jnp.asarray(Y0_LIN), Ros34pw2()).ys)
    b = np.asarray(_solve_linear(hs, jnp.asarray(A_LIN), jnp.asarray(Y0_LIN), Ros34pw2(jacobian_reuse=7)).ys)
    np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-14)
    y0 = jnp.array([1.0, 0.5, -1.0])
    c = np.asarray(_solve_w(hs, y0, Ros34pw2()))
    d = np.asarray(_solve_w(hs, y0, Ros34pw2(jacobian_reuse=7)))
    assert np.max(np.abs(c - d)) > 1e-10


def test_the_jacobian_is_evaluated_afresh_at_its_age_after_a_jump_and_on_a_shorter_step():
    """The state's age: a step with the kept Jacobian ages it by one; the step at the limit, one after a
    jump and one shorter than the last accepted step evaluate it afresh (age 1), and then the step's
    answer is the default solver's, while with the kept one it is not."""
    term = diffrax.ODETerm(_w_field)
    args = jnp.asarray(A_W)
    solver, default = Ros34pw2(jacobian_reuse=3), Ros34pw2()

    def step(solver, t0, h, y, state, jump=False):
        y1, _, _, state, _ = solver.step(term, t0, t0 + h, y, args, state, jnp.asarray(jump))
        return y1, state

    y = jnp.array([1.0, 0.5, -1.0])
    state = solver.init(term, 0.0, 0.1, y, args)
    t, h = 0.0, 0.1
    ages = []
    for kind in ("first", "kept", "kept", "limit", "kept", "jump", "kept", "shorter", "kept", "longer"):
        h = {"shorter": 0.05, "longer": 0.2}.get(kind, h)
        y1, state = step(solver, t, h, y, state, jump=kind == "jump")
        ref, _ = step(default, t, h, y, default.init(term, t, t + h, y, args), jump=kind == "jump")
        ages.append(int(state[3]))
        same = np.allclose(np.asarray(y1), np.asarray(ref), rtol=1e-13, atol=1e-15)
        assert same == (kind in ("first", "limit", "jump", "shorter")), kind
        t, y = t + h, y1
    assert ages == [1, 2, 3, 1, 2, 1, 2, 1, 2, 3]


def _stiff_forced(t, y, p):
    """A_LIN's stiff system with a quadratic term scaled by p and a forcing: nonlinear, stiff (-1000)."""
    return jnp.asarray(A_LIN) @ y + p * y**2 * jnp.array([1.0, 0.0, 1.0]) + jnp.stack([jnp.sin(3 * t), 0.0 * t, 0.0 * t])


def _stiff_forced_np(t, y, p):
    return A_LIN @ y + p * y**2 * np.array([1.0, 0.0, 1.0]) + np.array([np.sin(3 * t), 0.0, 0.0])


def test_forward_derivatives_with_a_kept_jacobian_match_scipy():
    """d y(t) / d p by jax.jvp through an adaptive solve (ForwardMode) with the Jacobian kept up to 20
    steps, against central differences of scipy's Radau at rtol 1e-12: as close as the default's."""
    p0, y0, ts = 0.5, np.array([1.0, 0.5, -1.0]), np.array([0.3, 1.0, 2.0])

    def radau(p):
        r = scipy.integrate.solve_ivp(_stiff_forced_np, (0.0, T_LIN), y0, method="Radau", rtol=1e-12, atol=1e-14,
                                      t_eval=ts, args=(p,))
        assert r.success
        return r.y.T

    dp = 1e-5
    ref = (radau(p0 + dp) - radau(p0 - dp)) / (2 * dp)

    @functools.partial(jax.jit, static_argnames="solver")
    def dy_dp(p, solver):
        def ys(p):
            return diffrax.diffeqsolve(diffrax.ODETerm(_stiff_forced), solver, 0.0, T_LIN, 1e-4, jnp.asarray(y0),
                                       args=p, saveat=diffrax.SaveAt(ts=jnp.asarray(ts)),
                                       stepsize_controller=diffrax.PIDController(rtol=1e-8, atol=1e-10),
                                       max_steps=100_000, adjoint=diffrax.ForwardMode()).ys
        return jax.jvp(ys, (p,), (jnp.ones_like(p),))[1]

    errs = {}
    for name, solver in (("default", Ros34pw2()), ("kept 20", Ros34pw2(jacobian_reuse=20))):
        errs[name] = float(np.max(np.abs(np.asarray(dy_dp(jnp.asarray(p0), solver)) - ref)) / np.max(np.abs(ref)))
    print(f"d y / d p against scipy Radau's central differences, relative: {errs}")
    assert errs["default"] < 1e-5
    assert errs["kept 20"] < max(1e-5, 3 * errs["default"])


def test_a_kept_jacobian_is_refused_where_it_is_wrong():
    with pytest.raises(ValueError, match="jacobian_reuse=2 needs a W-method"):
        Rodas3(jacobian_reuse=2)
    with pytest.raises(ValueError, match="jacobian_reuse must be an integer >= 1"):
        Ros34pw2(jacobian_reuse=0)
    with pytest.raises(ValueError, match="jacobian_reuse=3 needs the W-method solver 'ros34pw2'"):
        SolverConfig(solver="rodas3", jacobian_reuse=3)
    with pytest.raises(ValueError, match="jacobian_reuse must be an integer >= 1"):
        SolverConfig(jacobian_reuse=1.5)
    # the sampled closed loop's "auto" solver is Rodas3 unless forward-mode derivatives are taken
    with pytest.raises(ValueError, match="jacobian_reuse=4 needs the W-method 'ros34pw2'"):
        SolverConfig(jacobian_reuse=4).make_solver(closed_loop=True)
    assert SolverConfig(jacobian_reuse=4).make_solver().jacobian_reuse == 4
    assert SolverConfig(jacobian_reuse=4, adjoint="forward").make_solver(closed_loop=True).jacobian_reuse == 4
    assert SolverConfig(jacobian_reuse=4, batched=True).make_solver().sparse
    assert SolverConfig().make_solver().jacobian_reuse == 1
