"""Ctrl-C (SIGINT) and SIGTERM end every long command at once, with exit status 130, while it compiles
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
}
# Seconds after the first line: inside XLA's compile of the first big program. The Monte Carlo at 12 s
# is the case that crashed (before its run went into a worker thread: SIGSEGV 7.8 s after the
# signal; at 6 s, still tracing, it exited 130).
AFTER_S = {"paper": 8.0, "montecarlo": 12.0, "fit-fleet": 6.0, "design-test": 8.0, "allocate": 10.0}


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
    p = subprocess.Popen(fcsjax_argv([*argv, "--out", str(out)]), cwd=ROOT, env=env,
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


@pytest.mark.parametrize("command", COMMANDS)
def test_a_signal_during_the_compile_ends_the_command_with_130_at_once(command, tmp_path):
    out = tmp_path / "out"
    rc, waited, text = signalled(COMMANDS[command], out, after_s=AFTER_S[command])
    assert rc == 130 and waited < 5, (rc, waited, text[-2000:])
    assert "interrupted" in text and "Traceback" not in text and "FATAL" not in text, text[-2000:]
    assert not (out / "summary.json").exists() and not (out / "metrics.json").exists()
    assert not (out / "fleet.json").exists() and not (out / "design.json").exists()
    assert not (out / "allocation.json").exists()


def test_sigterm_ends_a_monte_carlo_as_ctrl_c_does(tmp_path):
    rc, waited, text = signalled(COMMANDS["montecarlo"], tmp_path / "out", sig=signal.SIGTERM,
                                 after_s=AFTER_S["montecarlo"])
    assert rc == 130 and waited < 5, (rc, waited, text[-2000:])
    assert "the finished chunks are kept" in text
