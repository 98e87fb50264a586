"""Parameter files: the TOML form of :class:`fcsjax.physics.params.Params` (and a rig's tree).

Every dimensional value carries its unit, table ``actuator`` sets both actuators and ``actuator_1`` /
``actuator_2`` override one::

    [actuator.fluid]
    bulk_modulus = "1.4 GPa"
    [actuator_2.ehsv]
    null_bias = "0.1 mA"
    [surface]
    inertia = "2.0 kg m^2"

Values are read by the project's one quantity parser (:func:`fcsjax.physics.units.toml_quantity`) and
checked against each parameter's physical bounds; every error is one :class:`ParameterError` line
naming the file and the key.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

from fcsjax.files import output, toml as _toml_files
from fcsjax.files.toml import read_text
from fcsjax.physics import units
from fcsjax.physics.params import ParameterError, Params, check_value, field_meta, leaves_with_meta, replace, validate


def parse_value(path: str, raw, meta: dict) -> float:
    """The SI value of the TOML value ``raw`` of the parameter at ``path`` (``meta``: its field metadata),
    checked against its bounds; ParameterError naming ``path`` otherwise."""
    try:
        value = units.toml_quantity(raw, meta.get("unit", "1"))
    except units.UnitError as e:
        raise ParameterError(f"{path}: {e}") from None
    check_value(path, value, meta)
    return value


def _flatten(table: dict, prefix: str = ""):
    for key, val in table.items():
        if isinstance(val, dict):
            yield from _flatten(val, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}", val


def from_dict(table: dict, base: Params | None = None, source: str = "parameters") -> Params:
    """Parameters from a nested dict as read from TOML; ``actuator.*`` keys set both actuators.

    Keys not given keep their value in ``base`` (the defaults if None). Raises ParameterError naming
    the key for an unknown key, a missing or wrong unit, or an unphysical value.
    """
    params = Params() if base is None else base
    items = list(_flatten(table))
    # "actuator.x" first, so that "actuator_1.x" overrides it whatever the file's order.
    items.sort(key=lambda kv: 0 if kv[0].startswith("actuator.") else 1)
    for key, raw in items:
        both = key.startswith("actuator.") and hasattr(params, "actuator_1")  # a rig's tree has one "actuator"
        targets = [key.replace("actuator.", f"actuator_{k}.", 1) for k in (1, 2)] if both else [key]
        for path in targets:
            try:
                meta = field_meta(params, path)
            except ParameterError as e:
                raise ParameterError(f"{source}: {str(e).replace(repr(path), repr(key))}") from None
            try:
                value = parse_value(key, raw, meta)
            except ParameterError as e:
                raise ParameterError(f"{source}: {e}") from None
            params = replace(params, path, value)
    try:
        return validate(params)
    except ParameterError as e:
        raise ParameterError(f"{source}: {e}") from None


def load(path: str | Path, base: Params | None = None) -> Params:
    """Parameters from a TOML file (see the module docstring for the form)."""
    path = Path(path)
    text = read_text(path, ParameterError, "a parameter file")
    try:
        table = _toml_files.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ParameterError(f"{path}: malformed TOML: {e}") from None
    return from_dict(table, base, source=str(path))


def dumps(params: Params) -> str:
    """The TOML text of a parameter set, every value with its SI unit and its rationale as a comment."""
    lines = ["# fcsjax parameters (SI units; any unit of the same kind may be used instead)", ""]
    groups: dict[str, list[str]] = {}
    defaults = dict((path, value) for path, value, _ in leaves_with_meta(type(params)()))
    for path, value, meta in leaves_with_meta(params):
        group, name = path.rsplit(".", 1)
        unit = meta.get("unit", "1")
        quote = (lambda v: f'"{float(v)!r} {unit}"') if unit not in ("1", "") else (lambda v: f"{float(v)!r}")
        doc = meta.get("doc", "")
        if path in defaults and float(value) != float(defaults[path]):
            # The rationale is the default's: say so, so that a number it states is not read as this value's.
            doc = f"changed from the default {quote(defaults[path])}, whose rationale is: {doc}"
        groups.setdefault(group, []).append(f"{name} = {quote(value)}  # {doc}")
    for group, entries in groups.items():
        lines.append(f"[{group}]")
        lines.extend(entries)
        lines.append("")
    return "\n".join(lines)


def save(params: Params, path: str | Path) -> None:
    """Write ``params`` as TOML (atomically: a half-written file never appears at ``path``)."""
    output.write_text(path, dumps(params))
