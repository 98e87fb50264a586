"""The global step: each fitted parameter scanned across its bounds, descents from the lines'
other dips, the fit going on from a lower minimum (:func:`global_step`)."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from identification.fit.lm import check_stop, levenberg_marquardt
from identification.fit.result import FitState
from identification.fit.verdicts import BUDGET, INTERRUPTED, STATIONARY, Stop, noise_test


def at_point(state: FitState, u, value_jac):
    """``(r, ok, jac)`` at ``u``: the state's own where it holds that point, else evaluated."""
    if state.u is not None and np.array_equal(np.asarray(state.u), np.asarray(u)):
        return state.r, state.ok, state.jac
    r, ok, jac = value_jac(u)
    return np.asarray(r), bool(ok), np.asarray(jac)


def search_if_needed(residuals, u, stopped: Stop, everything, global_search: str, **kw):
    """:func:`global_step` from a descent's end ``u`` where ``global_search`` asks for it: ``"always"``
    after a descent that reached a minimum, ``"auto"`` where that minimum's residuals also fail the
    noise test (:func:`noise_test`), ``"off"`` never. Returns ``(u, stopped, searched)``, ``searched``
    None where no global step ran."""
    if stopped.kind != STATIONARY or global_search == "off":
        return u, stopped, None
    at_u = at_point(kw["state"], u, residuals.with_jacobian)
    if global_search == "auto" and noise_test(at_u[0], len(everything))["consistent"]:
        return u, stopped, None
    return global_step(residuals, u, at_u, everything, first=stopped, exhaustive=global_search == "always", **kw)


GLOBAL_SEARCH = ("auto", "always", "off")

GLOBAL_POINTS = 20
"""Scan points per fitted parameter in each round of the global step, evenly spread over its bounds in
the fit's transformed coordinate (log-even for positive bounds): over 0.3-5 GPa of bulk modulus a
ratio of 1.15 between neighbours."""

GLOBAL_ROUNDS = 3  # rounds of the global step at most (each after a lower minimum was found)
GLOBAL_REFINE = 3  # refinements per round at most (from the lowest of the lines' other minima)
GLOBAL_BETTER = 0.5
"""A minimum is lower only by more than this much cost: half the change that one standard error of a
parameter makes, below which two minima fit the records equally well."""


def _scan_line(points: int) -> np.ndarray:
    """The transformed coordinates of ``points`` places evenly spread over a parameter's bounds: the
    midpoints of ``points`` equal parts of the logistic's range."""
    s = (np.arange(points) + 0.5) / points
    return np.log(s / (1.0 - s))


def scan_points(u, points: int) -> np.ndarray:
    """Rows of ``u`` with one coordinate at a time moved to each of :func:`_scan_line`'s ``points``
    places, parameter by parameter."""
    u = np.asarray(u, dtype=float)
    line = _scan_line(points)
    rows = np.repeat(u[None, :], u.size * points, axis=0)
    for j in range(u.size):
        rows[j * points:(j + 1) * points, j] = line
    return rows


def line_minima(costs, u, points: int) -> list:
    """The scan points (indices into :func:`scan_points`' rows) that are local minima of their
    parameter's line, other than the one of the basin ``u`` is in (the line's minimum nearest ``u``'s
    own coordinate), lowest cost first. A valley of the cost that runs askew to the lines (the bulk
    modulus's with the valve's area gradient) leaves its line minimum well above the minimum ``u``
    stands at: what counts is a separate dip along the line, which a descent from it then follows."""
    u = np.asarray(u, dtype=float)
    line = _scan_line(points)
    found = []
    for j in range(u.size):
        c = np.asarray(costs[j * points:(j + 1) * points])
        padded = np.concatenate([[np.inf], c, [np.inf]])
        dips = [i for i in range(points) if np.isfinite(c[i]) and c[i] <= padded[i] and c[i] <= padded[i + 2]]
        if not dips:
            continue
        own = min(dips, key=lambda i: abs(line[i] - u[j]))
        found += [j * points + i for i in dips if i != own]
    return sorted(found, key=lambda k: costs[k])


