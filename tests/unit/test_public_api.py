"""planner/__init__.py: every public name resolves to the object of its defining module, lazily."""

from __future__ import annotations

import importlib
import subprocess
import sys

import pytest

import planner


def test_all_names_resolve_to_their_modules() -> None:
    assert planner.__all__ == sorted(planner.__all__)
    assert set(planner.__all__) == set(planner._WHERE)
    for name in planner.__all__:
        module = importlib.import_module(planner._WHERE[name])
        assert getattr(planner, name) is getattr(module, name), name
    assert set(planner.__all__) <= set(dir(planner))


def test_unknown_name_is_an_attribute_error() -> None:
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        _ = planner.nope  # type: ignore[attr-defined]
    assert not hasattr(planner, "nope")


def test_import_planner_stays_light() -> None:
    probe = (
        "import sys, planner, planner.scenario.paths\n"
        "heavy = [m for m in ('numpy', 'cvxpy', 'scipy', 'viser', 'app') if m in sys.modules]\n"
        "assert not heavy, heavy\n"
        "from planner import SafetyParams\n"
        "assert 'numpy' in sys.modules and 'cvxpy' not in sys.modules\n"
    )
    res = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=False)
    assert res.returncode == 0, res.stderr
