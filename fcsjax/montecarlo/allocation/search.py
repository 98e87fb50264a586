"""The allocation: the evaluations of the smooth quantile and its gradient, the zero-width check, the
common factor and SLSQP (:func:`allocate`)."""

from __future__ import annotations

import dataclasses
import math
import sys
import time

import numpy as np

from fcsjax.montecarlo.allocation.figure import ClosedLoopFigure
from fcsjax.montecarlo.allocation.limit import FEASIBLE, WEIGHT_MASS, AllocationError, Limit, format_value, parse_limit
from fcsjax.montecarlo.allocation.quantiles import smooth_quantile
from fcsjax.montecarlo.sampling import scores
from fcsjax.montecarlo.spec import Spec
from fcsjax.physics import params as params_tree

# --------------------------------------------------------------------------------------------------
# The allocation
# --------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Evaluation:
    """The figure's quantile at one set of ratios (one per tolerance of the file)."""

    ratios: np.ndarray
    quantile: float  # the smooth (Harrell-Davis) quantile
    percentile: float  # numpy.percentile of the same samples
    gradient: np.ndarray  # dQ/dr per tolerance
    failed: int
    differentiated: int  # samples run through the Jacobian program
    mass: float  # the share of the quantile's weight they carry
    cost: float
    figures: np.ndarray  # per sample (NaN where failed)


@dataclasses.dataclass
class Allocation:
    spec: Spec
    limit: Limit
    scenario: str
    n: int
    seed: int
    before: Evaluation
    after: Evaluation
    common: Evaluation
    common_factor: float
    bounds: np.ndarray  # (T, 2) ratio bounds used (physical caps included)
    physical_cap: np.ndarray  # (T,) largest ratio keeping every draw within its parameter's bounds
    evaluations: int
    iterations: int
    message: str
    wall_s: float
    history: list


def costs(spec: Spec, ratios) -> np.ndarray:
    """Each tolerance's cost at ``ratios`` times its width."""
    r = np.asarray(ratios, dtype=float)
    return np.array([t.cost_fixed + t.cost / ri for t, ri in zip(spec.tolerances, r)])


def sample_values(spec: Spec, z: np.ndarray, ratios) -> np.ndarray:
    """The ``(n, k)`` SI values of the draws ``z`` (:func:`scores`) with each tolerance at ``ratios``."""
    x = np.empty_like(z)
    for t, r in zip(spec.tolerances, ratios):
        for j in t.variables:
            x[:, j] = spec.variables[j].scaled(z[:, j], r)
    return x


def physical_caps(spec: Spec, z: np.ndarray) -> np.ndarray:
    """Per tolerance, 0.99 of the largest ratio at which no draw (of any seed, for a bounded
    distribution; of ``z`` and to 4.5 sigma for a normal one) leaves its parameter's physical bounds."""
    caps = []
    for t in spec.tolerances:
        cap = math.inf
        for j in t.variables:
            v = spec.variables[j]
            if v.distribution == "lognormal":  # positive at any ratio; an upper bound is not checked
                continue
            bound = v.score_bound()
            zmax = bound if bound is not None else max(4.5, float(np.max(np.abs(z[:, j]))))
            step = abs(v.scaled(zmax, 1.0) - v.nominal)  # value change per unit ratio at the extreme score
            if step == 0:
                continue
            for target in v.targets:
                meta = params_tree.field_meta(spec.nominal, target)
                lo, hi = meta.get("lo"), meta.get("hi")
                if lo is not None:
                    cap = min(cap, (v.nominal - lo) / step)
                if hi is not None:
                    cap = min(cap, (hi - v.nominal) / step)
        caps.append(0.99 * cap)
    return np.array(caps)


def _progress(line: str) -> None:
    print(f"fcsjax: allocate: {line}", file=sys.stderr, flush=True)


