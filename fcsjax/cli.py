"""The ``fcsjax`` command line (also ``python -m fcsjax``).

::

    fcsjax paper --out DIR [--quick] [--parameters P.toml]   # the paper's Section 4, reproduced
    fcsjax simulate [SCENARIO.toml] --csv OUT.csv [--plot OUT.png] [--traceback]
    fcsjax scenario            # print the built-in scenario as TOML (a template for your own)
    fcsjax fit EXPERIMENT.toml --out DIR [--traceback]        # fit parameters to bench records

``paper`` runs the closed-loop analyses of :mod:`fcsjax.paper` (steps, margins, frequency responses,
EHSV, force fight, a failure case) and writes ``DIR/metrics.json``, ``DIR/report.md`` and figures.

``simulate`` runs a scenario (:mod:`fcsjax.scenario`; without a file the built-in open-loop one),
writes the outputs in the bench schema (:mod:`fcsjax.io`) and prints a short summary. Compiled code
is kept in a persistent cache, ``$FCSJAX_CACHE_DIR`` or ``~/.cache/fcsjax/jax`` (set
``FCSJAX_CACHE_DIR=`` to an empty value to turn it off), so that running the same scenario
*structure* again does not compile again.

``fit`` reads an experiment file (:mod:`identification.experiment`: bench-record CSVs, the fitted
parameters with their bounds, the noise levels), fits the parameters through the simulator
(:func:`identification.fit.fit`, printing the cost of every iteration) and writes ``DIR/fit.json``
(estimates, standard errors, correlations, costs, residuals, identifiability),
``DIR/fitted_parameters.toml`` (the rig's defaults, the fixed overrides common to all experiments
and the shared estimates), and plots ``DIR/fit_<experiment>.png`` and ``DIR/cost.png``. The files
are written in a temporary folder beside DIR and moved in at the end.

Every expected failure (a wrong scenario, parameter or unit, an unreadable or unwritable file, a
solver failure) prints one line ``fcsjax: error: ...`` to stderr and exits with status 2; output
files are written only after the simulation succeeded, and atomically, so none is left behind.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

from . import io
from .scenario import DEFAULT_SCENARIO_TOML, LOOPS, RIG_TREES, default_scenario, load_scenario

PROG = "fcsjax"


class SimulationError(RuntimeError):
    """The solver failed, or the simulation produced non-finite outputs."""


# --------------------------------------------------------------------------------------------------
# JAX compilation cache
# --------------------------------------------------------------------------------------------------


def cache_dir() -> str | None:
    """Where compiled code is cached: ``$FCSJAX_CACHE_DIR`` (empty: no cache) or ``~/.cache/fcsjax/jax``."""
    d = os.environ.get("FCSJAX_CACHE_DIR")
    if d is None:
        return str(Path.home() / ".cache" / "fcsjax" / "jax")
    return d or None


def enable_compilation_cache() -> str | None:
    """Turn on JAX's persistent compilation cache (call before the first compile); returns its folder.

    Not with more than one local device: there (seen with jax 0.10.2 on the CPU's host devices, and
    not known to be CPU-only) a program compiled once per device, as :mod:`fcsjax.montecarlo` does,
    comes back from a warm cache for every device and the run hangs at its first result.
    """
    import jax

    d = cache_dir()
    if d is None:
        return None
    if len(jax.local_devices()) > 1:
        print(f"{PROG}: note: compilation cache off with {len(jax.local_devices())} devices", file=sys.stderr)
        return None
    try:
        Path(d).mkdir(parents=True, exist_ok=True)
    except OSError as e:
        print(f"{PROG}: warning: compilation cache off, cannot create {d}: {e.strerror or e}", file=sys.stderr)
        return None
    jax.config.update("jax_compilation_cache_dir", d)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return d


def _nan_on_error(x, pred, index, msgs, *, on_error):
    from equinox import _errors

    return _errors.branched_error_if_impl(x, pred, index, msgs, on_error="nan" if on_error == "default" else on_error)


_nan_on_error_jit = None


@contextlib.contextmanager
def _cacheable_error_checks():
    """Meanwhile, trace equinox's runtime checks as NaN-returning conds instead of host callbacks.

    With equinox's default ``EQX_ON_ERROR=raise`` every ``eqx.error_if`` inside diffrax/optimistix
    becomes a ``pure_callback``, and JAX does not write an executable with host callbacks to the
    persistent cache, so the simulation would compile anew on every run. Here a tripped check yields
    NaN instead (the caller checks the outputs for NaN). The checks are traced by a separate jitted
    function, so that error checks traced elsewhere in the process keep raising. A user's own
    ``EQX_ON_ERROR`` is respected. (This uses equinox internals; where they differ, the cache
    simply is not written.)
    """
    global _nan_on_error_jit
    try:
        import equinox as eqx
        from equinox import _errors
    except ImportError:  # pragma: no cover
        _errors = None
    original = getattr(_errors, "branched_error_if_impl_jit", None)
    if original is None or not hasattr(_errors, "branched_error_if_impl") or "EQX_ON_ERROR" in os.environ:
        yield  # another equinox layout, or the user's choice: no change
        return
    if _nan_on_error_jit is None:
        _nan_on_error_jit = eqx.filter_jit(_nan_on_error)
    _errors.branched_error_if_impl_jit = _nan_on_error_jit
    try:
        yield
    finally:
        _errors.branched_error_if_impl_jit = original


# --------------------------------------------------------------------------------------------------
# simulate
# --------------------------------------------------------------------------------------------------


def _check_output_path(path: str) -> None:
    """Fail early (before compiling) where an output cannot be written."""
    p = Path(path)
    folder = p.parent
    if p.is_dir():
        raise OSError(f"cannot write {path}: it is a folder")
    if not folder.is_dir():
        raise OSError(f"cannot write {path}: folder {str(folder)!r} does not exist")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise OSError(f"cannot write {path}: folder {str(folder)!r} is not writable")


def _fmt_time(t: float) -> str:
    return f"{t * 1e3:g} ms" if t < 1.0 else f"{t:g} s"


def _solver_message(tr) -> str:
    """Why the solver stopped (diffrax's message for the result)."""
    return tr.message


def _cmd_simulate(args) -> int:
    outs = [p for p in (args.csv, args.plot) if p is not None]
    for p in outs:
        _check_output_path(p)
    if args.csv is not None and args.plot is not None and Path(args.csv).resolve() == Path(args.plot).resolve():
        raise OSError(f"--csv and --plot name the same file {args.csv}")
    sc = load_scenario(args.scenario) if args.scenario is not None else default_scenario()

    import jax

    enable_compilation_cache()
    t0 = time.perf_counter()
    with _cacheable_error_checks():
        tr = sc.simulate()
        jax.block_until_ready(tr.outputs)
    wall = time.perf_counter() - t0

    steps = int(np.max(np.asarray(tr.num_steps)))
    if not bool(np.all(np.asarray(tr.ok))):
        msg = " ".join(_solver_message(tr).split())
        raise SimulationError(f"the solver failed after {steps} steps: {msg} "
                              "(the scenario's [solver] table sets max_steps, rtol, atol, dtmax)")
    ts = np.asarray(tr.ts)
    outputs = {k: np.asarray(v) for k, v in tr.outputs.items()}
    for name, v in outputs.items():
        bad = ~np.isfinite(v)
        if bad.any():
            raise SimulationError(f"the simulation produced a non-finite {name} at t = {ts[np.argmax(bad)]:g} s")
    written = sc.noise.apply(outputs)  # the sensors' view; the summary below is of the motion itself

    dt = float(ts[1] - ts[0]) if ts.size > 1 else 0.0
    start = "closed-loop trim" if sc.rig in LOOPS else "initial equilibrium"
    eq = "converged" if bool(np.asarray(tr.equilibrium_ok)) else "NOT converged (started from the initial guess)"
    print(f"{PROG}: {sc.source}: {sc.rig}, {_fmt_time(sc.duration)}, {ts.size} samples every {_fmt_time(dt)}")
    print(f"{PROG}: {steps} solver steps in {wall:.2f} s wall time (with any compiling); {start} {eq}")
    if sc.rig not in RIG_TREES:
        name, what = "force_fight", "force fight"
    else:
        name, what = "force_1", "lug force"
    k = int(np.argmax(np.abs(outputs[name])))
    print(f"{PROG}: peak {what} {abs(outputs[name][k]):.1f} N at t = {ts[k]:g} s")

    if sc.noise.channels:
        print(f"{PROG}: measurement noise (seed {sc.noise.seed}) on {', '.join(sorted(sc.noise.channels))}")
    title = sc.description or sc.source
    io.write_outputs(ts, written, csv=args.csv, png=args.plot, title=f"{sc.rig}: {title}")
    print(f"{PROG}: wrote {', '.join(outs)}")
    return 0


def _cmd_paper(args) -> int:
    from . import paper
    from .params import load

    out = Path(args.out)
    _check_output_folder(out, args.out)
    params = load(args.parameters) if args.parameters else None

    enable_compilation_cache()
    t0 = time.perf_counter()
    with _cacheable_error_checks():
        results = paper.run(out, params=params, quick=args.quick, progress=lambda m: print(f"{PROG}: {m}", flush=True))
    m = results["metrics"]
    print(f"{PROG}: {m['acceptance_passed']} of {m['acceptance_total']} paper figures within tolerance; "
          f"GM {m['gain_margin_db']:.2f} dB, PM {m['phase_margin_deg']:.1f} deg, bandwidth {m['bandwidth_hz']:.2f} Hz")
    for r in results["checks"]:
        if not r["ok"]:
            print(f"{PROG}:   outside: {r['figure']} model {r['model']:.4g} paper {r['paper']:.4g} "
                  f"(tolerance {r['tolerance']:g} {r['unit']})")
    print(f"{PROG}: wrote {out}/metrics.json, report.md and figures in {time.perf_counter() - t0:.0f} s")
    return 0


# --------------------------------------------------------------------------------------------------
# fit
# --------------------------------------------------------------------------------------------------


def _check_output_folder(out: Path, arg: str) -> None:
    """Fail early where the output folder ``out`` cannot be made or written."""
    if out.exists() and not out.is_dir():
        raise OSError(f"cannot write {arg}: it exists and is not a folder")
    parent = out.resolve().parent
    if not parent.is_dir():
        raise OSError(f"cannot write {arg}: folder {str(parent)!r} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK) or (out.is_dir() and not os.access(out, os.W_OK | os.X_OK)):
        raise OSError(f"cannot write {arg}: not writable")


def _fit_json(setup, res, names, unit_list) -> dict:
    fitted = setup.fitted()
    parameters = {}
    for k, (name, fp, unit) in enumerate(zip(names, fitted, unit_list)):
        parameters[name] = dict(estimate=res.estimates[k], unit=unit, std_error=res.std_errors[k],
                                initial=res.initial[k], lower=fp.lower, upper=fp.upper, paths=list(fp.paths))
    return io.jsonable(dict(
        source=setup.source, rig=setup.rig, method=setup.options.method, parameters=parameters,
        correlation=dict(names=names, matrix=np.asarray(res.correlation)),
        cost_initial=res.cost_initial, cost_final=res.cost_final, iterations=res.iterations, converged=res.converged,
        stopped=res.stopped, wall_s=res.wall_s, history=list(res.history), rms_residual=res.rms_residual,
        residual_variance=res.residual_variance, n_residuals=res.n_residuals, identifiability=list(res.identifiability),
    ))


def _plot_experiment(path: Path, e, fitted: dict, title: str) -> None:
    """Measured and fitted channels of one experiment, each with its residual beneath."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from . import units

    chans = e.channels()
    t = np.asarray(e.ts)
    fig = Figure(figsize=(8.0, 2.6 * len(chans) + 0.6), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(2 * len(chans), 1, sharex=True, squeeze=False,
                        gridspec_kw=dict(height_ratios=[3, 1.3] * len(chans)))[:, 0]
    for k, c in enumerate(chans):
        ch = io.CHANNELS[c]
        meas = units.from_si(np.asarray(e.data[c], dtype=float), ch.si_unit, ch.unit)
        sim = units.from_si(np.asarray(fitted[c], dtype=float), ch.si_unit, ch.unit)
        ax, axr = axes[2 * k], axes[2 * k + 1]
        ax.plot(t, meas, lw=0.8, color="0.45", label="measured")
        ax.plot(t, sim, lw=1.1, color="C0", label="fitted")
        ax.set_ylabel(f"{c} [{ch.unit}]")
        ax.grid(True, lw=0.3)
        ax.legend(loc="best", fontsize="small")
        sigma = units.from_si(float(e.sigma[c]), ch.si_unit, ch.unit)
        axr.plot(t, sim - meas, lw=0.7, color="C3")
        axr.axhline(sigma, lw=0.6, ls="--", color="0.5")
        axr.axhline(-sigma, lw=0.6, ls="--", color="0.5")
        axr.set_ylabel(f"residual [{ch.unit}]", fontsize="small")
        axr.grid(True, lw=0.3)
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(title, fontsize="medium")
    fig.savefig(path, format="png", dpi=100)


def _plot_cost(path: Path, history) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.0, 3.6), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    h = np.asarray(history, dtype=float)
    it = np.arange(h.size)
    ok = np.isfinite(h) & (h > 0)
    ax.semilogy(it[ok], h[ok], "o-", ms=3, lw=1.0)
    ax.set_xlabel("iteration")
    ax.set_ylabel("cost 0.5 sum r^2")
    ax.grid(True, which="both", lw=0.3)
    ax.set_title("fit cost by iteration", fontsize="medium")
    fig.savefig(path, format="png", dpi=100)


def _move_into(tmp: Path, out: Path) -> None:
    """Move the files of ``tmp`` into ``out``: a rename of the folder where ``out`` does not exist yet."""
    if not out.exists():
        os.rename(tmp, out)
        return
    for f in sorted(tmp.iterdir()):
        os.replace(f, out / f.name)
    tmp.rmdir()


def _cmd_fit(args) -> int:
    import json
    import shutil
    import tempfile

    from identification.experiment import load_experiments

    out = Path(args.out)
    _check_output_folder(out, args.out)
    setup = load_experiments(args.experiments)  # every input error before any compile
    names, unit_list = setup.names(), setup.units()
    n_data = sum(int(e.data[c].shape[0]) for e in setup.experiments for c in e.channels())
    print(f"{PROG}: fit: {setup.source}: {setup.rig}, {len(setup.experiments)} experiment(s), {n_data} samples, "
          f"{len(names)} parameter(s) by {setup.options.method}", flush=True)

    import jax

    from identification.fit import fit, simulate_experiment, with_values

    from .simulate import SolverConfig

    enable_compilation_cache()
    first = []

    def progress(it, cost):
        first.append(cost)
        width, n = 20, setup.options.max_iterations
        done = min(width, round(width * (it + 1) / n))
        drop = f", {cost / first[0]:.2e} of the initial" if it and math.isfinite(first[0]) and first[0] > 0 else ""
        print(f"{PROG}: fit: iteration {it} cost {cost:.3e} [{'#' * done}{'.' * (width - done)}] "
              f"{it + 1}/{n}{drop}", flush=True)

    with _cacheable_error_checks():
        res = fit(setup.experiments, setup.shared, method=setup.options.method,
                  max_iterations=setup.options.max_iterations, rtol=setup.options.rtol, progress=progress)
        fitted_outputs = []
        k = len(setup.shared)
        for e in setup.experiments:
            values = list(res.estimates[: len(setup.shared)]) + list(res.estimates[k:k + len(e.local)])
            p = with_values(e.params, list(setup.shared) + list(e.local), [float(v) for v in values])
            k += len(e.local)
            tr = simulate_experiment(e, p, SolverConfig())
            jax.block_until_ready(tr.outputs)
            fitted_outputs.append({c: np.asarray(tr.outputs[c]) for c in e.channels()})
    if not (np.all(np.isfinite(res.estimates)) and np.isfinite(res.cost_final)):
        raise SimulationError(f"the fit failed: {res.stopped} (final cost {res.cost_final:g}); check the initial "
                              "values, the inputs and the window")

    from .params import dumps

    report = _fit_json(setup, res, names, unit_list)
    parent = out.resolve().parent
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=parent))
    try:
        (tmp / "fit.json").write_text(json.dumps(report, indent=2, allow_nan=False) + "\n")
        (tmp / "fitted_parameters.toml").write_text(
            f"# fitted by fcsjax fit from {setup.source}: the {setup.rig} rig's parameters (defaults and the fixed "
            "overrides common to all experiments) with the shared estimates\n"
            + dumps(setup.with_estimates(res.estimates)))
        for e, fo in zip(setup.experiments, fitted_outputs):
            _plot_experiment(tmp / f"fit_{e.name}.png", e, fo, f"{setup.rig}: experiment {e.name}, measured and fitted")
        _plot_cost(tmp / "cost.png", res.history)
        os.chmod(tmp, 0o777 & ~io._umask())
        _move_into(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise

    for name, unit, entry in zip(names, unit_list, report["parameters"].values()):
        se = entry["std_error"]
        se_text = f"{se:.3g}" if se is not None else "inf"
        print(f"{PROG}: fit: {name} = {entry['estimate']:.6g} +- {se_text} {unit} (initial {entry['initial']:.6g})")
    state = "converged" if res.converged else "NOT converged"
    print(f"{PROG}: fit: {state} after {res.iterations} iterations ({res.stopped}); cost {res.cost_initial:.4g} -> "
          f"{res.cost_final:.4g}, residual variance {res.residual_variance:.3g}, {res.wall_s:.1f} s")
    for line in res.identifiability:
        print(f"{PROG}: fit: identifiability: {line}")
    print(f"{PROG}: wrote {out}/fit.json, fitted_parameters.toml, cost.png and "
          f"{', '.join(f'fit_{e.name}.png' for e in setup.experiments)}")
    return 0


def _cmd_scenario(args) -> int:
    sys.stdout.write(DEFAULT_SCENARIO_TOML)
    return 0


# --------------------------------------------------------------------------------------------------
# main
# --------------------------------------------------------------------------------------------------


def _parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--traceback", action="store_true", help="show the full traceback of an error")
    parser = argparse.ArgumentParser(
        prog=PROG, description="Simulator of an active-active hydraulic flight control actuation system.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    pap = sub.add_parser(
        "paper", parents=[common], help="reproduce the paper's Section 4 (steps, margins, frequency responses)",
        description="Run the closed-loop analyses of the paper on the default parameters (or a parameter file) "
                    "and write DIR/metrics.json, DIR/report.md and the figures.",
    )
    pap.add_argument("--out", required=True, metavar="DIR", help="output folder (created; files in it replaced)")
    pap.add_argument("--quick", action="store_true", help="fewer frequencies and shorter sine records")
    pap.add_argument("--parameters", metavar="P.toml", help="parameter file (default: the built-in defaults)")
    pap.set_defaults(func=_cmd_paper)
    sim = sub.add_parser(
        "simulate", parents=[common], help="simulate a scenario and write its outputs",
        description="Simulate a scenario (TOML; without one, the built-in open-loop scenario) and write the "
                    "outputs as a bench-schema CSV and optionally a PNG overview.",
        epilog="Compiled code is cached in $FCSJAX_CACHE_DIR (default ~/.cache/fcsjax/jax; empty: off).",
    )
    sim.add_argument("scenario", nargs="?", metavar="SCENARIO.toml", help="scenario file (default: built-in)")
    sim.add_argument("--csv", required=True, metavar="OUT.csv", help="write the outputs here")
    sim.add_argument("--plot", metavar="OUT.png", help="also write an overview plot (PNG) here")
    sim.set_defaults(func=_cmd_simulate)
    scen = sub.add_parser("scenario", parents=[common], help="print the built-in scenario as TOML",
                          description="Print the built-in scenario as TOML, a template for scenario files.")
    scen.set_defaults(func=_cmd_scenario)
    fit = sub.add_parser(
        "fit", parents=[common], help="fit parameters to bench records (an experiment file)",
        description="Fit model parameters to bench-record CSVs as an experiment file describes them "
                    "(identification.experiment), and write DIR/fit.json, DIR/fitted_parameters.toml and plots.",
        epilog="Compiled code is cached in $FCSJAX_CACHE_DIR (default ~/.cache/fcsjax/jax; empty: off).",
    )
    fit.add_argument("experiments", metavar="EXPERIMENT.toml", help="experiment file")
    fit.add_argument("--out", required=True, metavar="DIR", help="output folder (created; files in it replaced)")
    fit.set_defaults(func=_cmd_fit)
    from identification.valve_fit import add_parser as add_fit_valve

    from .montecarlo import add_parser as add_montecarlo

    add_fit_valve(sub, common)
    add_montecarlo(sub, common)
    return parser


def _one_line(e: BaseException) -> str:
    lines = [ln.strip() for ln in str(e).strip().splitlines() if ln.strip()]
    return lines[0] if lines else type(e).__name__


def main(argv=None) -> int:
    """Run the command line with ``argv`` (default ``sys.argv[1:]``); returns the exit status."""
    parser = _parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # argparse: --help (0) or a usage error (2, message already printed)
        return e.code if isinstance(e.code, int) else 2
    if args.command is None:
        parser.print_help(sys.stderr)
        return 2
    try:
        return args.func(args)
    except (ValueError, OSError, RuntimeError) as e:
        # ScenarioError, ParameterError, UnitError, CsvError are ValueErrors; solver failures RuntimeErrors.
        if args.traceback:
            raise
        print(f"{PROG}: error: {_one_line(e)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
