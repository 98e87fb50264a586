"""``fcsjax scenario``: print the built-in scenario as TOML, a template for scenario files."""

from __future__ import annotations

import sys

from fcsjax.scenario import DEFAULT_SCENARIO_TOML


def add_parser(sub, common) -> None:
    p = sub.add_parser("scenario", parents=[common], help="print the built-in scenario as TOML",
                       description="Print the built-in scenario as TOML, a template for scenario files.")
    p.set_defaults(func=run)


def run(args) -> int:
    sys.stdout.write(DEFAULT_SCENARIO_TOML)
    return 0
