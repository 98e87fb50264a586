"""Tolerance allocation: the widths of the tolerances that cost least while a percentile of a Monte
Carlo figure stays within a limit (``fcsjax allocate``, :mod:`fcsjax.cli.allocate`).

The problem. Tolerance ``t`` of the file, held at ``r_t`` times its width, costs ``cost_fixed_t +
cost_t / r_t`` (the file's ``cost`` and ``cost_fixed``; 1 and 0 where not given). The allocation
minimises the total over the ratios ``r`` within their bounds (the file's ``width_min`` and
``width_max``, 0.1x and 2x by default, and never so wide that a draw leaves its parameter's physical
bounds) subject to a limit on a percentile of a figure, e.g. ``force_fight_peak_N p99 <= 15 kN``.

Reparameterised samples. ``n`` draws are made once, as standard scores ``z`` (:func:`scores`, the
file's sampling method, correlations and seed); at ratios ``r`` sample ``i`` has variable ``v`` at
``nominal_v + r_t(v) * scale_v * z_iv`` (``nominal * exp(r * sigma * z)`` for a lognormal one), so the
samples move smoothly with the widths and so does the figure of each sample.

Smooth quantile. The percentile is the Harrell-Davis estimate :func:`smooth_quantile`, a weighted
sum of the order statistics with Beta weights: continuous in the samples' figures (a plain empirical
percentile jumps from one order statistic to the next), and its gradient is the weighted sum of the
gradients of the samples it weighs. Its weights fall off fast away from the quantile: for p99 of 1000
samples, the 32 samples next to it carry all but 1e-6 of them, and only those samples are
differentiated.

Per-sample gradients. Every sample is run forward by the Monte Carlo's own chunk program; the
samples that carry the quantile's weight are run again by :func:`fcsjax.montecarlo.programs.
figure_jacobian`, forward mode through the closed loop's stiff solver, which gives each one's figure
and its gradient with respect to every sampled variable; the chain rule through the reparameterised
draws gives ``dQ/dr``.

The search. SLSQP (scipy) over ``log r`` of the allocatable tolerances, from the common-factor
solution: the cost and its gradient are analytic, the constraint ``Q(r) <= L`` is evaluated (with its
gradient) by the Monte Carlo. The answer is SLSQP's point where it meets the limit to 0.1 %, else
the cheapest ratios evaluated that do: never dearer than the common factor where that lies within the bounds. The common factor is
computed first, by Newton's method in ``log c`` on ``Q(c r0) = L`` with all allocatable ratios one
factor ``c``: the baseline the result is compared with, and SLSQP's start. Where the file's widths
break the limit, the figure with every allocatable width at zero (:func:`zero_width_quantile`) is run
first, and a limit it breaks too is refused before any search.

Verification. The allocated tolerance file is written, read back and run by :func:`run_montecarlo`
with another seed; its percentile (the Monte Carlo's own, ``numpy.percentile``) is reported with a
distribution-free 95 % interval (:func:`quantile_interval`).
"""

from __future__ import annotations

import copy
import dataclasses
import math
import re
import sys
import time
from pathlib import Path

import numpy as np

from fcsjax.files import toml as toml_files
from fcsjax.montecarlo.programs import figure_jacobian
from fcsjax.montecarlo.run import run_montecarlo
from fcsjax.montecarlo.sampling import scores
from fcsjax.montecarlo.spec import Spec, loads
from fcsjax.physics import params as params_tree, units

MAGNITUDES = ("force_fight_peak_N", "force_fight_rms_N", "force_fight_initial_abs_N", "force_fight_final_abs_N",
              "lug_1_peak_N", "lug_2_peak_N", "lug_load_peak_N", "surface_error_peak_deg", "surface_error_final_abs_deg")
"""The figures that are magnitudes (peaks, rms, absolute values): none can be kept below a negative limit."""

FIGURES = {
    "force_fight_peak_N": ("force_fight_peak_N", False, "N"),
    "force_fight_rms_N": ("force_fight_rms_N", False, "N"),
    "force_fight_initial_abs_N": ("force_fight_initial_N", True, "N"),
    "force_fight_final_abs_N": ("force_fight_final_N", True, "N"),
    "lug_1_peak_N": ("lug_1_peak_N", False, "N"),
    "lug_2_peak_N": ("lug_2_peak_N", False, "N"),
    "lug_load_peak_N": ("lug_load_peak_N", False, "N"),
    "surface_error_peak_deg": ("surface_error_peak_deg", False, "deg"),
    "surface_error_final_abs_deg": ("surface_error_final_deg", True, "deg"),
    "pressure_max_Pa": ("pressure_max_Pa", False, "Pa"),
    "pressure_min_Pa": ("pressure_min_Pa", False, "Pa"),
}
"""The figures a limit may name (as ``summary.json`` names them): ``(metric, absolute value, unit)``."""

