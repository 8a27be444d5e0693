"""The whole bench: every case of the grid, then the micro-benchmarks."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from app.bench.cases import Capture, CaseResult, run_case
from app.bench.config import BenchConfig
from app.bench.micro import bench_gradients, bench_overhead
from app.bench.timing import machine_info


@dataclass
class BenchReport:
    """All results of one bench run."""

    config: BenchConfig
    cases: list[CaseResult]
    gradients: dict[str, Any] | None
    overhead: dict[str, Any] | None
    machine: dict[str, str]
    elapsed_s: float


def median_run(runs: Sequence[CaseResult]) -> CaseResult:
    """The run with the median mean replan time (the lower middle one of an even number), with
    every run's mean and p99 attached in run order."""
    order = sorted(range(len(runs)), key=lambda i: runs[i].mean_ms)
    chosen = runs[order[(len(runs) - 1) // 2]]
    chosen.runs_mean_ms = tuple(r.mean_ms for r in runs)
    chosen.runs_p99_ms = tuple(r.p99_ms for r in runs)
    chosen.runs_agree = len({(r.steps_to_goal, round(r.max_si, 9)) for r in runs}) == 1
    return chosen


def run_bench(config: BenchConfig, progress: Callable[[str], None] | None = None) -> BenchReport:
    """Every case of the grid, then the micro-benchmarks on the captured QP replan."""
    t0 = time.perf_counter()
    say = progress or (lambda _msg: None)
    cases: list[CaseResult] = []
    capture: Capture | None = None
    for name in config.scenarios:
        for form in config.formulations:
            say(f"{name} {form} ...")
            nlp = form == "nlp"
            runs = [
                run_case(
                    name,
                    form,
                    max_steps=config.max_steps,
                    max_replans=config.nlp_replans if nlp else None,
                    time_budget_s=config.nlp_budget_s if nlp else None,
                    capture=form == "qp" and name == config.micro_scenario and i == 0,
                    progress=progress,
                    prediction=config.prediction,
                )
                for i in range(1 if nlp else max(config.repeats, 1))
            ]
            case = median_run(runs)
            say(f"{name} {form}: {case.coverage}, mean {case.mean_ms:.2f} ms")
            cases.append(case)
            capture = next((r.capture for r in runs if r.capture is not None), capture)
            if config.realtime and not nlp:
                say(f"{name} {form} real time ...")
                case = run_case(
                    name,
                    form,
                    max_steps=config.max_steps,
                    progress=progress,
                    realtime=True,
                    prediction=config.prediction,
                )
                say(f"{name} {form} rt: {case.coverage}, {case.deadline_hits} deadline hits")
                cases.append(case)
    gradients = overhead = None
    if config.micro_scenario is not None:
        if capture is None:
            say(f"capturing a {config.micro_scenario} QP replan ...")
            steps = min(config.max_steps or 60, 60)
            capture = run_case(
                config.micro_scenario,
                "qp",
                max_steps=steps,
                capture=True,
                prediction=config.prediction,
            ).capture
        if capture is not None:
            say("micro-benchmarks: gradients ...")
            gradients = bench_gradients(capture, config.reps)
            say("micro-benchmarks: solver overhead ...")
            overhead = bench_overhead(capture, config.reps)
    for case in cases:
        case.capture = None
    return BenchReport(
        config=config,
        cases=cases,
        gradients=gradients,
        overhead=overhead,
        machine=machine_info(),
        elapsed_s=time.perf_counter() - t0,
    )