def evaluate(spec: Spec, z: np.ndarray, ratios, figure, limit: Limit) -> Evaluation:
    """The smooth quantile of ``figure`` over the draws ``z`` at ``ratios`` and its gradient with respect
    to the ratios: every sample run forward, the samples carrying :data:`WEIGHT_MASS` of the quantile's
    weight differentiated (:meth:`ClosedLoopFigure.jacobian`), the chain rule through the draws."""
    r = np.asarray(ratios, dtype=float)
    n = z.shape[0]
    p = limit.percentile / 100.0
    tols = spec.tolerances
    x = sample_values(spec, z, r)
    f, ok = figure.values(x)
    ok = ok & np.isfinite(f)
    if ok.sum() < 10:
        raise AllocationError(f"only {int(ok.sum())} of {n} samples solved at ratios {np.round(r, 4).tolist()}")
    idx = np.flatnonzero(ok)
    q, w = smooth_quantile(f[idx], p)
    order = np.argsort(-w)
    k = int(np.searchsorted(np.cumsum(w[order]), WEIGHT_MASS)) + 1
    rows = idx[order[:k]]
    fj, g, okj = figure.jacobian(x[rows])
    if not okj.all():
        raise AllocationError(f"the figure's gradient failed on {int((~okj).sum())} of the {k} samples "
                              "next to the quantile")
    agree = np.max(np.abs(fj - f[rows])) / max(np.max(np.abs(f[rows])), 1e-300)
    if agree > 1e-4:
        raise AllocationError(f"the figure's gradient program and the Monte Carlo disagree by {agree:.2e} "
                              "(relative) on the same samples")
    dx_dr = np.zeros((k, len(tols), z.shape[1]))
    for ti, t in enumerate(tols):
        for j in t.variables:
            dx_dr[:, ti, j] = spec.variables[j].d_scaled(z[rows, j], r[ti])
    grad = np.einsum("i,ij,itj->t", w[order[:k]], g, dx_dr)
    full = np.full(n, np.nan)
    full[idx] = f[idx]
    e = Evaluation(ratios=r, quantile=q, percentile=float(np.percentile(f[idx], limit.percentile)),
                   gradient=grad, failed=int(n - ok.sum()), differentiated=k, mass=float(np.sum(w[order[:k]])),
                   cost=float(costs(spec, r).sum()), figures=full)
    return e


def zero_width_quantile(spec: Spec, z: np.ndarray, free: np.ndarray, figure, limit: Limit) -> float:
    """The limit's percentile of ``figure`` with every allocatable tolerance at zero width and the held
    ones at theirs: the best any allocation can do. Forward runs only; one sample (the nominal design)
    where every tolerance is allocatable."""
    x = sample_values(spec, z, np.where(free, 0.0, 1.0))
    rows = x[:1] if free.all() else x
    f, ok = figure.values(rows)
    ok = ok & np.isfinite(f)
    if not ok.any() or (not free.all() and ok.sum() < 10):
        raise AllocationError(f"{limit.text}: the design with every allocatable tolerance at zero width did not "
                              "solve")
    if free.all():
        return float(f[0])
    return float(smooth_quantile(f[ok], limit.percentile / 100.0)[0])


