"""What a bench run covers: the grid of ``ellipsafe bench`` and the series of ``--scaling``.

Nothing here imports the planner, so the command line can offer these values as its defaults.
"""

from __future__ import annotations

from dataclasses import dataclass

SCENARIOS = ("two_link_hrc", "two_link_rrc", "itri_hrc", "itri_rrc")
FORMULATIONS = ("nlp", "qp", "qps")
MICRO_SCENARIO = "itri_hrc"

# the scaling bench (app/bench/scaling.py)
SCALING_SCENARIO = "itri_hrc"
HORIZONS = (12, 24, 48, 96)
AGENT_COUNTS = (20, 40, 80, 160)
SCALING_FORMULATIONS = ("qp", "qps")
DEFAULT_STEPS = 150
DEFAULT_SEED = 0
MAX_AGENTS = 400  # every ellipsoid adds 2 N_e rows per step: 400 → 67 200 rows at N = 12


@dataclass(frozen=True)
class BenchConfig:
    """What one bench run covers.

    Attributes:
        scenarios, formulations: the grid.
        max_steps: cap on the control steps of a QP/QPS run (``None``: until the goal or the
            scenario's ``max_steps``).
        nlp_replans: NLP runs stop after this many replans (K) ...
        nlp_budget_s: ... or once their replans took this long (at least one replan).
        reps: repetitions of the micro-benchmarks (the numerical gradient and CVXPY's
            ``Problem.solve`` get a tenth, at least 3).
        micro_scenario: scenario whose QP replan feeds the micro-benchmarks (``None``: skip
            them); it is taken from that scenario's QP run (the scenario must be in the grid
            with ``qp``, otherwise a short extra run provides it).
        quick: label only (shown in the report).
        realtime: also run every QP/QPS case with the real-time deadline T_c·Δt per replan
            (``RunOptions(realtime=True)``, rows "QP rt" / "QPS rt").
        prediction: ``RunOptions.prediction`` of every run ("set", "point"; None: the default).
        repeats: runs of every QP/QPS case (without deadline); the table shows the run with
            the median mean replan time and lists every run's mean and p99 (the machine is
            shared: a run can be slowed as a whole, e.g. 1.5× at the same iteration counts).
    """

    scenarios: tuple[str, ...] = SCENARIOS
    formulations: tuple[str, ...] = FORMULATIONS
    max_steps: int | None = None
    nlp_replans: int = 10
    nlp_budget_s: float = 60.0
    reps: int = 200
    micro_scenario: str | None = MICRO_SCENARIO
    quick: bool = False
    realtime: bool = True
    repeats: int = 3
    prediction: str | None = None

    @classmethod
    def quick_mode(cls) -> BenchConfig:
        """About a minute: QP/QPS capped at 45 steps, NLP at 3 replans or 4 s per scenario."""
        return cls(max_steps=45, nlp_replans=3, nlp_budget_s=4.0, reps=30, quick=True, repeats=1)


@dataclass(frozen=True)
class ScalingConfig:
    """What ``--scaling`` runs.

    Attributes:
        scenario: the base scenario.
        horizons: N of the horizon series (empty: skip it).
        agent_counts: ellipsoids of the agent series (empty: skip it).
        formulations: ``"qp"`` and/or ``"qps"``.
        steps: control steps per run (the run stops earlier at the goal).
        seed: seed of the spheres.
        memory: also measure the build's peak heap (a second, traced build).
    """

    scenario: str = SCALING_SCENARIO
    horizons: tuple[int, ...] = HORIZONS
    agent_counts: tuple[int, ...] = AGENT_COUNTS
    formulations: tuple[str, ...] = SCALING_FORMULATIONS
    steps: int = DEFAULT_STEPS
    seed: int = DEFAULT_SEED
    memory: bool = True
