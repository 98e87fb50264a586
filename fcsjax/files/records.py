"""Output channels in the bench schema: CSV files (``name [unit]`` columns) and overview plots.

Inside fcsjax every output is SI (:mod:`fcsjax.physics.system` names them). At this edge each output gets
its CSV column name and display unit, the units the test bench records in::

    time [s], theta_s [deg], omega_s [deg/s], hinge_moment [N m], force_fight [N],
    current_1 [mA], xp_1 [mm], vp_1 [mm/s], xv_1 [mm], p_a_1 [psi], p_b_1 [psi], p_supply_1 [psi],
    p_inlet_1 [psi], p_return_1 [psi], q_supply_1 [gpm], q_return_1 [gpm], force_1 [N], mode_1 [1],
    ... the same for actuator 2 ..., x_load [mm], external_force [N]  (the rig's extras),
    theta_cmd [deg], theta_ref [deg], ram_cmd_k [mm], lvdt_k [mm], error_k [mm]  (the closed loop's)

All conversions go through :mod:`fcsjax.physics.units`. Every writer is atomic: it writes a temporary file
in the target's folder and renames it onto the target, so a failure never leaves a half-written file.
"""

from __future__ import annotations

import math
import re
import textwrap
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fcsjax.files.output import atomic_paths
from fcsjax.physics import units


class CsvError(ValueError):
    """A CSV file that does not follow the bench schema (header, units, numbers, time axis)."""


@dataclass(frozen=True)
class Channel:
    """One output: its name in ``outputs``, its SI unit there, its display unit and a description."""

    name: str
    si_unit: str
    unit: str
    doc: str

    @property
    def column(self) -> str:
        return f"{self.name} [{self.unit}]"


def _table() -> dict[str, Channel]:
    rows = [
        ("theta_s", "rad", "deg", "surface angle"),
        ("omega_s", "rad/s", "deg/s", "surface angular rate"),
        ("hinge_moment", "N m", "N m", "external hinge moment on the surface"),
        ("force_fight", "N", "N", "force fight, (force_1 - force_2) / 2"),
    ]
    per = [
        ("current", "A", "mA", "valve current (after failures)"),
        ("xp", "m", "mm", "ram (piston) position from mid stroke"),
        ("vp", "m/s", "mm/s", "ram velocity"),
        ("xv", "m", "mm", "EHSV spool position"),
        ("p_a", "Pa", "psi", "chamber A pressure (gauge)"),
        ("p_b", "Pa", "psi", "chamber B pressure (gauge)"),
        ("p_supply", "Pa", "psi", "supply pressure at the inlet port (gauge)"),
        ("p_inlet", "Pa", "psi", "pressure after the inlet check valve (gauge)"),
        ("p_return", "Pa", "psi", "return line pressure in the actuator (gauge)"),
        ("q_supply", "m^3/s", "gpm", "flow from the hydraulic system"),
        ("q_return", "m^3/s", "gpm", "flow back to the hydraulic system"),
        ("force", "N", "N", "lug force"),
        ("mode", "1", "1", "mode select valve: 1 active, 0 damped/bypass"),
        # systems built with line_cavity="volume" only
        ("cavity_supply", "m^3", "mL", "vapour cavity at the pressure line's port"),
        ("cavity_return", "m^3", "mL", "vapour cavity at the return line's port"),
    ]
    for k in (1, 2):
        rows += [(f"{n}_{k}", si, u, f"actuator {k} {d}") for n, si, u, d in per]
    rows += [
        ("x_load", "m", "mm", "rig load position"),
        ("external_force", "N", "N", "external force on the rig load"),
        # the closed loop's own signals (fcsjax.solve.closed_loop), at its sample instants
        ("theta_cmd", "rad", "deg", "surface position command"),
        ("theta_ref", "rad", "deg", "command after the rate and position limits"),
    ]
    for k in (1, 2):
        rows += [(f"ram_cmd_{k}", "m", "mm", f"lane {k} ram position command"),
                 (f"lvdt_{k}", "m", "mm", f"lane {k} measured ram position (after the ADC)"),
                 (f"error_{k}", "m", "mm", f"lane {k} ram position error")]
    return {n: Channel(n, si, u, d) for n, si, u, d in rows}


TIME = Channel("time", "s", "s", "time")
CHANNELS: dict[str, Channel] = _table()
"""Every output name of ActiveActive.outputs, Rig.outputs and the closed loop's, in column order."""


def columns(outputs) -> list[Channel]:
    """The channels of ``outputs`` in schema order; ValueError for an output with no channel."""
    unknown = sorted(set(outputs) - set(CHANNELS))
    if unknown:
        raise ValueError(f"no CSV channel for output(s) {', '.join(unknown)} (add them to fcsjax.files.records.CHANNELS)")
    return [c for n, c in CHANNELS.items() if n in outputs]


