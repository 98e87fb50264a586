"""The installed packages lie inside the ranges pyproject.toml declares (the ranges the suite has been
run on): a newer diffrax, say, could change what fcsjax/solve/adjoint.py relies on without any other
test noticing at once."""

from __future__ import annotations

import re
import tomllib
from importlib import metadata
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
REQUIREMENTS = PROJECT["dependencies"] + [r for group in PROJECT["optional-dependencies"].values() for r in group]


def _version(text: str) -> tuple[int, ...]:
    """The release numbers of a version ('0.10.2' -> (0, 10, 2); '2.4.6rc1' -> (2, 4, 6))."""
    return tuple(int(re.match(r"\d+", part).group()) for part in text.split(".") if re.match(r"\d+", part))


def _bounds(requirement: str) -> tuple[str, tuple[int, ...], tuple[int, ...]]:
    m = re.fullmatch(r"([A-Za-z0-9_.-]+)>=([0-9.]+),<([0-9.]+)", requirement.replace(" ", ""))
    assert m, f"{requirement!r}: expected NAME>=LOW,<HIGH (both bounds)"
    return m.group(1), _version(m.group(2)), _version(m.group(3))


def _padded(v: tuple[int, ...], n: int = 4) -> tuple[int, ...]:
    return v + (0,) * (n - len(v))


@pytest.mark.parametrize("requirement", REQUIREMENTS)
def test_the_installed_version_lies_in_the_declared_range(requirement):
    name, low, high = _bounds(requirement)
    installed = _version(metadata.version(name))
    assert _padded(low) <= _padded(installed) < _padded(high), (name, metadata.version(name), requirement)


def test_the_version_reader_and_the_bounds_reader():
    assert _version("0.10.2") == (0, 10, 2) and _version("2.4.6rc1") == (2, 4, 6)
    assert _bounds("jax>=0.10.2,<0.11") == ("jax", (0, 10, 2), (0, 11))
    with pytest.raises(AssertionError, match="both bounds"):
        _bounds("jax>=0.10")
    assert not _padded((0, 11)) <= _padded((0, 11, 1)) < _padded((0, 11))
