"""Ctrl-C (SIGINT) and SIGTERM end every command at once, with exit status 130, while it compiles
or computes, and leave no output half-written. Each command runs in its own process on its shipped
input, no compilation cache; the signal goes once the command has printed its first line (its input
read, its compile begun) and a moment more. (fit: tests/test_fit_cli.py, at the compile and after the
first iteration.)"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

COMMANDS = {
    "paper": ["paper", "--quick"],
    "montecarlo": ["montecarlo", "--n", "4", "--chunk-size", "4"],
    "fit-fleet": ["fit-fleet", "identification/example_fleet/fleet.toml"],
    "design-test": ["design-test", "identification/example/design_space.toml"],
    "allocate": ["allocate", "--limit", "force_fight_peak_N p99 <= 15 kN", "--n", "16", "--verify", "0"],
    "simulate": ["simulate", "--csv", "{out}.csv", "--plot", "{out}.png"],
    "fit-valve": ["fit-valve", "{curves}"],
}
# Seconds after the first line: inside XLA's compile of the first big program. The Monte Carlo at 12 s
# is the case that crashed (before its run went into a worker thread: SIGSEGV 7.8 s after the
# signal; at 6 s, still tracing, it exited 130).
AFTER_S = {"paper": 8.0, "montecarlo": 12.0, "fit-fleet": 6.0, "design-test": 8.0, "allocate": 10.0, "simulate": 2.0,
           "fit-valve": 1.0}


def fcsjax_argv(args) -> list[str]:
    """``python -m fcsjax ARGS`` with Python's own Ctrl-C handler installed first: a process started
    from a shell's background job inherits SIGINT ignored, and Python then keeps it ignored. (Set in
    the child's Python, not by a preexec_fn, which runs between fork and exec of this multithreaded
    process.)"""
    boot = ("import runpy, signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
            "sys.argv = ['fcsjax', *sys.argv[1:]]; runpy.run_module('fcsjax', run_name='__main__')")
    return [sys.executable, "-c", boot, *args]


def signalled(argv, out: Path, sig=signal.SIGINT, after_s: float = 2.0):
    """``python -m fcsjax ARGV --out OUT`` sent ``sig`` ``after_s`` seconds after its first line of
    output: its exit status, the seconds from the signal to its exit, and what it printed."""
    env = dict(os.environ, FCSJAX_CACHE_DIR="")
    argv = [a.format(out=out) for a in argv] if any("{out}" in a for a in argv) else [*argv, "--out", str(out)]
    p = subprocess.Popen(fcsjax_argv(argv), cwd=ROOT, env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines, first = [], threading.Event()

    def read():
        for line in p.stdout:
            lines.append(line)
            first.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    assert first.wait(120), "no output"
    time.sleep(after_s)
    assert p.poll() is None, "".join(lines)  # still at work when the signal comes
    t0 = time.monotonic()
    p.send_signal(sig)
    try:
        rc = p.wait(60)
    finally:
        p.kill()
    waited = time.monotonic() - t0
    reader.join(5)
    return rc, waited, "".join(lines)


def signalled_when(argv, sig, when):
    """``python -m fcsjax ARGV`` in a subprocess, sent ``sig`` once ``when(lines)`` holds for its output
    so far (or ``when`` seconds after the start, where a number): its exit status, the seconds from
    the signal to its first line after it (the acknowledgement), the seconds from the signal to the
    exit, and its output."""
    env = dict(os.environ, FCSJAX_CACHE_DIR="")
    p = subprocess.Popen(fcsjax_argv(argv), cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                         text=True)
    lines, seen, sent, acknowledged = [], threading.Event(), [], []

    def read():
        for line in p.stdout:
            lines.append(line)
            if sent and not acknowledged:
                acknowledged.append(time.monotonic())
            if not isinstance(when, (int, float)) and when(lines):
                seen.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        if isinstance(when, (int, float)):
            time.sleep(when)
        else:
            assert seen.wait(300), "".join(lines)
        t0 = time.monotonic()
        sent.append(t0)
        p.send_signal(sig)
        rc = p.wait(60)
    finally:
        p.kill()
    waited = time.monotonic() - t0
    reader.join(5)
    return rc, (acknowledged[0] - t0 if acknowledged else float("inf")), waited, "".join(lines)


def _valve_curves(folder: Path) -> list[str]:
    """fit-valve's options for four synthetic static curves (test_valve_fit's valve and bench)."""
    from test_valve_fit import ARGS, COND, TRUE

    from fcsjax.physics.params import Fluid
    from identification import valve as vf

    curves = vf.synthetic_curves(TRUE, Fluid(), COND, n=200, noise=0.003, hysteresis=0.6e-3, seed=5)
    options = {vf.FLOW_GAIN: "--flow-gain", vf.PRESSURE_GAIN: "--pressure-gain", vf.LEAKAGE: "--leakage",
               vf.FLOW_VS_DP: "--flow-vs-dp"}
    argv = []
    for kind, curve in curves.items():
        vf.write_curve_csv(folder / f"{kind}.csv", curve)
        argv += [options[kind], str(folder / f"{kind}.csv")]
    return argv + ARGS


@pytest.mark.parametrize("command", COMMANDS)
def test_a_signal_during_the_compile_ends_the_command_with_130_at_once(command, tmp_path):
    out = tmp_path / "out"
    argv = COMMANDS[command]
    if "{curves}" in argv:
        argv = [b for a in argv for b in (_valve_curves(tmp_path) if a == "{curves}" else [a])]
    rc, waited, text = signalled(argv, out, after_s=AFTER_S[command])
    assert rc == 130 and waited < 5, (rc, waited, text[-2000:])
    assert "interrupted" in text and "Traceback" not in text and "FATAL" not in text, text[-2000:]
    assert not (out / "summary.json").exists() and not (out / "metrics.json").exists()
    assert not (out / "fleet.json").exists() and not (out / "design.json").exists()
    assert not (out / "allocation.json").exists() and not (out / "valve_fit.json").exists()
    assert not tmp_path.joinpath("out.csv").exists() and not tmp_path.joinpath("out.png").exists()


def test_sigterm_ends_a_monte_carlo_as_ctrl_c_does(tmp_path):
    rc, waited, text = signalled(COMMANDS["montecarlo"], tmp_path / "out", sig=signal.SIGTERM,
                                 after_s=AFTER_S["montecarlo"])
    assert rc == 130 and waited < 5, (rc, waited, text[-2000:])
    assert "the finished chunks are kept" in text


def test_a_signal_ends_a_monte_carlo_of_several_processes_and_its_processes(tmp_path):
    """``fcsjax montecarlo --processes 2`` signalled while its processes compile: it stops them (each
    exits as Ctrl-C has it, its finished chunks kept) and exits 130 at once, naming the chunk folder;
    no summary written, no process left running."""
    out = tmp_path / "out"
    rc, _, waited, text = signalled_when(COMMANDS["montecarlo"] + ["--processes", "2", "--out", str(out)],
                                         signal.SIGINT, AFTER_S["montecarlo"])
    assert rc == 130 and waited < 10, (rc, waited, text[-2000:])
    assert "the finished chunks are kept" in text and "Traceback" not in text, text[-2000:]
    assert not (out / "summary.json").exists()
    assert (out / "chunks" / "manifest.json").exists()  # its processes had started
    left = subprocess.run(["pgrep", "-f", str(out)], capture_output=True, text=True).stdout
    assert left.strip() == "", left


def _signalled_at_import(module: str, argv) -> tuple[int, float, str]:
    """``fcsjax ARGV`` (started as the command, as :func:`fcsjax_argv` does) sent SIGINT by a thread of
    its own the moment ``module`` appears in ``sys.modules``: a signal while that module imports. Its
    exit status, the seconds from the start to its exit, and what it printed."""
    boot = ("import os, runpy, signal, sys, threading, time; signal.signal(signal.SIGINT, signal.default_int_handler)\n"
            "def shoot():\n"
            f"    while {module!r} not in sys.modules: time.sleep(0.001)\n"
            "    os.kill(os.getpid(), signal.SIGINT)\n"
            "threading.Thread(target=shoot, daemon=True).start()\n"
            "sys.argv = ['fcsjax', *sys.argv[1:]]; runpy.run_module('fcsjax', run_name='__main__')")
    t0 = time.monotonic()
    p = subprocess.run([sys.executable, "-c", boot, *argv], cwd=ROOT, env=dict(os.environ, FCSJAX_CACHE_DIR=""),
                       capture_output=True, text=True, timeout=120)
    return p.returncode, time.monotonic() - t0, p.stdout + p.stderr


@pytest.mark.parametrize("module", ["jax", "identification.experiment"])
def test_a_signal_while_the_command_imports_ends_it_with_130_and_no_traceback(module, tmp_path):
    """Ctrl-C while JAX imports (before the command line runs) and while the fit's own modules import
    (inside the command): exit 130 at once with one line, no traceback, nothing written. Python's own
    handler had raised the first inside an import (a traceback, exit -2) or inside JAX's
    garbage-collection callback, where it was printed as "Exception ignored" and the fit went on; the
    second ended on CI in a crash of the interpreter's shutdown (SIGSEGV after "interrupted")."""
    out = tmp_path / "out"
    rc, wall, text = _signalled_at_import(module, ["fit", "identification/example/experiment.toml", "--out", str(out)])
    assert rc == 130, (rc, text[-2000:])
    assert text.strip().splitlines()[-1] == "fcsjax: interrupted", text[-2000:]
    assert "Traceback" not in text and "Exception ignored" not in text and "iteration" not in text, text[-2000:]
    assert wall < 60 and not out.exists()
