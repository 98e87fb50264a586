"""What every command shares: the program name, the solver-failure error, the one-line message, and
the worker thread that lets Ctrl-C stop a long computation at once."""

from __future__ import annotations

import os
import sys
import threading

from fcsjax.files.cache import PROG
from fcsjax.interrupts import INTERRUPTED

__all__ = ["GRACE_S", "PROG", "SimulationError", "exit_now", "in_worker", "one_line"]


class SimulationError(RuntimeError):
    """The solver failed, or the simulation produced non-finite outputs."""


def one_line(e: BaseException) -> str:
    """The first non-empty line of an error's message (its type's name where there is none)."""
    lines = [ln.strip() for ln in str(e).strip().splitlines() if ln.strip()]
    return lines[0] if lines else type(e).__name__


GRACE_S = 2.0  # how long an interrupted worker may take to reach its next check before it is abandoned


def in_worker(fn, stop: threading.Event):
    """``fn()`` in a daemon thread, the main thread waiting so that Ctrl-C is seen at once (a jitted call
    or an XLA compile holds the main thread's signal handling until it returns); on Ctrl-C ``stop`` is
    set, the worker gets :data:`GRACE_S` to stop at its next check, and KeyboardInterrupt is raised here
    (``in_worker.abandoned`` says whether the worker was still busy). A signal whose KeyboardInterrupt
    Python swallowed (:mod:`fcsjax.interrupts`) is raised here too, before the worker starts or within
    0.1 s while it runs."""
    box = {}
    in_worker.abandoned = False
    # The worker's own "done" flag, not Thread.is_alive(): on CPython 3.11 a join() that Ctrl-C
    # interrupts marks the thread as stopped while it still runs (the bpo-45274 workaround), so the
    # caller took a worker inside XLA for finished, returned, and the interpreter's shutdown aborted
    # ("FATAL: exception not rethrown", SIGABRT) or crashed under it.
    done = threading.Event()

    def target():
        try:
            box["value"] = fn()
        except BaseException as e:  # noqa: BLE001 - handed to the main thread
            box["error"] = e
        finally:
            done.set()

    worker = threading.Thread(target=target, name="fcsjax-worker", daemon=True)
    try:
        if INTERRUPTED.is_set():  # a signal swallowed before the computation began
            raise KeyboardInterrupt
        worker.start()  # inside: a Ctrl-C while start() waits for the thread to run is handled alike
        while not done.wait(0.1):
            if INTERRUPTED.is_set():  # a signal swallowed while waiting
                raise KeyboardInterrupt
    except KeyboardInterrupt:
        stop.set()
        try:
            done.wait(GRACE_S)
        except KeyboardInterrupt:  # a second Ctrl-C: stop waiting for the worker
            pass
        in_worker.abandoned = not done.is_set()
        raise
    if "error" in box:
        raise box["error"]
    return box["value"]


in_worker.abandoned = False


def exit_now(status: int):
    """End the process with ``status`` at once, output flushed, without waiting for a worker thread
    still inside XLA (whose interpreter shutdown would wait for, or crash in, the solve in flight)."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(status)
