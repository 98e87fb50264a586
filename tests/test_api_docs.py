"""The API reference builds from the docstrings with pdoc, its warnings as errors (docs/api.py), and
has a page for every module of fcsjax and identification."""

from __future__ import annotations

import importlib.util
import pkgutil
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _api():
    spec = importlib.util.spec_from_file_location("api", ROOT / "docs" / "api.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_api_reference_builds_with_a_page_per_module(tmp_path):
    import fcsjax
    import identification

    pages = _api().build(tmp_path)
    names = {p.relative_to(tmp_path).with_suffix("").as_posix().replace("/", ".") for p in pages}
    for pkg in (fcsjax, identification):
        expected = {pkg.__name__} | {m.name for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + ".")
                                     if not m.name.endswith("__main__")}
        assert expected <= names, sorted(expected - names)
    fit_page = (tmp_path / "identification" / "fit.html").read_text()
    assert "levenberg_marquardt" in fit_page and "Levenberg-Marquardt" in fit_page
