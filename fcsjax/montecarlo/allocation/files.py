"""The allocation's files: ``allocation.json``, ``allocated.toml``, ``allocation.png``, and the
verification by a fresh Monte Carlo."""

from __future__ import annotations

import copy
import dataclasses
import math
from pathlib import Path

import numpy as np

from fcsjax.files import toml as toml_files
from fcsjax.montecarlo.allocation.limit import AllocationError, Limit, format_value
from fcsjax.montecarlo.allocation.quantiles import quantile_interval, smooth_quantile
from fcsjax.montecarlo.allocation.search import Allocation, costs
from fcsjax.montecarlo.run import run_montecarlo
from fcsjax.montecarlo.spec import Spec, loads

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