# --------------------------------------------------------------------------------------------------
# CSV
# --------------------------------------------------------------------------------------------------


def _display(ts, outputs) -> tuple[list[str], np.ndarray]:
    chans = columns(outputs)
    ts = np.asarray(ts, dtype=float)
    cols = [units.from_si(ts, TIME.si_unit, TIME.unit)]
    for c in chans:
        v = np.asarray(outputs[c.name], dtype=float)
        if v.shape != ts.shape:
            raise ValueError(f"output {c.name!r} has shape {v.shape}, expected {ts.shape} like the time axis")
        cols.append(units.from_si(v, c.si_unit, c.unit))
    return [TIME.column] + [c.column for c in chans], np.stack(cols, axis=1)


def _write_csv_to(path: Path, ts, outputs) -> None:
    header, data = _display(ts, outputs)
    with open(path, "w", newline="\n") as f:
        f.write(",".join(header) + "\n")
        f.writelines(",".join(map(repr, row)) + "\n" for row in data.tolist())


def write_csv(path, ts, outputs) -> None:
    """Write ``outputs`` (name -> SI array over ``ts``) as a bench-schema CSV file, atomically.

    Values are written in the display units with full float64 precision (shortest round-trip form).
    """
    with atomic_paths(path) as (tmp,):
        _write_csv_to(tmp, ts, outputs)


_HEADER = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*\[([^\[\]]*)\]\s*$")


BOM = "\ufeff"
"""The UTF-8 byte order mark that Excel writes at the start of a CSV file: read past (``encoding=ENCODING``)."""
ENCODING = "utf-8-sig"
"""The encoding every CSV reader opens with: UTF-8, a leading byte order mark dropped if there is one."""


def header_cell(cell: str) -> tuple[str, str] | None:
    """``(name, unit)`` of a CSV header cell ``name [unit]`` (the unit stripped); None for another form.
    A leading byte order mark (a first cell read without ``encoding=ENCODING``) is ignored."""
    m = _HEADER.match(cell.lstrip(BOM))
    return (m.group(1), m.group(2).strip()) if m else None


def _si_of(unit: str) -> str:
    """The coherent SI unit (kg, m, s, A, rad products) of the dimension ``unit`` measures."""
    dims = units.dimension(unit)
    return " ".join(f"{b}^{e}" for b, e in zip(("kg", "m", "s", "A", "rad"), dims) if e) or "1"


def data_rows(path, lines, labels, picked=None, error=CsvError):
    """Yield ``(line number, values)`` for each data line below the header ``lines[0]``: blank lines
    skipped, every line as many comma-separated cells as ``labels`` (the header's column names, for the
    messages), the cells of the columns ``picked`` (default all) as finite floats. ``error`` (a CsvError
    class) names the file, the line and the column of a short line, a non-number or a NaN."""
    picked = range(len(labels)) if picked is None else picked
    for n, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        cells = line.split(",")
        if len(cells) != len(labels):
            raise error(f"{path}:{n}: {len(cells)} values, expected {len(labels)} like the header")
        row = []
        for k in picked:
            try:
                v = float(cells[k])
            except ValueError:
                raise error(f"{path}:{n}: column {labels[k]!r}: {cells[k].strip()!r} is not a number") from None
            if not math.isfinite(v):
                raise error(f"{path}:{n}: column {labels[k]!r}: {cells[k].strip()} is not a finite number")
            row.append(v)
        yield n, row


def header_units(path) -> dict[str, str]:
    """Column name -> unit as written in a CSV file's header (cells of another form left out); for a
    file that :func:`read_csv` has read, so its header is known to be good."""
    with open(path, newline="", encoding=ENCODING) as f:
        cells = f.readline().split(",")
    return dict(p for p in map(header_cell, cells) if p is not None)


