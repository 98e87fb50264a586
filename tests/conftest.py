"""Test configuration: 64-bit floats everywhere, and ``--runslow`` for the tests marked ``slow``.

pyproject's ``addopts = "-m 'not slow'"`` deselects the slow tests by default; ``--runslow`` lifts that
deselection (``-m slow`` instead runs the slow tests only).
"""

import jax
import pytest

jax.config.update("jax_enable_x64", True)  # once, before any test builds an array (importing fcsjax does it too)


def pytest_addoption(parser):
    parser.addoption("--runslow", action="store_true", default=False, help="also run the tests marked slow")


def pytest_configure(config):
    # The deselection by marker reads config.option.markexpr at collection; clear the default
    # "not slow" there so that --runslow really runs everything.
    if config.getoption("--runslow") and config.option.markexpr.replace('"', "").replace("'", "").strip() == "not slow":
        config.option.markexpr = ""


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
