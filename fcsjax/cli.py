"""The ``fcsjax`` command line (also ``python -m fcsjax``).

::

    fcsjax paper --out DIR [--quick] [--parameters P.toml]   # the paper's Section 4, reproduced
    fcsjax simulate [SCENARIO.toml] --csv OUT.csv [--plot OUT.png] [--traceback]
    fcsjax scenario            # print the built-in scenario as TOML (a template for your own)

``paper`` runs the closed-loop analyses of :mod:`fcsjax.paper` (steps, margins, frequency responses,
EHSV, force fight, a failure case) and writes ``DIR/metrics.json``, ``DIR/report.md`` and figures.

``simulate`` runs a scenario (:mod:`fcsjax.scenario`; without a file the built-in open-loop one),
writes the outputs in the bench schema (:mod:`fcsjax.io`) and prints a short summary. Compiled code
is kept in a persistent cache, ``$FCSJAX_CACHE_DIR`` or ``~/.cache/fcsjax/jax`` (set
``FCSJAX_CACHE_DIR=`` to an empty value to turn it off), so that running the same scenario
*structure* again does not compile again.

Every expected failure (a wrong scenario, parameter or unit, an unreadable or unwritable file, a
solver failure) prints one line ``fcsjax: error: ...`` to stderr and exits with status 2; output
files are written only after the simulation succeeded, and atomically, so none is left behind.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
from pathlib import Path

import numpy as np

from . import io
from .scenario import ACTIVE_ACTIVE, DEFAULT_SCENARIO_TOML, default_scenario, load_scenario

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
    """Turn on JAX's persistent compilation cache (call before the first compile); returns its folder."""
    import jax

    d = cache_dir()
    if d is None:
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

    dt = float(ts[1] - ts[0]) if ts.size > 1 else 0.0
    eq = "converged" if bool(np.asarray(tr.equilibrium_ok)) else "NOT converged (started from the initial guess)"
    print(f"{PROG}: {sc.source}: {sc.rig}, {_fmt_time(sc.duration)}, {ts.size} samples every {_fmt_time(dt)}")
    print(f"{PROG}: {steps} solver steps in {wall:.2f} s wall time (with any compiling); initial equilibrium {eq}")
    if sc.rig == ACTIVE_ACTIVE:
        name, what = "force_fight", "force fight"
    else:
        name, what = "force_1", "lug force"
    k = int(np.argmax(np.abs(outputs[name])))
    print(f"{PROG}: peak {what} {abs(outputs[name][k]):.1f} N at t = {ts[k]:g} s")

    title = sc.description or sc.source
    io.write_outputs(ts, outputs, csv=args.csv, png=args.plot, title=f"{sc.rig}: {title}")
    print(f"{PROG}: wrote {', '.join(outs)}")
    return 0


def _cmd_paper(args) -> int:
    from . import paper
    from .params import load

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise OSError(f"cannot write {args.out}: it exists and is not a folder")
    parent = out.resolve().parent
    if not parent.is_dir():
        raise OSError(f"cannot write {args.out}: folder {str(parent)!r} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK) or (out.is_dir() and not os.access(out, os.W_OK | os.X_OK)):
        raise OSError(f"cannot write {args.out}: not writable")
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