def global_step(residuals, u, at_u, everything, *, state: FitState, stop, log, points: int, max_iterations: int,
                rtol: float, gtol: float, coarse_factor: float, first: Stop, exhaustive: bool = False):
    """From the minimum ``u`` (its ``(r, ok, jac)`` in ``at_u``) of a descent that stopped with
    ``first``: scan each fitted parameter across its bounds with the others held (:func:`scan_points`,
    residuals only, at the loosened tolerances of the descent's first iterations), descend again by
    Levenberg-Marquardt from the lowest of the lines' other minima (:func:`line_minima`, up to
    :data:`GLOBAL_REFINE` of them), and go on from the first minimum lower by more than
    :data:`GLOBAL_BETTER`; at most :data:`GLOBAL_ROUNDS` rounds, ending at a round that finds no lower
    minimum, or (unless ``exhaustive``) at a lower minimum whose residuals pass the noise test
    (:func:`noise_test`). A descent that spends its ``max_iterations`` at a lower cost than the
    minimum's ends the step there, its stop the budget's (the fit's status then says so).

    Returns ``(u, stop, searched)``: the lowest minimum, why its descent ended, and a summary
    (``evaluations``, ``refinements``, ``rounds``, ``improved``, ``first_cost``, ``minima``: each
    refinement's start, end and cost in SI). ``state`` moves to each lower minimum (with the lower
    descent's costs added to its history), so that Ctrl-C keeps the best point. Why lines, one
    parameter at a time: the records' multimodality is along the wave speed's (the lines' quarter-wave
    modes move through the band with the bulk modulus), and a line costs ``points`` forward runs per
    parameter where a grid over all of them would cost ``points ** p``."""
    value_jac = residuals.with_jacobian
    r, _, _ = at_u
    value = 0.5 * float(np.asarray(r) @ np.asarray(r))

    def x_of(v):
        return [float(fp.to_x(v[j])) for j, fp in enumerate(everything)]

    searched = dict(points_per_parameter=points, evaluations=0, refinements=0, rounds=0, improved=False,
                    first_cost=value, minima=[])
    say = log if log is not None else (lambda line: None)
    stopped = first
    try:
        for _ in range(GLOBAL_ROUNDS):
            searched["rounds"] += 1
            rows = scan_points(u, points)
            costs = np.full(rows.shape[0], math.inf)
            say(f"global step: scanning {rows.shape[0]} points ({points} per parameter across its bounds) about "
                f"the minimum at cost {value:.4g}")
            for k, row in enumerate(rows):
                check_stop(stop)
                rk, ok = residuals.loosened(jnp.asarray(row), coarse_factor)
                rk = np.asarray(rk)
                if bool(ok) and np.all(np.isfinite(rk)):
                    costs[k] = 0.5 * float(rk @ rk)
                searched["evaluations"] += 1
            starts = line_minima(costs, u, points)
            lower = None
            for k in starts[:GLOBAL_REFINE]:
                j = k // points
                inner = FitState()
                v, hist, why, _ = levenberg_marquardt(value_jac, jnp.asarray(rows[k]), max_iterations, rtol, gtol, None,
                                                      state=inner, stop=stop, coarse_factor=coarse_factor)
                searched["refinements"] += 1
                cost = 0.5 * float(inner.r @ inner.r) if inner.u is not None and inner.ok else math.inf
                searched["minima"].append(dict(start=x_of(rows[k]), estimate=x_of(v), cost=cost,
                                               iterations=len(hist), stopped=why.message))
                say(f"global step: from {everything[j].name} = {float(everything[j].to_x(rows[k][j])):.4g} (scan cost "
                    f"{costs[k]:.4g}): a minimum at cost {cost:.4g} after {len(hist)} iterations")
                if why.kind == INTERRUPTED:
                    raise KeyboardInterrupt
                if why.kind in (STATIONARY, BUDGET) and cost < value - GLOBAL_BETTER:
                    lower = (v, why, inner, hist, cost)
                    break
            if lower is None:
                break
            u, stopped, inner, hist, value = lower
            state.reached(inner.u, inner.r, inner.ok, inner.jac)
            state.history.extend(hist)
            searched["improved"] = True
            if stopped.kind == BUDGET:
                break  # lower, but not yet a minimum: the status says the budget ran out
            if not exhaustive and noise_test(inner.r, len(everything))["consistent"]:
                break  # a minimum the data support: no further round needed
    except KeyboardInterrupt:
        stopped = Stop(INTERRUPTED, "interrupted in the global step (the lowest minimum so far kept)")
        u = state.u if state.u is not None else u
    searched["final_cost"] = value
    return u, stopped, searched
