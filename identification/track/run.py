"""A unit's records through the estimator (:mod:`identification.track.filter`), its alarms and files."""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from identification.track.file import Track, TrackError
from identification.track.filter import (
    band_alarm,
    forecast,
    initial_state,
    limit_alarm,
    normal_quantile,
    predict,
    record_evaluator,
    trend_index,
    update,
)


@dataclasses.dataclass
class TrackResult:
    track: Track
    rows: list  # per record: dict (flight, csv, mean z, std errors z, nis, dof, iterations, alarms)
    alarms: list  # dict per alarm: parameter, flight, record, kind, value (SI), threshold (SI), statistic
    wall_s: float


def run_track(track: Track, *, config=None, progress=None, stop=None) -> TrackResult:
    """The estimate of every tracked parameter after each record, from the prior (the first record is
    taken at the prior's time: no drift before it; then each parameter drifts for the flights between
    two records), and the alarms: a parameter outside its prior's band (:func:`band_alarm`), beyond a
    stated limit (:func:`limit_alarm`), or for a trend with a ``horizon`` forecast beyond it within
    that many flights (:func:`~identification.track.filter.forecast`), each at the file's false-alarm
    probability per record and test. A trend's row carries its rate (``trends``) and the flight its
    trend line meets a limit (``crossings``). ``progress(index, row)`` after each record; ``stop`` (an Event) interrupts
    (KeyboardInterrupt). TrackError naming the record where the model cannot follow one."""
    t0 = time.perf_counter()
    ps = track.parameters
    paths, dists = [p.path for p in ps], [p.distribution for p in ps]
    centre = np.array([p.centre for p in ps])
    spread = np.array([p.spread for p in ps])
    drifts = [p.drift for p in ps]
    rates = trend_index(drifts)
    m, P = initial_state(centre, np.diag(spread**2), drifts)
    n_p = len(ps)
    alpha = track.false_alarm
    rows, alarms, previous = [], [], None
    for k, rec in enumerate(track.records):
        if stop is not None and stop.is_set():
            raise KeyboardInterrupt
        gap = 0.0 if previous is None else rec.flight - previous
        previous = rec.flight
        m, P = predict(m, P, drifts, records=gap)
        try:
            up = update(m, P, _with_rates(record_evaluator(rec.experiments, paths, dists, centre, spread, config),
                                          n_p, len(rates)))
        except ValueError as e:
            raise TrackError(f"{track.source}: records[{k + 1}] ({rec.csv}, flight {rec.flight:g}): {e}") from None
        m, P = up.mean, up.cov
        se_all = up.std_errors
        se = se_all[:n_p]
        row = dict(flight=rec.flight, csv=rec.csv, mean=m[:n_p].copy(), std_errors=se.copy(), nis=up.nis,
                   dof=up.dof, iterations=up.iterations, converged=up.converged, alarms=[],
                   trends={j: (float(m[i]), float(se_all[i])) for j, i in rates.items()}, crossings={})
        for j, p in enumerate(ps):
            checks = [("band", band_alarm(m[j], se[j], p.centre, p.spread, alpha))]
            for side, limit in (("lower_limit", p.lower_limit), ("upper_limit", p.upper_limit)):
                if limit is None:
                    continue
                upper, lz = side == "upper_limit", float(p.to_z(limit))
                checks.append((side, limit_alarm(m[j], se[j], lz, alpha, upper=upper)))
                if j in rates:
                    r = m[rates[j]]
                    toward = (r > 0) if upper else (r < 0)
                    beyond = (m[j] >= lz) if upper else (m[j] <= lz)
                    if beyond or toward:  # with both limits: the one the trend is at or heads for
                        row["crossings"][j] = rec.flight if beyond else rec.flight + (lz - m[j]) / r
                    else:
                        row["crossings"].setdefault(j, None)
                    if p.horizon is not None:
                        zf, sf = forecast(m, P, j, p.drift, p.horizon, rates[j])
                        checks.append((f"forecast_{side}", limit_alarm(zf, sf, lz, alpha, upper=upper)))
            for kind, (on, stat, threshold) in checks:
                if on:
                    a = dict(parameter=p.path, flight=rec.flight, record=k + 1, kind=kind,
                             value=float(p.from_z(m[j])), statistic=stat, threshold=threshold)
                    row["alarms"].append(a)
                    alarms.append(a)
        rows.append(row)
        if progress is not None:
            progress(k, row)
    return TrackResult(track=track, rows=rows, alarms=alarms, wall_s=time.perf_counter() - t0)


def _with_rates(evaluate, n_params: int, n_rates: int):
    """``evaluate`` on the filter's state: the record sees the parameters, not their rates (zero
    columns of the Jacobian for them)."""
    if n_rates == 0:
        return evaluate

    def on_state(state):
        r, J = evaluate(np.asarray(state, dtype=float)[:n_params])
        J = np.asarray(J, dtype=float)
        return r, np.concatenate([J, np.zeros((J.shape[0], n_rates))], axis=1)

    return on_state


