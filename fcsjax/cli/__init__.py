"""The ``fcsjax`` command line (also ``python -m fcsjax``), one module per command::

    fcsjax simulate [SCENARIO.toml] --csv OUT.csv [--plot OUT.png]   # fcsjax.cli.simulate
    fcsjax scenario                                                   # fcsjax.cli.scenario
    fcsjax paper --out DIR [--quick] [--parameters P.toml] [--physics bench]   # fcsjax.cli.paper
    fcsjax fit EXPERIMENT.toml --out DIR                              # fcsjax.cli.fit
    fcsjax fit-fleet FLEET.toml --out DIR                             # fcsjax.cli.fit_fleet
    fcsjax design-test SPACE.toml --out DIR [--verify N]              # fcsjax.cli.design_test
    fcsjax fit-valve [--flow-gain F.csv ...] --supply-psi P --rated-current-ma I --out DIR   # fcsjax.cli.fit_valve
    fcsjax montecarlo [TOLERANCES.toml] --n N --scenario NAME --out DIR [--processes P]      # fcsjax.cli.montecarlo
    fcsjax allocate [TOLERANCES.toml] --limit "FIGURE pP <= VALUE" --out DIR [--n N]        # fcsjax.cli.allocate
    fcsjax track TRACK.toml --out DIR                                 # fcsjax.cli.track

Every command takes ``--traceback``. Every expected failure (a wrong scenario, parameter or unit, an
unreadable or unwritable file, a solver failure) prints one line ``fcsjax: error: ...`` to stderr and
exits with status 2; output files are written only after the computation succeeded, and atomically
(:mod:`fcsjax.files.output`), so none is left half-written. Ctrl-C (or SIGTERM) exits with status 130.

This package is the only place in fcsjax where argparse is used, and the only one that reaches into
``identification``.
"""

from __future__ import annotations

import argparse
import sys

from fcsjax.cli import allocate, design_test, fit, fit_fleet, fit_valve, montecarlo, paper, scenario, simulate, track
from fcsjax.cli.common import PROG, exit_now, one_line
from fcsjax.interrupts import INTERRUPTED, as_keyboard_interrupt

COMMANDS = (simulate, scenario, paper, fit, fit_fleet, design_test, fit_valve, montecarlo, allocate, track)
"""The command modules, in the order ``fcsjax --help`` lists them; each has ``add_parser`` and ``run``."""

__all__ = ["COMMANDS", "PROG", "console", "main", "parser"]


def parser() -> argparse.ArgumentParser:
    """The ``fcsjax`` argument parser with every command registered."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--traceback", action="store_true", help="show the full traceback of an error")
    p = argparse.ArgumentParser(
        prog=PROG, description="Simulator of an active-active hydraulic flight control actuation system.",
    )
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for command in COMMANDS:
        command.add_parser(sub, common)
    return p


def main(argv=None) -> int:
    """Run the command line with ``argv`` (default ``sys.argv[1:]``); returns the exit status."""
    p = parser()
    try:
        args = p.parse_args(argv)
    except SystemExit as e:  # argparse: --help (0) or a usage error (2, message already printed)
        return e.code if isinstance(e.code, int) else 2
    if args.command is None:
        p.print_help(sys.stderr)
        return 2
    try:
        with as_keyboard_interrupt():
            status = args.func(args)
            if INTERRUPTED.is_set() and status != 130:  # swallowed where no check followed: it ran to its end
                raise KeyboardInterrupt
            return status
    except (ValueError, OSError, RuntimeError) as e:
        # ScenarioError, ParameterError, UnitError, CsvError are ValueErrors; solver failures RuntimeErrors.
        if args.traceback:
            raise
        print(f"{PROG}: error: {one_line(e)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130


def console() -> int:
    """The ``fcsjax`` program (and ``python -m fcsjax``): :func:`main` on ``sys.argv``, and after an
    interrupt an immediate exit (:func:`~fcsjax.cli.common.exit_now`): a Ctrl-C that landed inside an
    import or a compile can leave XLA's state half-built, and the interpreter's shutdown then crashed on
    it (SIGSEGV after "fcsjax: interrupted", on CI). Every output is written atomically before, so
    nothing is left to flush but the streams."""
    status = main()
    return exit_now(status) if status == 130 else status
