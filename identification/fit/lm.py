"""Levenberg-Marquardt on the exact Jacobian, with the loosened first iterations."""

from __future__ import annotations

import math
import time

import jax.numpy as jnp
import numpy as np

from identification.fit.result import FitState
from identification.fit.verdicts import BUDGET, FAILED, INTERRUPTED, STATIONARY, Stop


def check_stop(stop) -> None:
    """KeyboardInterrupt where the ``stop`` event is set (Ctrl-C in the command's main thread)."""
    if stop is not None and stop.is_set():
        raise KeyboardInterrupt


COST_ATOL = 1e-3
"""An improvement of the cost below this is no progress: the cost is half the sum of squared
normalised residuals, and moving a parameter by one standard error changes it by 0.5."""


MAX_U_STEP = 1.0  # largest Levenberg-Marquardt step in a transformed parameter (u = logit of its place in its bounds)


COARSE_FACTOR = 10.0
"""How much the solver's tolerances are loosened for the fit's first iterations: 10x (rtol 1e-5 for the
default 1e-6) halves an evaluation of the example fit (5.05 s against 2.44 s) with its Jacobian's columns
within 1 % and its Gauss-Newton step within 1 % of the fine ones; at 100x the bulk modulus's column was
53 % off (docs/benchmarks.md, the fit's loosened first iterations)."""

COARSE_ABOVE = 4.0
"""The loosened tolerances serve while the cost is above this many times the noise floor (half the
number of residuals, the cost of a right model with right noise levels)."""


