"""The tests' stand-ins keep the real function's signature (tests/standins.py)."""

import types

import pytest
from standins import stand_in


def test_a_stand_in_refuses_a_call_the_real_function_would_refuse(monkeypatch):
    def real(experiments, shared, *, max_iterations=10, progress=None):
        raise AssertionError("the stand-in runs instead")

    space = types.SimpleNamespace(fit=real)
    stand_in(monkeypatch, space, "fit", lambda *a, **kw: "stand-in")
    assert space.fit([], [], max_iterations=3) == "stand-in"
    with pytest.raises(TypeError, match=r"real\(\) would refuse this call: .*shooting_segments"):
        space.fit([], [], shooting_segments=2)  # the keyword the fleet once passed
    with pytest.raises(TypeError, match="would refuse"):
        space.fit([])  # a missing argument
