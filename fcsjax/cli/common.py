"""What every command shares: the program name, the solver-failure error and the one-line message."""

from __future__ import annotations

from fcsjax.files.cache import PROG

__all__ = ["PROG", "SimulationError", "one_line", "say"]


class SimulationError(RuntimeError):
    """The solver failed, or the simulation produced non-finite outputs."""


def one_line(e: BaseException) -> str:
    """The first non-empty line of an error's message (its type's name where there is none)."""
    lines = [ln.strip() for ln in str(e).strip().splitlines() if ln.strip()]
    return lines[0] if lines else type(e).__name__


def say(command: str | None, message: str, **kw) -> None:
    """Print ``fcsjax: COMMAND: message`` (``fcsjax: message`` without a command), flushed."""
    print(f"{PROG}: {command}: {message}" if command else f"{PROG}: {message}", flush=True, **kw)
