"""The browser test's acceptance under load (issue #17): consecutive runs beside CPU hogs.

    python scripts/browser_under_load.py [--runs 10] [--hogs 2] [--test NAME ...] [--out CSV]

Starts ``--hogs`` CPU-bound processes (a busy loop each), then runs the selected tests of
``tests/system/test_browser.py`` (default ``test_demo_in_a_real_browser``) in a fresh pytest
process ``--runs`` times in a row, one process per run, without xdist. Stops at the first
failure. Prints one row per run (result, wall time, the 1-minute load average at its end) and
writes them to ``--out``; exits 1 unless every run passed. The hogs are killed on every exit.
"""

from __future__ import annotations

import argparse
import csv
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HOG = "while True: pass"


def run_once(tests: list[str], log: Path) -> tuple[bool, float]:
    select = " or ".join(tests)
    cmd = [sys.executable, "-m", "pytest", "-n0", "-q", "-p", "no:cacheprovider",
           "tests/system/test_browser.py", "-k", select]  # fmt: skip
    t0 = time.monotonic()
    with log.open("w") as fh:
        res = subprocess.run(cmd, cwd=ROOT, stdout=fh, stderr=subprocess.STDOUT, check=False)
    return res.returncode == 0, time.monotonic() - t0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", type=int, default=10)
    parser.add_argument("--hogs", type=int, default=2)
    parser.add_argument("--test", nargs="+", default=["test_demo_in_a_real_browser"])
    parser.add_argument("--out", type=Path, default=Path("runs/browser_under_load.csv"))
    args = parser.parse_args(argv)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    hogs = [subprocess.Popen([sys.executable, "-c", HOG]) for _ in range(args.hogs)]
    rows: list[dict[str, object]] = []
    try:
        for k in range(1, args.runs + 1):
            log = args.out.with_name(f"{args.out.stem}_{k}.log")
            ok, seconds = run_once(args.test, log)
            row = {"run": k, "passed": ok, "seconds": round(seconds, 1),
                   "load_1min": round(os.getloadavg()[0], 2), "log": str(log)}  # fmt: skip
            rows.append(row)
            print(row, flush=True)
            if not ok:
                break
    finally:
        for h in hogs:
            h.kill()
    with args.out.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]) if rows else ["run"])
        writer.writeheader()
        writer.writerows(rows)
    passed = sum(bool(r["passed"]) for r in rows)
    print(f"{passed} consecutive passes of {args.runs} beside {args.hogs} hogs")
    return 0 if passed == args.runs else 1


if __name__ == "__main__":
    sys.exit(main())