FEASIBLE = 1e-3
"""Relative excess over the limit within which ratios count as meeting it (the root finds' tolerance)."""

WEIGHT_MASS = 1.0 - 1e-6
"""The share of the smooth quantile's weight whose samples are differentiated."""


class AllocationError(ValueError):
    """A limit that cannot be read or met, or an allocation that cannot go on: one line."""


# --------------------------------------------------------------------------------------------------
# The limit
# --------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Limit:
    """``figure pP <= value`` (or ``>=``): ``value`` in the figure's unit (N, deg or Pa). The allocation
    aims at :attr:`target`, ``margin`` (a fraction of the value) inside it."""

    figure: str
    percentile: float
    bound: str
    value: float
    text: str
    margin: float = 0.0

    @property
    def sign(self) -> float:
        return 1.0 if self.bound == "<=" else -1.0

    @property
    def target(self) -> float:
        return self.value - self.sign * self.margin * abs(self.value)

    @property
    def metric(self) -> tuple[str, bool]:
        name, absolute, _ = FIGURES[self.figure]
        return name, absolute

    @property
    def unit(self) -> str:
        return FIGURES[self.figure][2]

    def excess(self, q: float) -> float:
        """How far ``q`` is past the target, relative to the limit (negative: within it)."""
        return self.sign * (q - self.target) / abs(self.value)

    def excess_stated(self, q: float) -> float:
        """How far ``q`` is past the limit itself (the margin aside), relative to it."""
        return self.sign * (q - self.value) / abs(self.value)


def with_margin(limit: Limit, margin: float) -> Limit:
    """``limit`` aimed at ``margin`` (a fraction) inside its value."""
    return dataclasses.replace(limit, margin=float(margin))


def parse_limit(text: str) -> Limit:
    """``"force_fight_peak_N p99 <= 15 kN"`` read into a :class:`Limit` (AllocationError, one line)."""
    m = re.match(r"^\s*([A-Za-z0-9_]+)\s+p(\d+(?:\.\d*)?)\s*(<=|>=)\s*(.+?)\s*$", str(text))
    if not m:
        raise AllocationError(f"--limit {text!r}: expected 'FIGURE pP <= VALUE', e.g. "
                              "'force_fight_peak_N p99 <= 15 kN'")
    figure, p, bound, raw = m.group(1), float(m.group(2)), m.group(3), m.group(4)
    if figure not in FIGURES:
        raise AllocationError(f"--limit {text!r}: unknown figure {figure!r} (choose from {', '.join(FIGURES)})")
    if not 0.0 < p < 100.0:
        raise AllocationError(f"--limit {text!r}: the percentile p{m.group(2)} must lie strictly between 0 and 100")
    unit = FIGURES[figure][2]
    si = "rad" if unit == "deg" else unit
    try:
        value = float(units.toml_quantity(raw, si))
    except units.UnitError as e:
        raise AllocationError(f"--limit {text!r}: {e}") from None
    if unit == "deg":
        value = math.degrees(value)
    if value == 0.0:
        raise AllocationError(f"--limit {text!r}: a limit of zero (the relative tolerances need a nonzero one)")
    if figure in MAGNITUDES and value < 0.0 and bound == "<=":
        raise AllocationError(f"--limit {text!r}: {figure} is a magnitude (never negative): no widths can keep "
                              "it below a negative value")
    return Limit(figure=figure, percentile=p, bound=bound, value=value, text=str(text).strip())


# --------------------------------------------------------------------------------------------------
# Quantiles
# --------------------------------------------------------------------------------------------------


def quantile_weights(n: int, p: float) -> np.ndarray:
    """Harrell-Davis weights of the order statistics ``x_(1..n)`` for the ``p``-quantile (0 < p < 1):
    ``w_i = I(i/n) - I((i-1)/n)``, ``I`` the regularised incomplete Beta function with ``a = (n+1) p``,
    ``b = (n+1)(1-p)``."""
    from scipy import special

    if n < 1:
        raise AllocationError("no samples to take a quantile of")
    a, b = (n + 1) * p, (n + 1) * (1 - p)
    edges = special.betainc(a, b, np.arange(n + 1) / n)
    return np.diff(edges)


