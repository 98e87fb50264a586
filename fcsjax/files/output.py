"""Writing outputs so that a failure never leaves half a result: one output-folder helper and one
atomic file writer, used by every command that writes.

:func:`check_output_folder` refuses, before any compiling, a folder that cannot be made or written.
:func:`output_folder` yields a temporary folder beside the target; when its body succeeds the files
are moved in (the folder renamed where the target does not exist yet, else file by file, replacing
files of the same name); when it raises (an error, Ctrl-C) the temporary folder is removed and the
target is left as it was. :func:`atomic_paths` does the same for single files.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np


def umask() -> int:
    """The process's file-creation mask (read without changing it)."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


def check_output_folder(out: str | Path) -> Path:
    """``out`` as a Path; OSError (one line) where it exists and is not a folder, where its parent folder
    does not exist, or where it (or its parent, to create it) is not writable."""
    p = Path(out)
    if p.exists() and not p.is_dir():
        raise OSError(f"cannot write {out}: it exists and is not a folder")
    parent = p.resolve().parent
    if not parent.is_dir():
        raise OSError(f"cannot write {out}: folder {str(parent)!r} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK) or (p.is_dir() and not os.access(p, os.W_OK | os.X_OK)):
        raise OSError(f"cannot write {out}: not writable")
    try:  # the access bits do not tell everything (root, read-only or special file systems): try it
        os.rmdir(tempfile.mkdtemp(prefix=f".{p.name}.", suffix=".probe", dir=parent))
    except OSError as e:
        raise OSError(f"cannot write {out}: {e.strerror or e}") from None
    return p


def check_output_file(path: str | Path) -> Path:
    """``path`` as a Path; OSError (one line) where it is a folder or its folder is missing or not writable."""
    p = Path(path)
    folder = p.parent
    if p.is_dir():
        raise OSError(f"cannot write {path}: it is a folder")
    if not folder.is_dir():
        raise OSError(f"cannot write {path}: folder {str(folder)!r} does not exist")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise OSError(f"cannot write {path}: folder {str(folder)!r} is not writable")
    return p


@contextlib.contextmanager
def output_folder(out: str | Path):
    """Yield a temporary folder beside ``out``; move its files into ``out`` when the body succeeds.

    The body writes every output into the yielded folder. On success the folder gets the usual
    permissions (``0o777`` less the umask) and becomes ``out`` (or its files replace those of the same
    name in an existing ``out``); if the body raises, nothing in ``out`` changes.
    """
    out = check_output_folder(out)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.resolve().parent))
    try:
        yield tmp
        os.chmod(tmp, 0o777 & ~umask())
        if not out.exists():
            os.rename(tmp, out)
            return
        for f in sorted(tmp.iterdir()):
            os.replace(f, out / f.name)
        tmp.rmdir()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


@contextlib.contextmanager
def atomic_paths(*paths):
    """Yield a temporary path next to each of ``paths``; on success rename each onto its target.

    If the body raises, every temporary file is removed and no target is touched, so several outputs
    appear together or not at all.
    """
    targets = [Path(p) for p in paths]
    temps = []
    try:
        for p in targets:
            fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
            os.close(fd)
            temps.append(Path(tmp))
        yield temps
        mode = 0o666 & ~umask()
        for tmp, p in zip(temps, targets):
            os.chmod(tmp, mode)
            os.replace(tmp, p)
    finally:
        for tmp in temps:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()


def write_text(path: str | Path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    with atomic_paths(path) as (tmp,):
        tmp.write_text(text, encoding="utf-8")


def write_json(path: str | Path, doc) -> None:
    """Write ``doc`` as indented JSON (:func:`jsonable` first: non-finite floats become null), atomically."""
    write_text(path, json.dumps(jsonable(doc), indent=2, allow_nan=False) + "\n")


def save_npz(path: str | Path, **arrays) -> None:
    """``numpy.savez`` to ``path`` atomically."""
    with atomic_paths(path) as (tmp,):
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)


def jsonable(x):
    """JSON-ready: floats (non-finite as None), lists and dicts of them, numpy scalars and arrays."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if np.isfinite(x) else None
    return x


def figure(**kwargs):
    """A matplotlib ``Figure`` with its own Agg canvas (``kwargs`` to ``Figure``): for writing PNGs
    without pyplot, so that no global backend is set or figure kept in the process (a notebook's
    backend stays its own)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(**kwargs)
    FigureCanvasAgg(fig)
    return fig