def si_estimate(p, z, se_z):
    """An estimate and its standard error in SI from ``z``."""
    x = float(p.from_z(z))
    return x, (x * float(se_z) if p.distribution == "lognormal" else float(se_z))


def band(p, alpha: float) -> tuple[float, float]:
    """A parameter's prior band in SI: its centre +- the two-sided threshold times its spread (in ``z``)."""
    k = normal_quantile(1.0 - alpha / 2.0)
    return float(p.from_z(p.centre - k * p.spread)), float(p.from_z(p.centre + k * p.spread))


def track_json(res: TrackResult) -> dict:
    """``track.json``: the file, prior and false-alarm probability (per test, and what it implies for
    the sequence: 1 - (1 - alpha)^N per parameter), per record and parameter the estimate, standard
    error (SI), band and alarms, the record's normalised innovation, and the alarms."""
    t, alpha = res.track, res.track.false_alarm
    n = len(t.records)
    params = {p.path: dict(distribution=p.distribution, unit=p.unit, band=list(band(p, alpha)),
                           drift=dict(kind=p.drift.kind, rate_per_flight=p.drift.rate,
                                      **({"trend_prior_per_flight": p.drift.trend,
                                          "trend_change_per_flight": p.drift.trend_change,
                                          "horizon_flights": p.horizon} if p.drift.kind == "trend" else {})),
                           lower_limit=p.lower_limit, upper_limit=p.upper_limit) for p in t.parameters}
    records = []
    for row in res.rows:
        entry = dict(flight=row["flight"], csv=row["csv"], nis=row["nis"], dof=row["dof"], iterations=row["iterations"],
                     converged=row["converged"],
                     parameters={})
        for j, p in enumerate(t.parameters):
            x, se = si_estimate(p, row["mean"][j], row["std_errors"][j])
            entry["parameters"][p.path] = dict(
                estimate=x, std_error=se,
                alarms=[a["kind"] for a in row["alarms"] if a["parameter"] == p.path])
            if j in row["trends"]:  # the rate per flight, in z (of the log of a lognormal parameter)
                r, r_se = row["trends"][j]
                entry["parameters"][p.path].update(trend_per_flight=r, trend_std_error=r_se,
                                                   limit_expected_at_flight=row["crossings"].get(j))
        records.append(entry)
    first = {}
    for a in res.alarms:
        first.setdefault(f"{a['parameter']} {a['kind']}", a)
    return dict(source=t.source, description=t.description, prior=t.prior, n_records=n, false_alarm=alpha,
                sequence_false_alarm=1.0 - (1.0 - alpha) ** n, parameters=params, records=records,
                alarms=res.alarms, first_alarms=list(first.values()), wall_s=res.wall_s)


def plot_track(path, res: TrackResult) -> None:
    """``track.png``: each tracked parameter against flight, its estimate with 2 standard errors, the
    prior's band, any limit, and the alarms."""
    from fcsjax.files.output import figure

    ps = res.track.parameters
    fig = figure(figsize=(8.0, 2.6 * len(ps)), layout="constrained")
    axes = fig.subplots(len(ps), 1, squeeze=False)[:, 0]
    flights = np.array([row["flight"] for row in res.rows])
    for j, (ax, p) in enumerate(zip(axes, ps)):
        est = np.array([si_estimate(p, row["mean"][j], row["std_errors"][j]) for row in res.rows])
        ax.fill_between(flights, est[:, 0] - 2 * est[:, 1], est[:, 0] + 2 * est[:, 1], alpha=0.3, label="+-2 s.e.")
        ax.plot(flights, est[:, 0], "o-", ms=3, label="estimate")
        lo, hi = band(p, res.track.false_alarm)
        ax.axhspan(lo, hi, color="0.85", zorder=0, label="prior band")
        for lim in (p.lower_limit, p.upper_limit):
            if lim is not None:
                ax.axhline(lim, color="r", ls="--", lw=1)
        hits = [a["flight"] for a in res.alarms if a["parameter"] == p.path]
        if hits:
            idx = [int(np.flatnonzero(flights == f)[0]) for f in hits]
            ax.plot(flights[idx], est[idx, 0], "rx", ms=8, label="alarm")
        ax.set_ylabel(f"{p.path.rsplit('.', 1)[-1]} ({p.unit})")
        ax.legend(fontsize="small", loc="best")
    axes[-1].set_xlabel("flight")
    fig.savefig(path, dpi=110)


def write_track_outputs(out, res: TrackResult) -> list[str]:
    """``DIR/track.json`` and ``DIR/track.png``, together (:func:`fcsjax.files.output.output_folder`)."""
    import json

    from fcsjax.files import output

    doc = track_json(res)
    with output.output_folder(out) as d:
        output.write_text(d / "track.json", json.dumps(doc, indent=2, default=_plain) + "\n")
        plot_track(d / "track.png", res)
    return ["track.json", "track.png"]


def _plain(x):
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    raise TypeError(f"{type(x).__name__} is not JSON")
