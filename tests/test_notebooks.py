"""The notebooks in ``notebooks/``: clean nbformat-4 JSON, and every code cell runs.

Jupyter is not needed: each notebook's code cells are ``exec``-ed in order in one fresh namespace,
with matplotlib on the Agg backend and the working directory a temporary folder (so a notebook that
writes files leaves nothing behind). A failing cell is reported with its index and the head of its
source. The notebooks must be stored without outputs (stripped), so their git diffs stay readable.

Cost: ``paper_walkthrough`` compiles the closed-loop step and the linearisation once each (~60 s on
2 cores); everything else it runs reuses those two programs.
"""

from __future__ import annotations

import json
import re
import traceback
from pathlib import Path

import matplotlib
import pytest

NOTEBOOKS = sorted((Path(__file__).resolve().parent.parent / "notebooks").glob("*.ipynb"))
CELL_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")  # nbformat 4.5


def _load(path: Path) -> dict:
    return json.loads(path.read_text(encoding="utf-8"))


def _source(cell: dict) -> str:
    return "".join(cell["source"])


def test_the_walkthrough_is_collected():
    assert any(p.name == "paper_walkthrough.ipynb" for p in NOTEBOOKS)


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_is_clean_nbformat4(path):
    nb = _load(path)
    for key in ("cells", "metadata", "nbformat", "nbformat_minor"):
        assert key in nb, f"{path.name}: no top-level {key!r}"
    assert nb["nbformat"] == 4 and nb["nbformat_minor"] >= 5, f"{path.name}: not nbformat 4.5+"
    assert isinstance(nb["metadata"], dict) and isinstance(nb["cells"], list) and nb["cells"]
    ids = []
    for k, cell in enumerate(nb["cells"]):
        where = f"{path.name} cell {k}"
        assert cell.get("cell_type") in ("code", "markdown", "raw"), f"{where}: cell_type {cell.get('cell_type')!r}"
        assert isinstance(cell.get("metadata"), dict), f"{where}: no metadata dict"
        assert isinstance(cell.get("id"), str) and CELL_ID.match(cell["id"]), f"{where}: bad id {cell.get('id')!r}"
        ids.append(cell["id"])
        src = cell.get("source")
        assert isinstance(src, list) and all(isinstance(s, str) for s in src), f"{where}: source is not a list of str"
        assert all(s.endswith("\n") for s in src[:-1]), f"{where}: source lines must end with a newline"
        if cell["cell_type"] == "code":
            assert cell.get("outputs") == [], f"{where}: stored outputs (strip them)"
            assert cell.get("execution_count") is None, f"{where}: stored execution_count (strip it)"
            magics = [s for s in src if s.lstrip().startswith(("%", "!"))]
            assert not magics, f"{where}: IPython magics or shell escapes cannot run under plain exec: {magics}"
    assert len(set(ids)) == len(ids), f"{path.name}: duplicate cell ids"


# Notebooks whose run takes minutes on 2 cores (each compiles fits or designs through the solver):
# run with --runslow. fit_walkthrough: 226 s in a full run (2026-12-20).
SLOW = {"fit_walkthrough", "design_walkthrough", "allocation_walkthrough"}


@pytest.mark.parametrize("path", [pytest.param(p, marks=pytest.mark.slow) if p.stem in SLOW else p for p in NOTEBOOKS],
                         ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs(path, tmp_path, monkeypatch):
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    monkeypatch.chdir(tmp_path)
    namespace = {"__name__": "__main__"}
    cells = [(k, c) for k, c in enumerate(_load(path)["cells"]) if c["cell_type"] == "code"]
    assert cells, f"{path.name}: no code cells"
    try:
        for k, cell in cells:
            src = _source(cell)
            try:
                exec(compile(src, f"<{path.name} cell {k}>", "exec"), namespace)
            except Exception as e:
                head = "\n".join(src.splitlines()[:8])
                pytest.fail(f"{path.name}: cell {k} (id {cell['id']!r}) raised {type(e).__name__}: {e}\n"
                            f"--- source head ---\n{head}\n--- traceback ---\n{traceback.format_exc()}",
                            pytrace=False)
    finally:
        plt.close("all")
