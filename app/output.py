"""Output folders and JSON files of the commands (``run``, ``bench``, ``sweep``).

A folder that cannot be written is reported with one line *before* the work starts (it used
to surface as a traceback after the whole run), and JSON is written strictly: a non-finite
number becomes ``null`` instead of the invalid token ``NaN``.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any

from planner.exceptions import EllipsafeError


def new_folders(path: Path) -> list[Path]:
    """``path`` and its parents that do not exist yet, deepest first (what creating it adds)."""
    out: list[Path] = []
    p = Path(path).absolute()
    while not p.exists() and p != p.parent:
        out.append(p)
        p = p.parent
    return out


def remove_if_empty(folders: list[Path]) -> None:
    """Remove the folders (deepest first) that are still empty: a command that failed before
    writing anything leaves no empty output folder behind."""
    for folder in folders:
        try:
            folder.rmdir()  # only an empty folder goes
        except OSError:
            return


def writable_folder(path: Path, option: str = "--out") -> Path:
    """Create ``path`` (and its parents) and check that a file can be written in it.

    Raises:
        EllipsafeError: naming ``option`` and the reason (a parent that is a file, no
            permission, a read-only or virtual file system, …).
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise EllipsafeError(f"{option} {path}: exists and is not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=path, prefix=".ellipsafe-write-test-")
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        reason = exc.strerror or str(exc)
        raise EllipsafeError(f"{option} {path}: cannot write there ({reason})") from None
    return path


def _finite(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    return obj


def dumps(obj: Any, **kwargs: Any) -> str:
    """``json.dumps`` with every NaN or ±inf written as ``null`` (strict JSON)."""
    try:
        return json.dumps(obj, allow_nan=False, **kwargs)
    except ValueError:  # a non-finite float somewhere: replace them all (the rare, slow path)
        return json.dumps(_finite(obj), allow_nan=False, **kwargs)


def write_json(path: Path, obj: Any, **kwargs: Any) -> None:
    """Write ``obj`` as strict JSON (:func:`dumps`) to ``path``; an OSError becomes one line."""
    try:
        Path(path).write_text(dumps(obj, **kwargs), encoding="utf-8")
    except OSError as exc:
        raise EllipsafeError(f"{path}: cannot write ({exc.strerror or exc})") from None
