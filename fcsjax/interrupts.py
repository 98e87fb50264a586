"""How Ctrl-C (SIGINT) and SIGTERM reach the ``fcsjax`` command, from its first moment.

A signal that comes while the command's modules are still importing (JAX and the plant take a
second or two) must neither print a traceback from inside an import nor be lost: Python's own
handler raises KeyboardInterrupt wherever the interpreter stands, and one raised inside a
garbage-collection callback (JAX registers one) is printed as "Exception ignored" and dropped, after
which the command went on to fit for a minute. So importing :mod:`fcsjax` as the command installs
:func:`defer_while_starting`'s handler, which only notes the signal in :data:`INTERRUPTED`; the
command line (:func:`as_keyboard_interrupt`) then raises it as KeyboardInterrupt at its start and on
every later signal, and :func:`fcsjax.cli.common.in_worker` raises it where a KeyboardInterrupt was
swallowed again. Imported by fcsjax's ``__init__`` before JAX, so it imports nothing heavy.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading

__all__ = ["INTERRUPTED", "as_keyboard_interrupt", "defer_while_starting", "is_the_command"]

INTERRUPTED = threading.Event()
"""Set by every Ctrl-C or SIGTERM that the command's handlers receive."""

SIGNALS = (signal.SIGINT, signal.SIGTERM)


def is_the_command(argv0: str | None = None, orig_argv=None) -> bool:
    """Whether this process is the ``fcsjax`` command: the console script (``argv[0]`` named
    ``fcsjax``) or ``python -m fcsjax`` (whose ``argv[0]`` is ``-m`` while the package imports)."""
    argv0 = sys.argv[0] if argv0 is None and sys.argv else argv0 or ""
    orig = list(getattr(sys, "orig_argv", []) if orig_argv is None else orig_argv)
    as_module = any(a == "-m" and b == "fcsjax" for a, b in zip(orig, orig[1:]))
    return os.path.basename(argv0) == "fcsjax" or as_module


def _note(signum, frame):
    INTERRUPTED.set()


def _installable(sig) -> bool:
    """Not a signal the process inherited as ignored (a shell's background job ignores SIGINT)."""
    return signal.getsignal(sig) is not signal.SIG_IGN


def defer_while_starting() -> None:
    """Where this process is the command, note Ctrl-C and SIGTERM in :data:`INTERRUPTED` until the
    command line takes them over (instead of raising them inside an import)."""
    if not is_the_command() or threading.current_thread() is not threading.main_thread():
        return
    for sig in SIGNALS:
        if _installable(sig):
            signal.signal(sig, _note)


@contextlib.contextmanager
def as_keyboard_interrupt():
    """Ctrl-C and SIGTERM as KeyboardInterrupt while a command runs (from the main thread only, where
    Python runs signal handlers): SIGTERM ends a command as Ctrl-C does (exit 130, the best point
    written where the command keeps one) instead of killing it where it stands. Each sets
    :data:`INTERRUPTED`, and one noted while the command started is raised on entry."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum, frame):
        INTERRUPTED.set()
        raise KeyboardInterrupt

    if signal.getsignal(signal.SIGINT) is not _note:  # not started as the command: a fresh start
        INTERRUPTED.clear()
    previous = {sig: signal.signal(sig, interrupt) for sig in SIGNALS if _installable(sig)}
    try:
        if INTERRUPTED.is_set():  # noted while the command's modules imported
            raise KeyboardInterrupt
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