def smooth_quantile(x, p: float) -> tuple[float, np.ndarray]:
    """The Harrell-Davis ``p``-quantile of ``x`` and each element's weight in it (same order as ``x``):
    ``q = sum(w * x)``, so ``dq/dx = w`` wherever no two elements tie."""
    x = np.asarray(x, dtype=float)
    order = np.argsort(x, kind="stable")
    w = np.empty_like(x)
    w[order] = quantile_weights(x.size, p)
    return float(np.dot(w, x)), w


def quantile_interval(x, p: float, level: float = 0.95) -> tuple[float, float]:
    """A distribution-free ``level`` confidence interval of the ``p``-quantile of the population ``x``
    was drawn from: the order statistics ``x_(l), x_(u)`` with ``l, u`` the binomial ``(n, p)``
    quantiles at ``(1 -+ level) / 2`` (coverage at least ``level`` up to the binomial's discreteness)."""
    from scipy import stats

    x = np.sort(np.asarray(x, dtype=float))
    n = x.size
    lo = int(stats.binom.ppf((1 - level) / 2, n, p))
    hi = int(stats.binom.ppf((1 + level) / 2, n, p)) + 1
    return float(x[max(lo, 1) - 1]), float(x[min(hi, n) - 1])


# --------------------------------------------------------------------------------------------------
# The closed-loop figure
# --------------------------------------------------------------------------------------------------


