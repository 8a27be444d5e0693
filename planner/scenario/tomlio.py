"""Reading a TOML data file with one clear error per failure (file, encoding, syntax)."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from planner.exceptions import SpecError


def read_toml(path: Path, missing: str) -> dict[str, Any]:
    """Parse ``path``; every failure is a :class:`SpecError` naming the file.

    Args:
        path: the file.
        missing: what to call it when it does not exist ("scenario file", "robot spec").
    """
    try:
        return tomllib.loads(path.read_text(encoding="utf-8-sig"))  # a BOM is not an error
    except FileNotFoundError:
        raise SpecError(f"{path}: no such {missing}") from None
    except UnicodeDecodeError as exc:
        raise SpecError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except OSError as exc:
        raise SpecError(f"{path}: cannot read ({exc.strerror or exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"{path}: TOML syntax error: {exc}") from None