def read_csv(path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Read a bench-schema CSV file back to SI: returns ``(ts, outputs)`` like a Trajectory's.

    The first column must be ``time [...]``; every header is ``name [unit]``. A known channel must be
    given in a unit of its dimension (any such unit is converted); other columns are converted to
    coherent SI. Raises CsvError naming the file and line for a malformed header, an unknown or
    mis-dimensioned unit, a non-number or NaN, a short row, or a time axis that does not increase.
    The file is UTF-8, with or without a byte order mark (Excel writes one).
    """
    path = Path(path)
    try:
        with open(path, newline="", encoding=ENCODING) as f:
            lines = f.read().splitlines()
    except UnicodeDecodeError as e:
        raise CsvError(f"{path}: not a UTF-8 text CSV file (byte {e.start}: {e.reason})") from None
    if not lines or not lines[0].strip():
        raise CsvError(f"{path}:1: empty file, expected a header such as 'time [s],theta_s [deg],...'")
    names, factors = [], []
    for k, cell in enumerate(lines[0].split(",")):
        parsed = header_cell(cell)
        if parsed is None:
            raise CsvError(f"{path}:1: column {k + 1} header {cell.strip()!r} is not 'name [unit]'")
        name, unit = parsed
        if k == 0 and name != TIME.name:
            raise CsvError(f"{path}:1: the first column must be 'time [s]', got {cell.strip()!r}")
        if name in names:
            raise CsvError(f"{path}:1: column {name!r} appears twice")
        chan = TIME if name == TIME.name else CHANNELS.get(name)
        try:
            si = chan.si_unit if chan is not None else _si_of(unit)
            factors.append(units.conversion_factor(unit, si))
        except units.UnitError as e:
            raise CsvError(f"{path}:1: column {name!r}: {e}") from None
        names.append(name)
    rows = []
    for n, row in data_rows(path, lines, names):
        if rows and not row[0] > rows[-1][0]:
            raise CsvError(f"{path}:{n}: time {row[0]!r} does not increase (previous {rows[-1][0]!r})")
        rows.append(row)
    if not rows:
        raise CsvError(f"{path}:2: no data rows")
    data = np.asarray(rows, dtype=float) * np.asarray(factors)
    return data[:, 0], {name: data[:, j] for j, name in enumerate(names) if j > 0}


# --------------------------------------------------------------------------------------------------
# Plot
# --------------------------------------------------------------------------------------------------

# (title, [(output name, label)], display unit)
_PANELS = [
    ("theta_s", [("theta_s", "surface angle")], "deg"),
    ("x_load", [("x_load", "rig load position")], "mm"),
    ("ram positions", [("xp_1", "xp_1"), ("xp_2", "xp_2")], "mm"),
    ("chamber pressures", [("p_a_1", "p_a_1"), ("p_b_1", "p_b_1"), ("p_a_2", "p_a_2"), ("p_b_2", "p_b_2")], "psi"),
    ("supply flows", [("q_supply_1", "q_supply_1"), ("q_supply_2", "q_supply_2")], "gpm"),
    ("forces", [("force_1", "force_1"), ("force_2", "force_2"), ("force_fight", "force fight"),
                ("external_force", "external_force")], "N"),
]


def _plot_to(path: Path, ts, outputs, title: str | None) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    columns(outputs)  # refuse unknown outputs like write_csv does
    t = units.from_si(np.asarray(ts, dtype=float), TIME.si_unit, TIME.unit)
    panels = [(ttl, [(n, lbl) for n, lbl in ch if n in outputs], u) for ttl, ch, u in _PANELS]
    panels = [p for p in panels if p[1]]
    if not panels:
        raise ValueError("nothing to plot: none of the plotted channels are in the outputs")
    fig = Figure(figsize=(8.0, 1.9 * len(panels) + 0.6), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(panels), 1, sharex=True, squeeze=False)[:, 0]
    for ax, (ttl, chans, unit) in zip(axes, panels):
        for name, label in chans:
            ax.plot(t, units.from_si(np.asarray(outputs[name], dtype=float), CHANNELS[name].si_unit, unit), label=label,
                    lw=1.0)
        ax.set_ylabel(f"{ttl} [{unit}]")
        ax.grid(True, lw=0.3)
        if len(chans) > 1:
            ax.legend(loc="best", fontsize="small", ncol=min(len(chans), 4))
    axes[-1].set_xlabel(TIME.column)
    if title:
        fig.suptitle(textwrap.fill(title, 90), fontsize="medium")
    fig.savefig(path, format="png", dpi=100)


def plot(path, ts, outputs, title: str | None = None) -> None:
    """A PNG of stacked panels (surface angle, ram positions, chamber pressures, supply flows, lug
    forces and force fight; the load position for the rig), written atomically with matplotlib's Agg."""
    with atomic_paths(path) as (tmp,):
        _plot_to(tmp, ts, outputs, title)


def write_outputs(ts, outputs, csv=None, png=None, title: str | None = None) -> None:
    """Write the CSV and/or the PNG together: both appear, or (on any error) neither is touched."""
    jobs = []
    if csv is not None:
        jobs.append((csv, lambda tmp: _write_csv_to(tmp, ts, outputs)))
    if png is not None:
        jobs.append((png, lambda tmp: _plot_to(tmp, ts, outputs, title)))
    with atomic_paths(*[p for p, _ in jobs]) as temps:
        for (_, write), tmp in zip(jobs, temps):
            write(tmp)
