"""Every scenario × {QP, QPS} × {candidate 1, 2} headless, beside the dissertation's figures.

    python scripts/scenario_matrix.py [--out runs/matrix] [--nlp] [--prediction set|point]

Writes ``matrix.md`` (and prints it): steps to goal, max SI (ground truth, as logged, and as
recomputed independently from the logged states by the end-to-end tests' dense sampling of every
agent surface, ``tests.integration.test_scenarios_e2e.recomputed_si``), max |jerk|, fallbacks,
median replan time; with ``--nlp`` also NLP on two_link_hrc and the largest
end-effector path deviation between NLP, QP and QPS (candidate 1).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from app.cli.main import main as cli

# the independent recomputation of the SI lives with the end-to-end tests (not installed)
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tests.integration.test_scenarios_e2e import recomputed_si

SCENARIOS = ["two_link_hrc", "two_link_rrc", "itri_hrc", "itri_rrc"]
# Tables 5.2 and 5.4 (candidate 1): iterations to goal per formulation.
THESIS_STEPS = {
    "two_link_hrc": {"nlp": 334, "qp": 337, "qps": 334},
    "two_link_rrc": {"nlp": 238, "qp": 236, "qps": 236},
    "itri_hrc": {"nlp": 258, "qp": 228, "qps": 219},
    "itri_rrc": {"nlp": 360, "qp": 306, "qps": 306},
}
THESIS_NOTE = {
    "itri_hrc": {"qps": "SI 1.0217 at step 100", "qp": "jerk > 2000 at step 100"},
}


def _run(name: str, formulation: str, candidate: int, out: Path, prediction: str) -> dict:
    folder = out / f"{name}_{formulation}_c{candidate}_{prediction}"
    code = cli(
        [
            "run",
            name,
            "--formulation",
            formulation,
            "--candidate",
            str(candidate),
            "--prediction",
            prediction,
            "--out",
            str(folder),
        ]
    )
    if code != 0:
        raise SystemExit(f"run failed: {name} {formulation} c{candidate}")
    return json.loads((folder / "log.json").read_text())


def _path_deviation(a: dict, b: dict) -> float:
    """Largest distance between the two end-effector paths at equal times (m)."""
    ea = np.array([s["ee"] for s in a["steps"]])
    eb = np.array([s["ee"] for s in b["steps"]])
    k = min(len(ea), len(eb))
    return float(np.linalg.norm(ea[:k] - eb[:k], axis=1).max())


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=Path("runs/matrix"))
    parser.add_argument("--nlp", action="store_true")
    parser.add_argument("--prediction", choices=("point", "set"), default="set")
    args = parser.parse_args(argv)
    rows = [
        "| scenario | formulation | candidate | steps to goal (thesis) | max SI | max SI "
        "(recomputed) | max abs jerk (rad/s³) | fallbacks | silent / agent-caused | "
        "replan median / p99 (ms) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    docs: dict[tuple[str, str, int], dict] = {}
    for name in SCENARIOS:
        for formulation in ("qp", "qps"):
            for candidate in (1, 2):
                doc = _run(name, formulation, candidate, args.out, args.prediction)
                docs[(name, formulation, candidate)] = doc
                s = doc["summary"]
                thesis = THESIS_STEPS[name][formulation] if candidate == 1 else "–"
                steps = s["steps_to_goal"] if s["reached_goal"] else "not reached"
                rows.append(
                    f"| {name} | {formulation.upper()} | {candidate} | {steps} ({thesis}) | "
                    f"{s['max_si']:.4f} | {recomputed_si(doc).max():.4f} | "
                    f"{s['max_abs_jerk']:.0f} | {s['fallbacks']} | "
                    f"{s['silent_violations']} / {s['agent_caused_violations']} | "
                    f"{1e3 * s['replan_time_median_s']:.1f} / {1e3 * s['replan_time_p99_s']:.1f} |"
                )
    text = "\n".join(rows) + "\n"
    if args.nlp:
        nlp = _run("two_link_hrc", "nlp", 1, args.out, args.prediction)
        s = nlp["summary"]
        qp, qps = docs[("two_link_hrc", "qp", 1)], docs[("two_link_hrc", "qps", 1)]
        text += (
            f"\nNLP on two_link_hrc: goal at step {s['steps_to_goal']} (thesis 334), max SI "
            f"{s['max_si']:.4f}, max |jerk| {s['max_abs_jerk']:.0f}, replan median "
            f"{1e3 * s['replan_time_median_s']:.0f} ms. Largest end-effector path deviation: "
            f"NLP–QP {_path_deviation(nlp, qp) * 100:.1f} cm, "
            f"NLP–QPS {_path_deviation(nlp, qps) * 100:.1f} cm, "
            f"QP–QPS {_path_deviation(qp, qps) * 100:.1f} cm.\n"
        )
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "matrix.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
