"""The API reference, generated from the docstrings by pdoc, warnings as errors::

    python docs/api.py --out api        # api/index.html, one page per module

Every module of ``fcsjax`` and ``identification`` is documented (a package's ``__all__`` would
otherwise hide its submodules from pdoc). tests/test_api_docs.py builds it in the default run.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
import warnings
from pathlib import Path

PACKAGES = ("fcsjax", "identification")


def modules() -> list[str]:
    """The modules to name to pdoc: each top-level package, and every module whose parent package
    has an ``__all__`` (pdoc takes the others in with their parent)."""
    names = []
    for top in PACKAGES:
        pkg = importlib.import_module(top)
        names.append(top)
        for info in pkgutil.walk_packages(pkg.__path__, top + "."):
            if info.name.endswith("__main__"):
                continue
            parent = importlib.import_module(info.name.rsplit(".", 1)[0])
            if hasattr(parent, "__all__"):
                names.append(info.name)
    return names


def build(out: Path) -> list[Path]:
    """Write the reference into ``out``; a pdoc warning raises (RuntimeError naming it)."""
    import pdoc
    import pdoc.render

    pdoc.render.configure(docformat="restructuredtext", show_source=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        try:
            pdoc.pdoc(*modules(), output_directory=out)
        except Warning as w:
            raise RuntimeError(f"pdoc: {w}") from None
    return sorted(out.rglob("*.html"))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="folder for the HTML pages")
    args = ap.parse_args(argv)
    pages = build(Path(args.out))
    print(f"api: {len(pages)} pages in {args.out}/ (index.html)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
