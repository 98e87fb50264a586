"""Test configuration: 64-bit floats everywhere, ``--runslow`` for the tests marked ``slow``, the
worker processes, and a compilation cache of the run's own.

pyproject's ``addopts = "-m 'not slow' -n auto --dist loadfile"`` deselects the slow tests by default
(``--runslow`` lifts that deselection; ``-m slow`` instead runs the slow tests only) and shares the
test files among worker processes, one per core and at most 4 (:func:`pytest_xdist_auto_num_workers`;
``-n 0`` runs them all in this process). Most of a cold run is XLA compiling, one core per compile.

Each process caches compiled code in a fresh folder of its own (``FCSJAX_CACHE_DIR``, removed at its
end) unless the caller set ``FCSJAX_CACHE_DIR``: so a run is cold, as on CI, whatever the user's
``~/.cache/fcsjax`` holds, and never writes there; and two workers never read an entry that the
other is still writing (JAX writes its cache's entries in place).
"""

import os
import shutil
import tempfile

import jax
import pytest

_OWN_CACHE = None

jax.config.update("jax_enable_x64", True)  # once, before any test builds an array (importing fcsjax does it too)


def pytest_addoption(parser):
    parser.addoption("--runslow", action="store_true", default=False, help="also run the tests marked slow")


def pytest_xdist_auto_num_workers(config):
    """``-n auto``: one worker per core this process may use, at most 4 (each worker holds its own
    compiled programs, a few GB late in a run)."""
    return max(1, min(len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1, 4))


def pytest_configure(config):
    global _OWN_CACHE
    # a worker inherits the environment of the process that started it, its folder included: a
    # folder this file made (named in _FCSJAX_TEST_CACHE) is replaced by one of the worker's own
    if "FCSJAX_CACHE_DIR" not in os.environ or os.environ["FCSJAX_CACHE_DIR"] == os.environ.get("_FCSJAX_TEST_CACHE"):
        _OWN_CACHE = tempfile.mkdtemp(prefix="fcsjax-test-cache-")
        os.environ["FCSJAX_CACHE_DIR"] = os.environ["_FCSJAX_TEST_CACHE"] = _OWN_CACHE
    # The deselection by marker reads config.option.markexpr at collection; clear the default
    # "not slow" there so that --runslow really runs everything.
    if config.getoption("--runslow") and config.option.markexpr.replace('"', "").replace("'", "").strip() == "not slow":
        config.option.markexpr = ""


def pytest_unconfigure(config):
    if _OWN_CACHE is not None:
        os.environ.pop("FCSJAX_CACHE_DIR", None)
        os.environ.pop("_FCSJAX_TEST_CACHE", None)
        shutil.rmtree(_OWN_CACHE, ignore_errors=True)


def pytest_collection_modifyitems(config, items):
    # Belt and braces for a run that names no marker expression at all (e.g. addopts overridden with
    # -o addopts=""): slow tests still need --runslow or an explicit -m.
    if config.getoption("--runslow") or config.option.markexpr:
        return
    skip = pytest.mark.skip(reason="slow: pass --runslow (or -m slow) to run it")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop JAX's in-memory compiled programs after each test module (no fixture shares them across
    modules). A full run compiles thousands of programs in one process; kept, their code mappings and
    memory only grow, and late in the run XLA's CPU compiler aborted (issue 13's notes)."""
    yield
    jax.clear_caches()
    from fcsjax.files.cache import clear_kept_programs

    clear_kept_programs()
