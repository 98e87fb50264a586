"""Stand-ins for expensive functions that keep the real function's signature.

``stand_in(monkeypatch, target, name, impl)`` replaces ``target.name`` (``target`` a module or class,
or a dotted path naming the attribute itself, as monkeypatch takes it) by ``impl``, every call to it
first bound to the real function's signature (``inspect.signature(real).bind``): a caller that passes
an argument the real function lacks, or misses one it needs, fails the test with the real function's
TypeError instead of passing a stand-in that takes anything (the way ``fcsjax fit-fleet`` once passed
``shooting_segments`` to ``fit`` while its test's stand-in accepted any keyword).
"""

from __future__ import annotations

import functools
import importlib
import inspect


def _resolve(target, name):
    if name is None:  # a dotted path to the attribute itself
        module, _, attr = target.rpartition(".")
        return importlib.import_module(module), attr
    return target, name


def bound(real, impl):
    """``impl``, each of its calls first bound to ``real``'s signature."""
    sig = inspect.signature(real)

    @functools.wraps(impl)
    def call(*args, **kwargs):
        try:
            sig.bind(*args, **kwargs)
        except TypeError as e:
            raise TypeError(f"{real.__qualname__}() would refuse this call: {e}") from None
        return impl(*args, **kwargs)

    return call


def stand_in(monkeypatch, target, name=None, impl=None):
    """Replace ``target.name`` (or the attribute a dotted ``target`` names, ``name`` then the stand-in
    itself where ``impl`` is not given) by ``impl`` bound to the real one's signature."""
    if impl is None and callable(name):
        name, impl = None, name
    owner, attr = _resolve(target, name)
    real = getattr(owner, attr)
    monkeypatch.setattr(owner, attr, bound(real, impl))
    return real
