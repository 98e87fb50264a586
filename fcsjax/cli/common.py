"""What every command shares: the program name, the solver-failure error and the one-line message."""

from __future__ import annotations

from fcsjax.files.cache import PROG

__all__ = ["PROG", "SimulationError", "one_line"]


class SimulationError(RuntimeError):
    """The solver failed, or the simulation produced non-finite outputs."""


def one_line(e: BaseException) -> str:
    """The first non-empty line of an error's message (its type's name where there is none)."""
    lines = [ln.strip() for ln in str(e).strip().splitlines() if ln.strip()]
    return lines[0] if lines else type(e).__name__
