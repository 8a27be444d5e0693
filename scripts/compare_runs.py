"""Bit-identity check of a refactor: the 16-run scenario matrix and the bench at REF and here.

    python scripts/compare_runs.py [--base main] [--out DIR] [--skip-bench]

A temporary ``git worktree`` of REF is made; then every run of ``scripts/scenario_matrix.py``
(4 shipped scenarios × QP/QPS × candidate 1/2), with ``--prediction point`` and with
``--prediction set`` (32 runs, every option passed explicitly: never a default), and the bench
(``ellipsafe bench --formulations qp qps --repeats 1 --no-realtime --prediction point``) run
once with REF's code and once with this checkout's. Each tree runs its own ``app``/``planner``
(cwd and ``PYTHONPATH`` set to the tree, checked before the runs) on this interpreter's
dependencies, and reads its own ``robots/`` and ``static_scenarios/`` (``ELLIPSAFE_ROOT`` unset).

Every logged array and number of ``log.json`` must be equal to the bit (``np.array_equal`` on
arrays, ``==`` on numbers, strings and flags) but the wall-clock timing fields (:data:`TIMING`);
of the bench, the deterministic columns of ``bench.csv`` (:data:`BENCH_COLUMNS`: sizes, steps,
OSQP iterations, Clarabel solves, fallbacks, max SI). Prints a table; exits 1 on any difference.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ("two_link_hrc", "two_link_rrc", "itri_hrc", "itri_rrc")
FORMULATIONS = ("qp", "qps")
CANDIDATES = (1, 2)
PREDICTIONS = ("point", "set")
#: wall-clock fields of log.json (replans[r] and summary): the only ones not compared
TIMING = frozenset(
    {"time_s", "predict_s", "linearize_s", "solve_s", "replan_time_median_s", "replan_time_p99_s"}
)
#: the bench's columns that do not depend on the clock
BENCH_COLUMNS = (
    "n_variables", "n_equalities", "ineq_min", "ineq_max", "steps_to_goal", "n_steps",
    "n_replans", "osqp_iters", "backup_solves", "fallbacks", "errors", "max_si",
)  # fmt: skip
CLI = "import sys; from app.cli.main import main; sys.exit(main(sys.argv[1:]))"
PROBE = "import app, planner; print(planner.__file__); print(app.__file__)"


def tree_env(tree: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "ELLIPSAFE_ROOT"}
    env["PYTHONPATH"] = str(tree)
    env["MPLBACKEND"] = "Agg"
    return env


def check_tree(tree: Path) -> None:
    """The tree's own packages are the ones imported there (not the venv's editable install)."""
    res = subprocess.run(
        [sys.executable, "-c", PROBE],
        cwd=tree,
        env=tree_env(tree),
        capture_output=True,
        text=True,
        check=True,
    )
    for path in res.stdout.split():
        if not Path(path).resolve().is_relative_to(tree.resolve()):
            raise SystemExit(f"{tree}: imports {path}, not its own code")


def cli(tree: Path, *argv: str) -> None:
    res = subprocess.run(
        [sys.executable, "-c", CLI, *argv],
        cwd=tree,
        env=tree_env(tree),
        capture_output=True,
        text=True,
        check=False,
    )
    if res.returncode != 0:
        raise SystemExit(f"{tree}: ellipsafe {' '.join(argv)} failed:\n{res.stderr[-2000:]}")


def runs(scenarios: tuple[str, ...] = SCENARIOS) -> list[tuple[str, str, int, str]]:
    return [
        (name, form, cand, pred)
        for pred in PREDICTIONS
        for name in scenarios
        for form in FORMULATIONS
        for cand in CANDIDATES
    ]


def run_matrix(tree: Path, out: Path, scenarios: tuple[str, ...], say: Any) -> None:
    for name, form, cand, pred in runs(scenarios):
        folder = out / f"{name}_{form}_c{cand}_{pred}"
        t0 = time.perf_counter()
        cli(tree, "run", name, "--formulation", form, "--candidate", str(cand),
            "--prediction", pred, "--out", str(folder))  # fmt: skip
        say(f"{folder.name} ({time.perf_counter() - t0:.0f} s)")


def run_bench(tree: Path, out: Path) -> None:
    cli(tree, "bench", "--formulations", "qp", "qps", "--repeats", "1", "--no-realtime",
        "--prediction", "point", "--out", str(out))  # fmt: skip


def _numeric(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _flat_numbers(x: Any) -> np.ndarray | None:
    """A nested list of numbers as an array (None where it is not one, e.g. ragged or mixed)."""
    try:
        arr = np.asarray(x)
    except ValueError:
        return None
    return arr if arr.dtype.kind in "iuf" else None


def diff(a: Any, b: Any, path: str, out: list[str], counted: list[int]) -> None:
    """Append to ``out`` every place where a and b differ (timing fields skipped)."""
    if isinstance(a, dict) and isinstance(b, dict):
        if (a.keys() ^ b.keys()) - TIMING:  # a timing field new on one side is no difference
            out.append(f"{path}: keys {sorted((a.keys() ^ b.keys()) - TIMING)}")
        for k in a.keys() & b.keys():
            if k not in TIMING:
                diff(a[k], b[k], f"{path}.{k}", out, counted)
        return
    if isinstance(a, list) and isinstance(b, list):
        arr_a, arr_b = _flat_numbers(a), _flat_numbers(b)
        if arr_a is not None and arr_b is not None and arr_a.size:
            counted[0] += arr_a.size
            if not (arr_a.dtype == arr_b.dtype and np.array_equal(arr_a, arr_b)):
                where = "shape" if arr_a.shape != arr_b.shape else "values"
                out.append(f"{path}: {where} differ")
            return
        if len(a) != len(b):
            out.append(f"{path}: length {len(a)} != {len(b)}")
        for i, (x, y) in enumerate(zip(a, b, strict=False)):
            diff(x, y, f"{path}[{i}]", out, counted)
        return
    counted[0] += 1
    if type(a) is not type(b) or a != b:
        shown = f"{a!r} != {b!r}" if _numeric(a) or _numeric(b) else "differ"
        out.append(f"{path}: {shown}")


def compare_logs(base: Path, here: Path) -> tuple[int, list[str]]:
    a = json.loads((base / "log.json").read_text())
    b = json.loads((here / "log.json").read_text())
    problems: list[str] = []
    counted = [0]
    diff(a, b, "log", problems, counted)
    return counted[0], problems


def compare_bench(base: Path, here: Path) -> list[tuple[str, str, list[str]]]:
    def rows(folder: Path) -> dict[tuple[str, str], dict[str, str]]:
        with (folder / "bench.csv").open(newline="", encoding="utf-8") as fh:
            return {(r["scenario"], r["formulation"]): r for r in csv.DictReader(fh)}

    ra, rb = rows(base), rows(here)
    out = []
    for key in sorted(ra.keys() | rb.keys()):
        if key not in ra or key not in rb:
            out.append((*key, ["row missing on one side"]))
            continue
        bad = [
            f"{c}: {ra[key][c]} != {rb[key][c]}" for c in BENCH_COLUMNS if ra[key][c] != rb[key][c]
        ]
        out.append((*key, bad))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--base", default="main", help="the git revision to compare with (main)")
    parser.add_argument(
        "--out", type=Path, default=None, help="keep the runs here (default: a temporary folder)"
    )
    parser.add_argument("--skip-bench", action="store_true", help="the 32 runs only")
    parser.add_argument(
        "--scenarios",
        nargs="+",
        choices=SCENARIOS,
        default=SCENARIOS,
        help="a subset (a quick check)",
    )
    args = parser.parse_args(argv)

    def say(msg: str) -> None:
        print(f"[compare] {msg}", file=sys.stderr, flush=True)

    rev = subprocess.run(
        ["git", "rev-parse", "--short", args.base], cwd=ROOT, capture_output=True, text=True,
        check=True,
    ).stdout.strip()  # fmt: skip
    head = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
        check=True,
    ).stdout.strip()  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="compare_runs_") as tmp:
        out = args.out or Path(tmp) / "runs"
        base_tree = Path(tmp) / "base"
        subprocess.run(
            ["git", "worktree", "add", "--detach", str(base_tree), rev], cwd=ROOT,
            capture_output=True, check=True,
        )  # fmt: skip
        try:
            trees = {"base": base_tree, "here": ROOT}
            for tree in trees.values():
                check_tree(tree)
            for side, tree in trees.items():
                say(f"{side}: {tree}")
                run_matrix(tree, out / side, tuple(args.scenarios), say)
                if not args.skip_bench:
                    t0 = time.perf_counter()
                    run_bench(tree, out / side / "bench")
                    say(f"bench ({time.perf_counter() - t0:.0f} s)")
        finally:
            subprocess.run(
                ["git", "worktree", "remove", "--force", str(base_tree)], cwd=ROOT,
                capture_output=True, check=False,
            )  # fmt: skip
        failed = 0
        print(f"base {args.base} ({rev}) against the working tree (HEAD {head})\n")
        print("| run | steps | values compared | differences |")
        print("| --- | --- | --- | --- |")
        for name, form, cand, pred in runs(tuple(args.scenarios)):
            folder = f"{name}_{form}_c{cand}_{pred}"
            n, problems = compare_logs(out / "base" / folder, out / "here" / folder)
            steps = len(json.loads((out / "here" / folder / "log.json").read_text())["steps"])
            failed += bool(problems)
            shown = "none" if not problems else f"{len(problems)}: " + "; ".join(problems[:3])
            print(f"| {name} {form.upper()} c{cand} {pred} | {steps} | {n} | {shown} |")
        if not args.skip_bench:
            print("\n| bench row | compared | differences |")
            print("| --- | --- | --- |")
            for scen, form, bad in compare_bench(out / "base" / "bench", out / "here" / "bench"):
                failed += bool(bad)
                shown = "none" if not bad else "; ".join(bad)
                print(f"| {scen} {form} | {', '.join(BENCH_COLUMNS)} | {shown} |")
        verdict = "bit-identical" if not failed else f"{failed} DIFFERING"
        print(f"\n{verdict} (timing fields ignored: {', '.join(sorted(TIMING))})")
        return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
