"""The Monte Carlo's output files: ``summary.json``, ``samples.csv`` (one row per sample, read back by
:func:`read_table` or ``pandas.read_csv``) and the plots (histograms, exceedance, frequency envelope,
sensitivities)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fcsjax.files import output


def write_table(path: Path, table: dict) -> None:
    """The per-sample table as CSV with a header line (``pandas.read_csv`` reads it)."""
    import csv

    cols = list(table)
    n = len(table[cols[0]])
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for i in range(n):
            row = []
            for c in cols:
                v = table[c][i]
                if isinstance(v, (float, np.floating)):
                    row.append("" if not np.isfinite(v) else repr(float(v)))
                else:
                    row.append(str(v.item() if hasattr(v, "item") else v))
            w.writerow(row)


def read_table(path: str | Path) -> dict:
    """A per-sample table written by :func:`write_table`: column -> numpy array (floats where numeric)."""
    import csv

    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    cols, data = rows[0], rows[1:]
    out = {}
    for j, c in enumerate(cols):
        col = [r[j] for r in data]
        try:
            out[c] = np.array([float(x) if x != "" else np.nan for x in col])
        except ValueError:
            out[c] = np.array(col, dtype=object)
    return out


def _save(fig, folder: Path, name: str) -> str:
    fig.tight_layout()
    fig.savefig(folder / name, dpi=100)
    return name


def plot_results(res: dict, folder: Path) -> list[str]:
    """Histograms, the exceedance curve, the frequency envelope (sine, sweep) and sensitivity bars (PNG)."""
    from fcsjax.files.output import figure as _figure

    t, ok, s = res["table"], res["ok"], res["summary"]
    names = []
    fig = _figure(figsize=(13, 3.8))
    axes = fig.subplots(1, 3)
    for ax, key, label in zip(axes, ("force_fight_peak_N", "force_fight_rms_N", "lug_load_peak_N"),
                              ("force-fight peak (kN)", "force-fight RMS (kN)", "lug load peak (kN)")):
        x = t[key][ok] / 1e3
        ax.hist(x[np.isfinite(x)], bins=min(40, max(5, int(np.sqrt(ok.sum())))), color="C0", alpha=0.8)
        ax.set_xlabel(label)
        ax.grid(True, lw=0.3)
    axes[0].set_ylabel("samples")
    fig.suptitle(f"{s['n']} samples, {s['failed']} failed, scenario {s['scenario']['name']}", fontsize="medium")
    names.append(_save(fig, folder, "histograms.png"))

    fig = _figure(figsize=(6, 4))
    ax = fig.subplots()
    x = np.sort(t["force_fight_peak_N"][ok])[::-1] / 1e3
    if x.size:
        ax.semilogy(x, np.arange(1, x.size + 1) / x.size, drawstyle="steps-post")
    ax.set_xlabel("force-fight peak (kN)")
    ax.set_ylabel("probability of exceedance")
    ax.grid(True, which="both", lw=0.3)
    names.append(_save(fig, folder, "exceedance.png"))

    env = res["envelope"]
    if env is not None and env["p50_N"] is not None:
        fig = _figure(figsize=(6, 4))
        ax = fig.subplots()
        ax.loglog(env["f_hz"], np.asarray(env["p50_N"]) / 1e3, "o-", label="p50")
        ax.loglog(env["f_hz"], np.asarray(env["p99_N"]) / 1e3, "s-", label="p99")
        ax.set_xlabel("command frequency (Hz)")
        ax.set_ylabel("force-fight amplitude (kN)")
        ax.legend()
        ax.grid(True, which="both", lw=0.3)
        names.append(_save(fig, folder, "frequency_envelope.png"))

    ranked = s["sensitivity"]
    if ranked:
        fig = _figure(figsize=(7, 0.35 * len(ranked) + 1.5))
        ax = fig.subplots()
        y = np.arange(len(ranked))
        if "gradient_share" in ranked[0]:
            ax.barh(y - 0.2, [r["gradient_share"] for r in ranked], 0.4, label="gradient")
        ax.barh(y + 0.2, [r["src_share"] for r in ranked], 0.4, label="regression (SRC^2)")
        ax.set_yticks(y, [r["path"] for r in ranked], fontsize="small")
        ax.invert_yaxis()
        ax.set_xlabel("share of the force-fight variance")
        ax.legend()
        ax.grid(True, axis="x", lw=0.3)
        names.append(_save(fig, folder, "sensitivity.png"))
    return names


def write_results(res: dict, out: str | Path) -> list[str]:
    """``out/summary.json``, ``out/samples.csv`` and the plots, written beside ``out`` and moved in
    together (:func:`fcsjax.files.output.output_folder`); returns the names written."""
    with output.output_folder(out) as tmp:
        output.write_json(tmp / "summary.json", res["summary"])
        write_table(tmp / "samples.csv", res["table"])
        names = ["summary.json", "samples.csv"] + plot_results(res, tmp)
    return names