class ClosedLoopFigure:
    """A figure of the Monte Carlo scenario on rows of parameter values (SI, the spec's variables):
    :meth:`values` by the Monte Carlo's chunks, :meth:`jacobian` by forward mode through the solver."""

    def __init__(self, spec: Spec, scenario: str, figure: str, chunk_size: int | None = None):
        self.spec, self.scenario, self.chunk_size = spec, scenario, chunk_size
        self.metric = FIGURES[figure][:2]
        sc = spec.scenario(scenario)
        if sc.name == "sweep":
            raise AllocationError("allocate: the step and sine scenarios only (a sweep's figure is a maximum over "
                                  "its frequencies, not differentiated)")
        self.sc = sc
        import jax

        self.n_devices = len(jax.devices())

    def values(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        res = run_montecarlo(self.spec, x.shape[0], self.scenario, values=x, chunk_size=self.chunk_size,
                             gradients=False, progress=None)
        name, absolute = self.metric
        f = np.asarray(res["table"][name], dtype=float)
        return (np.abs(f) if absolute else f), np.asarray(res["ok"], dtype=bool)

    def jacobian(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        m = x.shape[0]
        size = max(8, 1 << (m - 1).bit_length())  # a few batch sizes: one compile each
        size = -(-size // self.n_devices) * self.n_devices
        padded = np.concatenate([x, np.tile(self.spec.nominal_values(), (size - m, 1))])
        r = figure_jacobian(self.spec, self.sc, padded, self.metric)
        return r["figure"][:m], r["gradient"][:m], r["ok"][:m].astype(bool)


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
            held = " and the tolerances held at their widths (allocate = false)" if not free.all() else ""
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


def format_value(x: float, unit: str) -> str:
    """``x`` in kN, MPa or its unit, for messages."""
    if unit == "N":
        return f"{x / 1e3:.4g} kN"
    if unit == "Pa":
        return f"{x / 1e6:.4g} MPa"
    return f"{x:.4g} {unit}"


# --------------------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------------------


def _width_text(t, ratio: float):
    w = t.width * ratio
    return float(f"{w:.6g}") if not t.unit_written else f"{w:.6g} {t.unit_written}"


def allocated_toml(spec: Spec, ratios, header: str = "") -> str:
    """The tolerance file with each tolerance at ``ratios`` times its width (every other key as read;
    a ``parameters`` file named by its absolute path), readable by ``fcsjax montecarlo``."""
    doc = copy.deepcopy(spec.document) if spec.document else {}
    if not doc:
        raise AllocationError(f"{spec.source}: the tolerance file's tables were not kept")
    if "parameters" in doc:
        doc["parameters"] = str(((spec.base_dir or Path(".")) / doc["parameters"]).resolve())
    for entry, t, r in zip(doc["tolerance"], spec.tolerances, ratios):
        entry[t.key] = _width_text(t, float(r))
    lines = [f"# {ln}" if ln else "#" for ln in header.splitlines()]
    return ("\n".join(lines) + "\n\n" if lines else "") + toml_files.dumps(doc)


def verify(spec: Spec, ratios, limit: Limit, scenario: str, n: int, seed: int, *,
           chunk_size: int | None = None) -> dict:
    """A fresh Monte Carlo of the tolerance file at ``ratios`` (written by :func:`allocated_toml` and
    read back) with ``seed``: the figure's percentile (``numpy.percentile``, as ``fcsjax montecarlo``
    reports it), its distribution-free 95 % interval, and whether the limit holds."""
    text = allocated_toml(spec, ratios)
    checked = dataclasses.replace(loads(text, f"{spec.source} (allocated)"), seed=int(seed))
    res = run_montecarlo(checked, n, scenario, chunk_size=chunk_size, gradients=False, progress=None)
    name, absolute = limit.metric
    f = np.asarray(res["table"][name], dtype=float)
    f = np.abs(f) if absolute else f
    ok = np.asarray(res["ok"], dtype=bool) & np.isfinite(f)
    if ok.sum() < 10:
        raise AllocationError(f"verification: only {int(ok.sum())} of {n} samples solved")
    x = f[ok]
    value = float(np.percentile(x, limit.percentile))
    lo, hi = quantile_interval(x, limit.percentile / 100.0)
    worst = hi if limit.bound == "<=" else lo
    return dict(value=value, ci95=[lo, hi], n=int(n), seed=int(seed), failed=int(n - ok.sum()),
                smooth=smooth_quantile(x, limit.percentile / 100.0)[0], value_meets=bool(limit.excess_stated(value) <= 0),
                meets=bool(limit.excess_stated(worst) <= 0), within_3_percent=bool(limit.excess_stated(worst) <= 0.03),
                figures=f.tolist())


def _tolerance_rows(a: Allocation) -> list[dict]:
    rows = []
    c0, c1 = costs(a.spec, a.before.ratios), costs(a.spec, a.after.ratios)
    cc = costs(a.spec, a.common.ratios)
    for i, t in enumerate(a.spec.tolerances):
        rows.append(dict(
            path=t.path, key=t.key, unit=t.unit_written or "1", allocate=t.allocate,
            width_before=t.width, width_after=t.width * float(a.after.ratios[i]), ratio=float(a.after.ratios[i]),
            width_common_factor=t.width * float(a.common.ratios[i]),
            ratio_bounds=[float(a.bounds[i, 0]), float(a.bounds[i, 1])],
            ratio_physical_cap=float(a.physical_cap[i]) if math.isfinite(a.physical_cap[i]) else None,
            cost_before=float(c0[i]), cost_after=float(c1[i]), cost_common_factor=float(cc[i]),
            cost=t.cost, cost_fixed=t.cost_fixed,
            sensitivity=float(a.before.gradient[i]), sensitivity_after=float(a.after.gradient[i]),
        ))
    return rows


def allocation_json(a: Allocation, verified: dict | None = None, verified_common: dict | None = None) -> dict:
    """``allocation.json``: the limit, each tolerance before and after, the costs (and the common-factor
    baseline's), the predicted and the verified percentile."""
    lim = a.limit
    doc = {
        "limit": dict(figure=lim.figure, percentile=lim.percentile, bound=lim.bound, value=lim.value, unit=lim.unit,
                      text=lim.text, margin=lim.margin, target=lim.target),
        "source": a.spec.source, "scenario": a.scenario,
        "samples": dict(n=a.n, seed=a.seed, method=a.spec.method),
        "tolerances": _tolerance_rows(a),
        "sensitivity_note": f"sensitivity: d({lim.figure} p{lim.percentile:g}) / d(width ratio), {lim.unit} per "
                            "unit ratio, at the file's widths (sensitivity_after: at the allocated ones)",
        "cost_before": a.before.cost, "cost_after": a.after.cost, "cost_common_factor": a.common.cost,
        "common_factor": a.common_factor,
        "before": dict(value=a.before.quantile, percentile=a.before.percentile, failed=a.before.failed),
        "predicted": dict(value=a.after.quantile, percentile=a.after.percentile, failed=a.after.failed, n=a.n,
                          seed=a.seed, differentiated=a.after.differentiated, weight_covered=a.after.mass),
        "predicted_common_factor": dict(value=a.common.quantile, percentile=a.common.percentile),
        "optimiser": dict(method="SLSQP on log width ratios, from the common factor", evaluations=a.evaluations,
                          iterations=a.iterations, message=a.message),
        "wall_s": a.wall_s,
    }
    if verified is not None:
        doc["verified"] = {k: v for k, v in verified.items() if k != "figures"}
    if verified_common is not None:
        doc["verified_common_factor"] = {k: v for k, v in verified_common.items() if k != "figures"}
    return doc


def plot_allocation(a: Allocation, folder: Path, verified: dict | None = None,
                    verified_common: dict | None = None) -> list[str]:
    """``allocation.png``: the width ratios per tolerance (allocated and common factor, with their
    bounds) and the exceedance of the figure before, at the common factor and allocated."""
    from fcsjax.files.output import figure as _figure

    lim = a.limit
    scale, unit = (1e-3, "kN") if lim.unit == "N" else (1e-6, "MPa") if lim.unit == "Pa" else (1.0, lim.unit)
    fig = _figure(figsize=(12, 4.8))
    ax1, ax2 = fig.subplots(1, 2)
    names = [t.path.split(".", 1)[-1] for t in a.spec.tolerances]
    y = np.arange(len(names))
    ax1.barh(y + 0.2, a.after.ratios, height=0.4, label="allocated")
    ax1.barh(y - 0.2, a.common.ratios, height=0.4, label=f"common factor {a.common_factor:.3g}")
    for i, (lo, hi) in enumerate(a.bounds):
        ax1.plot([lo, hi], [i, i], "k|", ms=14)
    ax1.axvline(1.0, color="0.5", lw=0.8)
    ax1.set_xscale("log")
    ax1.set_yticks(y, names)
    ax1.set_xlabel("width / file's width (bars: the bounds)")
    ax1.legend(fontsize=8, framealpha=0.95)
    ax1.set_title(f"cost {a.before.cost:.3g} -> {a.after.cost:.3g} (common factor {a.common.cost:.3g})")
    curves = [("file's widths", a.before.figures), ("common factor", a.common.figures),
              ("allocated", a.after.figures)]
    if verified is not None:
        curves.append((f"allocated, fresh seed {verified['seed']}", np.asarray(verified["figures"])))
    for label, f in curves:
        f = np.sort(f[np.isfinite(f)])
        ax2.semilogy(f * scale, 1.0 - (np.arange(f.size) + 0.5) / f.size, label=label)
    ax2.axvline(lim.value * scale, color="r", ls="--", label=f"limit {lim.text}")
    if lim.margin:
        ax2.axvline(lim.target * scale, color="r", ls=":", label=f"target, {100 * lim.margin:g} % inside")
    ax2.axhline(1 - lim.percentile / 100, color="0.5", lw=0.8)
    ax2.set_xlabel(f"{lim.figure} [{unit}]")
    ax2.set_ylabel("exceedance probability")
    ax2.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(folder / "allocation.png", dpi=110)
    return ["allocation.png"]


def allocated_text(a: Allocation, verified: dict | None = None) -> str:
    """``allocated.toml``: the tolerance file at the allocated widths, headed by what was found."""
    lim = a.limit
    header = (f"Allocated by fcsjax allocate from {a.spec.source} for {lim.text}\n"
              f"({a.n} samples, seed {a.seed}, scenario {a.scenario}): cost {a.before.cost:.4g} -> {a.after.cost:.4g}, "
              f"the common factor {a.common_factor:.4g} costs {a.common.cost:.4g};\n"
              f"predicted {lim.figure} p{lim.percentile:g} {format_value(a.after.quantile, lim.unit)}.")
    if verified is not None:
        lo, hi = verified["ci95"]
        header += (f"\nVerified with seed {verified['seed']} ({verified['n']} samples): "
                   f"{format_value(verified['value'], lim.unit)}, 95 % interval {format_value(lo, lim.unit)} - "
                   f"{format_value(hi, lim.unit)}.")
    return allocated_toml(a.spec, a.after.ratios, header)


def write_allocation(out, a: Allocation, verified: dict | None = None, verified_common: dict | None = None) -> list[str]:
    """``allocation.json``, ``allocated.toml`` and ``allocation.png``, all together into ``out``."""
    import json

    from fcsjax.files.output import jsonable, output_folder

    doc = allocation_json(a, verified, verified_common)
    text = allocated_text(a, verified)
    with output_folder(out) as tmp:
        (tmp / "allocation.json").write_text(json.dumps(jsonable(doc), indent=2) + "\n")
        (tmp / "allocated.toml").write_text(text)
        figs = plot_allocation(a, tmp, verified, verified_common)
    return ["allocation.json", "allocated.toml", *figs]
