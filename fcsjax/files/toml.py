"""Reading TOML input files with one-line errors: the shared base of the scenario and experiment
readers. Every error names the file and the dotted key (``"file.toml: inputs.current_1.amplitude:
..."``) and is an instance of the reader's own error class."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

from fcsjax.physics import units

describe = units.describe_toml


def loads(text: str) -> dict:
    """``tomllib.loads``, with a document nested past Python's recursion limit (tables or arrays
    hundreds deep) refused as malformed TOML (``tomllib.TOMLDecodeError``) like any other, instead of
    a RecursionError that names no file."""
    import tomllib

    try:
        return tomllib.loads(text)
    except RecursionError:
        raise tomllib.TOMLDecodeError("nested too deep") from None


def join(prefix: str, key: str) -> str:
    """``prefix.key`` (``key`` alone at the top level)."""
    return f"{prefix}.{key}" if prefix else key


def quote(k: str) -> str:
    """A TOML key as written in a path: quoted where it holds dots or other characters."""
    return k if re.match(r"^[A-Za-z0-9_-]+$", k) else f'"{k}"'


def value(v) -> str:
    """A TOML value written inline: a boolean, number, string, array or inline table."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{quote(k)} = {value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def dumps(table: dict, prefix: str = "") -> str:
    """A TOML document of ``table``: its plain keys first, then a ``[section]`` per sub-table, and an
    array of tables (a list of dicts) as ``[[name]]`` entries. ``tomllib.loads(dumps(t)) == t``."""
    lines, subs, arrays = [], [], []
    for k, v in table.items():
        if isinstance(v, dict):
            subs.append((k, v))
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            arrays.append((k, v))
        else:
            lines.append(f"{quote(k)} = {value(v)}")
    out = ([f"[{prefix}]"] if prefix and lines else []) + lines + ([""] if lines else [])
    text = "\n".join(out) + ("\n" if out else "")
    for k, v in subs:
        text += dumps(v, join(prefix, quote(k)))
    for k, entries in arrays:
        name = join(prefix, quote(k))
        for e in entries:
            plain = {a: b for a, b in e.items() if not isinstance(b, dict)}
            text += f"[[{name}]]\n" + "".join(f"{quote(a)} = {value(b)}\n" for a, b in plain.items()) + "\n"
            for a, b in e.items():
                if isinstance(b, dict):
                    text += dumps(b, join(name, quote(a)))
    return text


def read_text(path: Path, error_class: type[ValueError], what: str = "file") -> str:
    """The UTF-8 text of ``path``; ``error_class`` with one line naming the file if it cannot be read."""
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise error_class(f"{path}: no such file") from None
    except IsADirectoryError:
        raise error_class(f"{path}: is a folder, not {what}") from None
    except UnicodeDecodeError as e:
        raise error_class(f"{path}: not a UTF-8 text file ({e.reason} at byte {e.start})") from None
    except OSError as e:
        raise error_class(f"{path}: cannot read: {e.strerror or e}") from None


MISSING = object()
"""The default of :meth:`Reader.get` for a required key."""


class Reader:
    """Checks of TOML values; ``error_class`` (a ValueError) is what every check raises.

    ``key`` is always the dotted path of the value in the file, as the error message shows it.
    """

    def __init__(self, source: str, error_class: type[ValueError]):
        self.source = source
        self.error_class = error_class

    def error(self, key: str, msg: str) -> ValueError:
        return self.error_class(f"{self.source}: {key}: {msg}" if key else f"{self.source}: {msg}")

    def fail(self, key: str, msg: str):
        """Raise :meth:`error`."""
        raise self.error(key, msg)

    def get(self, parent: dict, key: str, where: str = "", default=MISSING):
        """``parent[key]``, or ``default`` where it is absent; an error naming ``where.key`` where it is
        absent and required (no default)."""
        if key in parent:
            return parent[key]
        if default is MISSING:
            raise self.error(join(where, key), "missing (required)")
        return default

    def table(self, key: str, raw, allowed, required=()) -> dict:
        """``raw`` if it is a table with only ``allowed`` keys and all ``required`` ones."""
        if not isinstance(raw, dict):
            raise self.error(key, f"expected a table, got {describe(raw)}")
        for k in raw:
            if k not in allowed:
                raise self.error(join(key, quote(k)), f"unknown key (allowed here: {', '.join(allowed)})")
        for k in required:
            if k not in raw:
                raise self.error(join(key, k), "missing (required)")
        return raw

    def string(self, key: str, raw, choices=None) -> str:
        """``raw`` if it is a string (one of ``choices`` where given)."""
        if not isinstance(raw, str):
            raise self.error(key, f"expected a string, got {describe(raw)}")
        if choices is not None and raw not in choices:
            raise self.error(key, f"{raw!r} is not one of {', '.join(choices)}")
        return raw

    def quantity(self, key: str, raw, si_unit: str, example_unit: str | None = None) -> float:
        """An SI value from ``"2 mA"``: refuses a missing, unknown or mis-dimensioned unit and non-finite
        values (:func:`fcsjax.physics.units.toml_quantity`)."""
        try:
            return units.toml_quantity(raw, si_unit, example_unit)
        except units.UnitError as e:
            raise self.error(key, str(e)) from None

    def number(self, key: str, raw, *, positive: bool = False, integer: bool = False):
        """``raw`` if it is a finite TOML number (an integer where ``integer``; above zero where ``positive``)."""
        if isinstance(raw, bool) or not isinstance(raw, (int, float)) or (integer and not isinstance(raw, int)):
            raise self.error(key, f"expected {'an integer' if integer else 'a number'}, got {describe(raw)}")
        if not math.isfinite(raw) or (positive and raw <= 0):
            raise self.error(key, f"{raw!r} must be {'positive and ' if positive else ''}finite")
        return raw

    def positive_integer(self, key: str, raw) -> int:
        """``raw`` if it is an integer of at least 1 (an iteration or step count)."""
        if isinstance(raw, bool) or not isinstance(raw, int) or raw < 1:
            raise self.error(key, f"expected a positive integer, got {describe(raw)}")
        return raw

    def fraction(self, key: str, raw) -> float:
        """``raw`` as a float if it is a number strictly between 0 and 1 (a relative tolerance)."""
        if isinstance(raw, bool) or not isinstance(raw, (int, float)) or not (0 < raw < 1):
            raise self.error(key, f"expected a number between 0 and 1, got {describe(raw)}")
        return float(raw)