def levenberg_marquardt(value_jac, u0, max_iterations, rtol, gtol, progress, *, state: FitState | None = None,
                        stop=None, coarse_factor: float = 1.0):
    """Levenberg-Marquardt on the exact Jacobian (Marquardt's diagonal scaling; the damping halves on
    success and grows 4x on failure). Each trial point is evaluated with its Jacobian, which an
    accepted step then reuses (one compiled function instead of two). It stops when an accepted step
    improves the cost by less than ``max(rtol * cost, COST_ATOL)``, or when a step fails where the
    undamped Gauss-Newton step's model decrease is less than that. Returns ``(u, history, stopped, t0)``;
    ``state`` (a :class:`FitState`) follows the accepted points, ``stop`` (an Event) ends it as Ctrl-C does.

    With ``coarse_factor`` above 1, ``value_jac(u, factor)`` takes the solver's tolerance factor, and the
    first iterations run at tolerances loosened by ``coarse_factor``, while the cost is above
    :data:`COARSE_ABOVE` times the noise floor: far from the minimum the step does not need the last
    digits of the simulation. The fit goes on at the given tolerances when the cost falls below that,
    or when the loosened fit would stop (converged, or no step lowering its cost), or when a loosened
    simulation fails; it stops only there. The first point evaluated at the given tolerances after the
    switch is compared with the last loosened cost; where it is not lower, the current point is
    evaluated again at the given tolerances before the damping grows. ``state.coarse_iterations``
    counts the loosened iterations at the start of the history."""
    t0 = time.perf_counter()
    u, history, lam = u0, [] if state is None else state.history, 1e-3
    stopped = Stop(BUDGET, f"{max_iterations} iterations")
    factor = float(coarse_factor)
    coarse_iterations = 0

    def evaluate(v):
        check_stop(stop)
        r, ok, jac = value_jac(v) if coarse_factor == 1.0 else value_jac(v, factor)
        r, jac = np.asarray(r), np.asarray(jac)
        ok = bool(ok) and bool(np.all(np.isfinite(r)))
        return r, jac, 0.5 * float(r @ r) if ok else math.inf

    def reached(u, r, ok, jac):
        if state is not None:
            state.reached(u, r, ok, jac)
            state.coarse_iterations = coarse_iterations

    def at_given_tolerances(u):
        """On at the given tolerances from ``u``: its residuals, Jacobian and cost evaluated there."""
        nonlocal factor
        factor = 1.0
        r, jac, value = evaluate(u)
        reached(u, r, math.isfinite(value), jac)
        return r, jac, value

    try:
        r, jac, value = evaluate(u)
        if not math.isfinite(value) and factor != 1.0:  # a loosened simulation that fails: the given tolerances
            factor = 1.0
            r, jac, value = evaluate(u)
        stale = False  # the current point's value is the loosened one, the trials' the given tolerances'
        reached(u, r, math.isfinite(value), jac)
        it = 0
        while it < max_iterations:
            history.append(value)
            if factor != 1.0:
                coarse_iterations += 1
                if state is not None:
                    state.coarse_iterations = coarse_iterations
            if progress is not None:
                progress(it, value)
            it += 1
            if not math.isfinite(value):
                stopped = Stop(FAILED, "the simulation failed at the initial parameters" if it == 1 else
                               "the simulation failed at the given tolerances where the loosened one solved")
                break
            if factor != 1.0 and value < COARSE_ABOVE * 0.5 * r.size:
                factor, stale = 1.0, True
            g = jac.T @ r
            if np.linalg.norm(g) < gtol and factor == 1.0 and not stale:
                stopped = Stop(STATIONARY, "gradient below gtol")
                break
            h = jac.T @ jac
            d = np.diag(h).copy()
            d[d <= 0] = 1.0
            at_minimum = refresh = False
            for _ in range(12):
                step = -np.linalg.solve(h + lam * np.diag(d), g)
                # At most MAX_U_STEP in any transformed parameter per step: a longer one can carry a
                # parameter into the flat end of its bounds' sigmoid, where its Jacobian column
                # vanishes and no later step brings it back (a 0.08 s rig record's internal leak area
                # ran to its lower bound at cost 466, where the minimum is at 243).
                step *= min(1.0, MAX_U_STEP / max(float(np.max(np.abs(step))), 1e-300))
                trial = u + jnp.asarray(step)
                r_t, jac_t, c = evaluate(trial)
                if c < value:
                    lam = max(lam / 2.0, 1e-9)
                    break
                if stale or (factor != 1.0 and not math.isfinite(c)):
                    # Compared with a loosened cost, or a loosened simulation failed: the current point
                    # at the given tolerances, then the step again (the damping unchanged).
                    refresh = True
                    break
                # A failed step where even the undamped Gauss-Newton step's model decrease is below what
                # counts as progress (the test on an accepted step's improvement, below): no damping
                # can help, so stop here. Without this, at a minimum to the solver's accuracy every
                # trial was evaluated until the damping had grown 4^12 times (the example fit once
                # spent 12 evaluations there). (The damped step's own model decrease is no measure: a
                # heavily damped step is short anywhere, and stopping on it ended a fit far from its
                # minimum.)
                full = -np.linalg.lstsq(h, g, rcond=None)[0]
                if -float(g @ full + 0.5 * full @ h @ full) < max(rtol * value, COST_ATOL):
                    at_minimum = True
                    break
                lam *= 4.0
            else:
                if factor == 1.0:
                    stopped = Stop(STATIONARY, "no step lowers the cost (at a minimum to the solver's accuracy)")
                    break
                refresh = True  # the loosened fit is stuck: on at the given tolerances
            if at_minimum and factor != 1.0:
                at_minimum, refresh = False, True
            if at_minimum:
                stopped = Stop(STATIONARY, "no step lowers the cost, nor could one by the model (at a minimum to "
                                           "the solver's accuracy)")
                break
            if refresh:
                stale = False
                r, jac, value = at_given_tolerances(u)
                continue
            improvement = value - c
            u, r, jac, value = trial, r_t, jac_t, c
            stale = False
            reached(u, r, True, jac)
            if improvement < max(rtol * value, COST_ATOL):
                if factor != 1.0:  # converged at the loosened tolerances: on at the given ones
                    r, jac, value = at_given_tolerances(u)
                    continue
                history.append(value)
                stopped = Stop(STATIONARY, "cost changed less than rtol")
                break
    except KeyboardInterrupt:
        stopped = Stop(INTERRUPTED, "interrupted (best parameters so far kept)")
    return u, history, stopped, t0