def allocate(spec: Spec, limit: Limit | str, *, n: int = 1000, scenario: str = "step", seed: int | None = None,
             figure=None, max_evaluations: int = 40, ftol: float = 1e-3, chunk_size: int | None = None,
             progress=_progress) -> Allocation:
    """Allocate the widths of ``spec``'s tolerances for ``limit`` (see the module's docstring).

    ``figure`` evaluates the figure on rows of values (default :class:`ClosedLoopFigure`); anything with
    its ``values(x) -> (f, ok)`` and ``jacobian(x) -> (f, df/dx, ok)`` will do (the tests use analytic
    ones). ``ftol``: SLSQP's tolerance on the relative cost (the cost is flat at its optimum: 1e-3 of
    it leaves the ratios some per cent off the optimum's). Raises AllocationError where the limit
    cannot be met within the bounds.
    """
    from scipy import optimize

    t_start = time.perf_counter()
    limit = parse_limit(limit) if isinstance(limit, str) else limit
    progress = progress or (lambda line: None)
    if n < 10:
        raise AllocationError(f"--n {n}: at least 10 samples")
    tols = spec.tolerances
    free = np.array([t.allocate for t in tols])
    if not free.any():
        raise AllocationError(f"{spec.source}: every tolerance has allocate = false: nothing to allocate")
    if figure is None:
        figure = ClosedLoopFigure(spec, scenario, limit.figure, chunk_size)
    seed = spec.seed if seed is None else int(seed)
    z = scores(spec, n, seed)
    cap = physical_caps(spec, z)
    lo = np.array([t.ratio_min for t in tols])
    hi = np.minimum([t.ratio_max for t in tols], np.maximum(cap, 1.0))
    hi = np.maximum(hi, lo)
    cache: dict = {}
    history: list = []
    budget = [math.inf]

    def at_ratios(ratios) -> Evaluation:
        r = np.asarray(ratios, dtype=float)
        key = tuple(np.round(r, 12))
        if key in cache:
            return cache[key]
        if len(history) >= budget[0]:
            raise _Budget
        e = evaluate(spec, z, r, figure, limit)
        cache[key] = e
        history.append(e)
        progress(f"evaluation {len(history)}: {limit.figure} p{limit.percentile:g} = "
                 f"{format_value(e.quantile, limit.unit)} (target {format_value(limit.target, limit.unit)}), "
                 f"cost {e.cost:.4g}, {e.differentiated} samples differentiated")
        return e

    before = at_ratios(np.ones(len(tols)))
    if limit.excess(before.quantile) > FEASIBLE:
        floor = zero_width_quantile(spec, z, free, figure, limit)
        if limit.excess(floor) > FEASIBLE:  # no narrowing reaches the limit: refused before the search
            held = "; the tolerances with allocate = false at their widths" if not free.all() else ""
            raise AllocationError(
                f"{limit.text}: cannot be met: with every allocatable tolerance at zero width (the nominal "
                f"design{held}), {limit.figure} p{limit.percentile:g} is {format_value(floor, limit.unit)}, "
                f"past the limit; no allocation narrows it further")

    # The common factor c (every allocatable ratio c, the others 1): Newton in log c on Q = L,
    # safeguarded by bisection inside the bracket found so far.
    def at(c):
        return np.where(free, c, 1.0)

    lc, e = 0.0, before
    bracket = [-math.inf, math.inf]  # log c within the limit / past it
    for _ in range(25):
        ex = limit.excess(e.quantile)
        if abs(ex) <= FEASIBLE:
            break
        past = ex > 0
        if past:
            bracket[1] = min(bracket[1], lc)
        else:
            bracket[0] = max(bracket[0], lc)
        slope = float(np.dot(e.gradient[free], e.ratios[free]))  # dQ/dlog c
        step = -(e.quantile - limit.target) / slope if slope != 0 else math.nan
        new = lc + step if math.isfinite(step) else math.nan
        lo_b, hi_b = bracket
        if not (math.isfinite(new) and lo_b < new < hi_b):
            if math.isfinite(lo_b) and math.isfinite(hi_b):
                new = 0.5 * (lo_b + hi_b)
            else:
                new = lc + (-1.0 if past else 1.0) * math.log(2.0)
        lc = float(np.clip(new, math.log(1e-3), math.log(1e3)))
        e = at_ratios(at(math.exp(lc)))
        if lc <= math.log(1e-3) + 1e-12 and limit.excess(e.quantile) > FEASIBLE:
            raise AllocationError(
                f"{limit.text}: cannot be met: with every allocatable tolerance at 1/1000 of its width, "
                f"{limit.figure} p{limit.percentile:g} is still {format_value(e.quantile, limit.unit)} (the tolerances held "
                "at their widths, allocate = false, or the nominal design, exceed it)")
    else:
        raise AllocationError(f"{limit.text}: the common factor did not converge "
                              f"(last {format_value(e.quantile, limit.unit)})")
    common, c = e, math.exp(lc)

    # SLSQP over log r of the allocatable tolerances.
    fi = np.flatnonzero(free)
    c0 = float(before.cost)
    held = np.ones(len(tols))

    def full_ratios(u):
        r = held.copy()
        r[fi] = np.exp(u)
        return r

    def objective(u):
        r = full_ratios(u)
        cs = costs(spec, r)
        grad = -np.array([tols[i].cost / r[i] for i in fi])  # d cost / d log r
        return cs.sum() / c0, grad / c0

    def constraint(u):
        return -limit.excess(at_ratios(full_ratios(u)).quantile)

    def constraint_jac(u):
        e = at_ratios(full_ratios(u))
        r = full_ratios(u)
        return -limit.sign * e.gradient[fi] * r[fi] / abs(limit.value)

    u0 = np.clip(np.full(fi.size, lc), np.log(lo[fi]), np.log(hi[fi]))
    message, iterations = "", 0
    budget[0] = len(history) + max_evaluations
    try:
        res = optimize.minimize(objective, u0, jac=True, method="SLSQP",
                                bounds=list(zip(np.log(lo[fi]), np.log(hi[fi]))),
                                constraints=[dict(type="ineq", fun=constraint, jac=constraint_jac)],
                                options=dict(maxiter=max_evaluations, ftol=ftol))
        message, iterations = str(res.message), int(res.nit)
        final = at_ratios(full_ratios(np.clip(res.x, np.log(lo[fi]), np.log(hi[fi]))))
    except _Budget:
        message, final = f"stopped after {max_evaluations} evaluations", None
    feasible = [h for h in history if limit.excess(h.quantile) <= FEASIBLE
                and np.all(h.ratios >= lo * (1 - 1e-9)) and np.all(h.ratios <= hi * (1 + 1e-9))]
    if not feasible:
        raise AllocationError(f"{limit.text}: no ratios within the bounds met the limit ({message})")
    # SLSQP's answer where it meets the limit; else the cheapest evaluated ratios that do (a point the
    # search only passed through may sit a little past the limit, within FEASIBLE, and off the optimum).
    after = final if any(final is h for h in feasible) else min(feasible, key=lambda h: h.cost)
    return Allocation(spec=spec, limit=limit, scenario=scenario, n=n, seed=seed, before=before, after=after,
                      common=common, common_factor=c, bounds=np.stack([lo, hi], axis=1), physical_cap=cap,
                      evaluations=len(history), iterations=iterations, message=message,
                      wall_s=time.perf_counter() - t_start, history=history)


class _Budget(Exception):
    pass
