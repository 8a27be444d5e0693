"""Where ``package://`` URIs of URDFs point: the optional ``example-robot-data`` package.

The PyPI package ``example-robot-data`` (``pip install 'ellipsafe[robots]'``) installs its robot
descriptions under ``<site-packages>/cmeel.prefix/share/example-robot-data``; its URDFs name their
meshes ``package://example-robot-data/robots/<robot>_description/meshes/...``. A robot spec names
such a URDF by the same kind of URI (``urdf = "package://example-robot-data/robots/..."``), so no
file of the package is ever copied into this repository.
"""

from __future__ import annotations

import importlib.metadata
from collections.abc import Callable
from pathlib import Path

from planner.exceptions import SpecError

#: The package name as it appears after ``package://``, and its distribution on PyPI.
PACKAGES = {"example-robot-data": "example-robot-data", "example_robot_data": "example-robot-data"}
INSTALL_HINT = "install it with: pip install 'ellipsafe[robots]'"


def package_dir(package: str) -> Path:
    """Root folder of a ``package://`` package.

    Raises:
        SpecError: an unknown package, or one that is not installed.
    """
    dist = PACKAGES.get(package)
    if dist is None:
        raise SpecError(
            f"package://{package}: unknown package (known: {', '.join(sorted(set(PACKAGES)))})"
        )
    try:
        root = Path(str(importlib.metadata.distribution(dist).locate_file("cmeel.prefix")))
    except importlib.metadata.PackageNotFoundError:
        raise SpecError(f"package://{package}: {dist} is not installed; {INSTALL_HINT}") from None
    path = root / "share" / dist
    if not path.is_dir():
        raise SpecError(f"package://{package}: {dist} is installed but {path} is missing")
    return path


def resolve(uri: str, base: Path | None = None) -> Path:
    """The file a URDF reference names: ``package://pkg/rest``, ``file://``, or a path
    (relative to ``base``).

    Raises:
        SpecError: a ``package://`` URI of an unknown or missing package.
    """
    if uri.startswith("package://"):
        package, _, rest = uri[len("package://") :].partition("/")
        return package_dir(package) / rest
    if uri.startswith("file://"):
        return Path(uri[len("file://") :])
    path = Path(uri)
    return path if path.is_absolute() or base is None else base / path


def filename_handler(urdf_path: Path) -> Callable[[str], str]:
    """A yourdfpy ``filename_handler`` resolving mesh references of the URDF at ``urdf_path``.

    A reference that cannot be resolved is returned unchanged (yourdfpy then skips its mesh).
    """
    base = Path(urdf_path).parent

    def handler(fname: str) -> str:
        try:
            return str(resolve(fname, base))
        except SpecError:
            return fname

    return handler
