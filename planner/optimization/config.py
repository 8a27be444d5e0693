"""What a decision maker is given and what one replan returns: the goal, the parameters of the
decision-making block (Tables 5.1 and 5.3), the result of a replan and the interface every
decision maker (QP / QPS, NLP) offers."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from planner.agents.estimators import AgentPrediction
from planner.optimization.problem import QPWeights
from planner.safety.index import SafetyParams


@dataclass(frozen=True)
class Goal:
    """Goal of J_p (4.11): position x_g and the unit normal / sliding axes of the goal frame;
    ``q`` the goal configuration the scenario stores (its IK solution), for the joint-space
    attraction that takes over when the task-space error stalls."""

    pos: np.ndarray
    normal: np.ndarray
    sliding: np.ndarray
    q: np.ndarray | None = None


#: k_q = k_p · JOINT_GOAL_LEVER² of the joint-space attraction k_q‖q_(N) − q_goal‖²: a radian
#: of joint error costs as much as this many metres of end-effector error (a typical lever arm)
JOINT_GOAL_LEVER = 0.3


@dataclass(frozen=True)
class PlannerConfig:
    """Parameters of the decision-making block (Tables 5.1 and 5.3).

    Attributes:
        dt: control period Δt.
        N: planning horizon.
        Tc: replan interval in control steps.
        weights: k_p, k_pns, k_u of (4.10a)/(4.11).
        epsilon: trust bound ε of (4.39)–(4.40).
        safety: k_dsi, k_msi, S_a, candidate.
        formulation: ``"qp"``, ``"qps"`` or ``"nlp"``.
        qps_threshold: slack below which a row counts as almost active (0.1, section 4.6).
        backoff: with the scaled rows, the linearised rows are kept this far inside their
            bound (d² ≥ k_dsi/S_a + backoff, p ≤ c_msi − backoff·√(S_a/k_msi)) so that the
            curvature the linearisation ignores rarely carries the true SI above S_a; the
            verification still checks the true SI against S_a itself.
        rows: how each safety inequality is expanded (4.20): ``"thesis"`` linearises
            g_a = k_dsi·DSI and g_b of (4.16)/(4.19) as (4.21)/(4.22) do; ``"scaled"`` linearises
            the same feasible set written as k_dsi/S_a − d² ≤ 0 and p − c_msi(d²) ≤ 0 (the
            form of (6.41)–(6.42)), which is exact in q̇ and avoids the vanishing gradient of
            p|p| at p = 0 (a robot at rest would otherwise see no momentum constraint).
        max_passes: verification passes (solve, check the true SI, re-linearise).
        violation_tol: how far above S_a the true SI of an accepted plan may be.
        lookahead_steps: how far past the horizon (control steps) the last planned position is
            checked against the agents extrapolated at their predicted velocity at step N, as
            if the robot stopped there (soft rows, :meth:`DecisionMaker._lookahead_rows`).
            0: the dissertation's horizon only.
        lookahead_samples: times at which that extrapolation is sampled (evenly, ending at
            N + lookahead_steps).
        deadline_s: real-time budget of one replan (T_c·Δt in the browser demo), or ``None``
            (no limit: deterministic runs). Each solve gets what is left of it (OSQP leaves
            a Clarabel backup its time,
            :data:`planner.optimization.solver_settings.BACKUP_COST_ITERS`); once it is spent no
            further pass starts and the evasive solve is skipped, so a late replan ends with the
            best verified plan or a fallback instead of overrunning.
        hard_steps: a horizon longer than this keeps its safety rows hard on the first
            ``hard_steps`` steps only: later steps are soft
            (:data:`planner.optimization.blocks.TAIL_PENALTY`) and a plan is verified on the hard
            steps (docs/scaling.md). The default, 16, is the longest shipped horizon (0.16 s): N ≤
            16 plans exactly as before.
        jerk_limit: bound on every joint's jerk (rad/s³), |u_(k) − u_(k−1)| ≤ jerk_limit·Δt, in
            the QP, its evasive twin and the brake; None: unbounded (the dissertation's
            problem, which penalises jerk through J_u (4.12) but does not bound it). The
            default, 1500, is the envelope of the dissertation's own trajectories ("within
            −1500 to 1500 rad/s³", section 5.2.1, Figure 5.7). Without it the fallbacks, whose
            violation penalty outweighs J_u, switch between the acceleration limits (12000
            rad/s³ on itri_rrc with the prediction set; docs/prediction_set.md).
    """

    dt: float
    N: int
    Tc: int
    weights: QPWeights
    epsilon: float
    safety: SafetyParams
    formulation: str = "qp"
    qps_threshold: float = 0.1
    max_passes: int = 4
    violation_tol: float = 1e-4
    rows: str = "scaled"
    backoff: float = 0.02
    lookahead_steps: int = 0
    lookahead_samples: int = 4
    deadline_s: float | None = None
    hard_steps: int = 16
    jerk_limit: float | None = 1500.0


@dataclass(frozen=True)
class ReplanResult:
    """What one replan produced and how long it took.

    Attributes:
        z: planned states z_(1..N), (N, 2n).
        u: planned inputs u_(0..N−1), (N, n).
        status: solver status of the last pass, or the fallback taken.
        fallback: ``None``, ``"kept_previous"`` or ``"brake"``.
        n_safety_constraints: safety rows in the (last) QP.
        passes: solves performed.
        time_s, linearize_s, solve_s: wall-clock time of the whole replan, of building the
            linearisation and of the solver calls.
        max_si: largest true SI of the returned plan against the prediction.
        deadline_hit: the replan ran out of its real-time budget (``deadline_s``).
        binding: the safety row of the returned plan nearest to S_a: (``"distance"`` or
            ``"momentum"``, link ellipsoid j, agent ellipsoid i, its value g) — what the robot
            is slowing or turning for; None without agents.
    """

    z: np.ndarray
    u: np.ndarray
    status: str
    fallback: str | None
    n_safety_constraints: int
    passes: int
    time_s: float
    linearize_s: float
    solve_s: float
    max_si: float
    deadline_hit: bool = False
    binding: tuple[str, int, int, float] | None = None


class Planner(Protocol):
    """The decision-making block (section 4.5) as the simulation and the app use it:
    :class:`~planner.optimization.decision.DecisionMaker` (QP / QPS) and
    :class:`~planner.optimization.nlp.NLPDecisionMaker` (NLP).

    Attributes:
        config: the block's parameters (a replan reads them; the app may replace them).
        goal: the goal of J_p (4.11); the simulation sets its ``q`` (the joint-space attraction's
            configuration).
        rebuilds: how often the QP was rebuilt because a QPS selection outgrew it (0 for NLP).
    """

    config: PlannerConfig
    goal: Goal
    rebuilds: int

    def replan(self, z0: np.ndarray, u_prev: np.ndarray, pred: AgentPrediction) -> ReplanResult:
        """One replan.

        Args:
            z0: the current state z_(0) = (q, q̇), (2n,).
            u_prev: the input applied last, u_(−1), (n,).
            pred: the agents predicted over the horizon (section 4.2).

        Returns:
            The verified plan z_(1..N), u_(0..N−1), or a fallback's.
        """
        ...

    def reset(self) -> None:
        """Forget the previous plan: the next replan is the one a new planner would make."""
        ...

    def attract_joint_goal(self, on: bool = True) -> bool:
        """Switch the joint-space attraction k_q‖q_(N) − q_goal‖² on (or off).

        Args:
            on: add the term (True) or remove it (False).

        Returns:
            Whether the objective now is as asked; False when the goal has no configuration or
            the planner has no such term (NLP).
        """
        ...
