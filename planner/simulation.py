"""The receding-horizon loop (section 4.5) and its log: world → sensor → estimation → decision
→ controller, one control step at a time.

The same :class:`Simulation` drives the headless run, the benchmark, the sweeps and the browser.
Every T_c steps the sensor reads the world (ground truth plus optional noise), the estimator
predicts the agents over the horizon and the decision-making block replans; in between, the
controller tracks the plan ideally (z_(k+1) = A_d z_(k) + B_d u_(k), (4.8)). The estimator of
exact sensing comes from :mod:`planner.estimation`, the response to a stall from
:mod:`planner.stall_response`.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from planner.agents.bounds_check import BoundsMonitor
from planner.agents.estimators import AgentMeasurement, AgentPrediction, Estimator
from planner.agents.set_margin import inside_set
from planner.agents.world import as_master
from planner.estimation import axes_of, exact_sensing_estimator, prime_set_estimator
from planner.model.robot import Robot
from planner.optimization.config import Goal, Planner, PlannerConfig, ReplanResult
from planner.optimization.decision import DecisionMaker
from planner.optimization.fallback import brake_inputs
from planner.optimization.nlp import NLPDecisionMaker
from planner.optimization.problem import QPWeights
from planner.optimization.verification import rollout
from planner.run_log import GOAL_TOL, REST_TOL, RunLog, StepRecord
from planner.safety.index import SafetyParams, evaluate
from planner.scenario.loader import Scenario
from planner.stall_response import StallResponse

PREDICTIONS = ("set", "point")
#: The agent prediction of a run that names none (RunOptions, the CLI, the browser), wherever
#: the sensing can take a set (:meth:`Simulation.default_prediction`; docs/prediction_set.md).
DEFAULT_PREDICTION = "set"


@dataclass(frozen=True)
class RunOptions:
    """Choices a user makes for one run (the rest comes from the scenario file)."""

    formulation: str = "qps"
    candidate: int | None = None  # None: the scenario's
    S_a: float | None = None
    k_msi: float | None = None
    stop_at_goal: bool = True
    # Agent prediction (planner.agents.estimators.extrapolate): "cv" is the dissertation's constant
    # velocity (4.1)/(4.4); "cv2" constant velocity from a lag-free difference; "ca" constant
    # acceleration from the last three measurements (the default with exact sensing).
    estimator: str = "ca"
    # Real time: every replan ends within T_c·Δt
    # (planner.optimization.config.PlannerConfig.deadline_s), as a real controller must; the
    # browser demo does not impose it (docs/cli.md). Off for deterministic headless runs.
    realtime: bool = False
    # Control steps past the horizon the soft look-ahead rows check (None: the scenario's
    # params.lookahead_steps; 0: the dissertation's horizon only).
    lookahead: int | None = None
    # Agent prediction the plans are verified against: "set" (planner.agents.prediction_set: every
    # motion within the scenario's declared agent bounds) or "point" (one predicted motion,
    # the dissertation's section 4.2). None: DEFAULT_PREDICTION where the sensing can take a
    # set, else point (Simulation.default_prediction); the simulation's options hold the choice.
    prediction: str | None = None


def planner_config(scenario: Scenario, options: RunOptions) -> PlannerConfig:
    """PlannerConfig from the scenario's parameters and the user's options."""
    p = scenario.params
    safety = SafetyParams(
        k_dsi=p["k_dsi"],
        k_msi=options.k_msi if options.k_msi is not None else p["k_msi"],
        S_a=options.S_a if options.S_a is not None else p["S_a"],
        candidate=options.candidate or scenario.candidate,
    )
    return PlannerConfig(
        dt=scenario.dt,
        N=scenario.N,
        Tc=scenario.Tc,
        weights=QPWeights(k_p=p["k_p"], k_pns=p["k_pns"], k_u=p["k_u"], k_v=p.get("k_v", 0.0)),
        epsilon=p["epsilon"],
        safety=safety,
        formulation=options.formulation,
        deadline_s=scenario.Tc * scenario.dt if options.realtime else None,
        lookahead_steps=int(
            p["lookahead_steps"] if options.lookahead is None else options.lookahead
        ),
        # the dissertation's problem (no jerk bound) with one predicted motion; the limit with
        # the set, whose fallbacks need it (docs/prediction_set.md, "The jerk limit")
        jerk_limit=p.get(
            "jerk_limit", PlannerConfig.jerk_limit if options.prediction == "set" else None
        ),
    )


def make_decision_maker(scenario: Scenario, config: PlannerConfig) -> Planner:
    """The decision-making block for the chosen formulation (QP / QPS or NLP)."""
    goal = Goal(scenario.goal_pos, scenario.goal_normal, scenario.goal_sliding, scenario.q_goal)
    if config.formulation == "nlp":
        return NLPDecisionMaker(scenario.robot, config, goal, scenario.agents.n_agents)
    return DecisionMaker(scenario.robot, config, goal, scenario.agents.n_agents)


def emergency_plan(
    z0: np.ndarray, robot: Robot, config: PlannerConfig, exc: Exception
) -> ReplanResult:
    """The plan of a replan that raised ``exc``: brake from the state z0 (the loop never dies)."""
    n = robot.n
    u = brake_inputs(z0[n:], robot.acc_limit, config.dt, config.N)
    z = rollout(z0, u, config.dt)
    return ReplanResult(
        z=z,
        u=u,
        status=f"error: {type(exc).__name__}: {exc}",
        fallback="brake",
        n_safety_constraints=0,
        passes=0,
        time_s=0.0,
        linearize_s=0.0,
        solve_s=0.0,
        max_si=float("nan"),
    )


def replan_entry(step: int, result: ReplanResult, predict_s: float = 0.0) -> dict[str, Any]:
    """The entry of ``RunLog.replans`` of the replan at control step ``step``; ``predict_s`` is
    the time of the measurement and prediction before it (not in ``result.time_s``)."""
    return {
        "step": step,
        "time_s": result.time_s,
        "predict_s": predict_s,
        "linearize_s": result.linearize_s,
        "solve_s": result.solve_s,
        "n_safety_constraints": result.n_safety_constraints,
        "status": result.status,
        "fallback": result.fallback,
        "passes": result.passes,
        "deadline_hit": result.deadline_hit,
        "binding": None if result.binding is None else list(result.binding),
    }


class Simulation(StallResponse):
    """One robot, one scenario, one receding-horizon run.

    Args:
        scenario: the loaded scenario.
        options: formulation, candidate and overrides.
        sensor: optional hook ``(step, snapshot) -> measured centres`` (noise); default: exact.
    """

    def __init__(
        self,
        scenario: Scenario,
        options: RunOptions | None = None,
        *,
        sensor: Callable[[int, Any], np.ndarray] | None = None,
    ) -> None:
        self.scenario = scenario
        self.options = self._resolved(options or RunOptions())
        self.sensor = sensor
        self.robot = scenario.robot
        self.config = planner_config(scenario, self.options)
        self.decision: Planner = make_decision_maker(scenario, self.config)
        self.reset()

    # -- state --------------------------------------------------------------------------------

    def reset(self) -> None:
        """Back to the scenario's start, at rest, with no plan."""
        n = self.robot.n
        self.step_index = 0
        self.z = np.concatenate([self.scenario.q_start, np.zeros(n)])
        self.u_prev = np.zeros(n)
        self.plan: ReplanResult | None = None
        self.plan_offset = 0
        self.log = RunLog()
        self.prediction: AgentPrediction | None = None
        self.measured: np.ndarray | None = None
        self.estimator: Estimator = self._make_estimator()
        self.decision.reset()  # and a stall's own goal configuration back to the stored one
        self.decision.goal = dataclasses.replace(self.decision.goal, q=self.scenario.q_goal)
        self.monitor = BoundsMonitor(self.scenario)
        prime_set_estimator(self.estimator, self.scenario, self.config.N)

    def default_prediction(self) -> str:
        """The prediction of options that name none: :data:`DEFAULT_PREDICTION` (exact sensing
        can always take a set; noise modes decide in :class:`planner.noise.NoisySimulation`)."""
        return DEFAULT_PREDICTION

    def _resolved(self, options: RunOptions) -> RunOptions:
        if options.prediction is None:
            return dataclasses.replace(options, prediction=self.default_prediction())
        return options

    def _make_estimator(self) -> Estimator:
        """The estimation block of this simulation (exact sensing here; noise in subclasses)."""
        return self.exact_estimator()

    def exact_estimator(self) -> Estimator:
        """The estimation block for exact sensing: the predictor ``options.estimator`` of the
        agent centres (4.1)–(4.3) or of the master's joints (4.4)–(4.5)."""
        if self.options.prediction not in PREDICTIONS:
            raise ValueError(
                f"prediction must be one of {PREDICTIONS}, got {self.options.prediction!r}"
            )
        return exact_sensing_estimator(self.scenario, self.prediction_kind, self.options.estimator)

    def set_options(self, options: RunOptions) -> None:
        """Switch formulation / candidate / S_a / k_msi / prediction; takes effect at the next
        replan. A new prediction rebuilds the estimator (its history is lost; a set estimator
        measures once more, one sensor period back); an impossible combination (a set with a
        point-only noise mode) raises ValueError and changes nothing. A prediction of None is
        :meth:`default_prediction`."""
        options = self._resolved(options)
        if options == self.options:
            return
        old = self.options
        self.options = options
        estimator = None
        if options.prediction != old.prediction:
            try:
                estimator = self._make_estimator()
            except ValueError:
                self.options = old
                raise
        self.config = planner_config(self.scenario, options)
        self.decision = make_decision_maker(self.scenario, self.config)
        if estimator is not None:
            self.estimator = estimator
            if self.step_index == 0:  # later the past is not asked for: the first replan
                # covers every velocity within the bounds
                prime_set_estimator(self.estimator, self.scenario, self.config.N)
        if self.log.stall.joint_goal_step is not None:
            self.decision.attract_joint_goal(True)  # the attraction this run switched on stays on

    @property
    def prediction_kind(self) -> str:
        """What the plans are verified against: "set" or "point" (the options' prediction,
        which :meth:`__init__` and :meth:`set_options` resolve)."""
        assert self.options.prediction is not None
        return self.options.prediction

    @property
    def t(self) -> float:
        return self.step_index * self.scenario.dt

    # -- blocks -------------------------------------------------------------------------------

    def _measure_and_predict(self, snapshot: Any) -> AgentPrediction:
        """Sensor + estimation blocks (4.1)–(4.5)."""
        agents, N = self.scenario.agents, self.config.N
        take_placement = getattr(agents, "take_placement", None)  # drags (InteractiveAgents)
        if take_placement is not None and take_placement():
            # agents placed while no time passed: the old measurements would read the jump as a
            # velocity (a set then misses the agent); start afresh: a set estimator takes every
            # velocity up to v_max until its second measurement
            self.estimator.reset()
        if agents.kind == "robot":
            q_m = as_master(agents).joint_position(self.step_index)
            if self.sensor is not None:
                q_m = self.sensor(self.step_index, q_m)
            self.measured = None
            return self.estimator.predict(AgentMeasurement(q=q_m), N)
        centers = snapshot.centers
        if self.sensor is not None:
            centers = self.sensor(self.step_index, snapshot)
        self.measured = centers
        rotations = None
        if self.estimator.wants_rotations:  # a tracker's bone frames too
            rotations = axes_of(snapshot, agents, self.step_index)
        return self.estimator.predict(AgentMeasurement(centers, snapshot.matrices, rotations), N)

    def _replan(self, snapshot: Any) -> None:
        t0 = time.perf_counter()
        self.prediction = self._measure_and_predict(snapshot)
        predict_s = time.perf_counter() - t0
        try:
            result = self.decision.replan(self.z, self.u_prev, self.prediction)
        except Exception as exc:  # the loop never dies: brake and record why
            result = emergency_plan(self.z, self.robot, self.config, exc)
        self.plan, self.plan_offset = result, 0
        self.log.replans.append(replan_entry(self.step_index, result, predict_s))

    def true_safety(self, z: np.ndarray, snapshot: Any) -> tuple[float, float, float]:
        """SI with its k_dsi·DSI and k_msi·MSI terms of the worst pair, on ground truth."""
        n = self.robot.n
        state = self.robot.link_state(z[:n], z[n:])
        terms = evaluate(
            self.robot,
            state,
            snapshot.centers,
            snapshot.matrices,
            snapshot.velocities,
            self.config.safety,
        )
        return float(terms.si), float(terms.dsi_term), float(terms.msi_term)

    # -- the loop -----------------------------------------------------------------------------

    def step(self) -> StepRecord:
        """Advance one control step Δt (replanning first when a measurement arrives)."""
        snapshot = self.scenario.agents.snapshot(self.step_index)
        governing, inside = self._governing(snapshot)
        within = self.monitor.observe(self.step_index, snapshot)
        if self.plan is None or self.step_index % self.config.Tc == 0:
            self._replan(snapshot)
        assert self.plan is not None
        n = self.robot.n
        if self.plan_offset < len(self.plan.u):
            u = self.plan.u[self.plan_offset]
        else:  # ran past the plan (never with T_c ≤ N): brake
            u = np.clip(-self.z[n:] / self.config.dt, -self.robot.acc_limit, self.robot.acc_limit)
        self.plan_offset += 1
        si, dsi_t, msi_t = self.true_safety(self.z, snapshot)
        ee = self.robot.end_effector(self.z[:n]).pos
        rec = StepRecord(
            t=self.t,
            q=self.z[:n].copy(),
            qd=self.z[n:].copy(),
            qdd=u.copy(),
            ee=ee.copy(),
            si=si,
            dsi_term=dsi_t,
            msi_term=msi_t,
            centers=snapshot.centers.copy(),
            matrices=snapshot.matrices.copy(),
            velocities=snapshot.velocities.copy(),
            measured_centers=None if self.measured is None else np.array(self.measured),
            governing_replan=governing,
            inside_set=inside,
            within_bounds=within,
        )
        self.log.steps.append(rec)
        if self.log.steps_to_goal is None and self.at_goal(self.z):
            self.log.steps_to_goal = self.step_index
        if self.log.steps_to_goal is None:
            qdist = float(np.linalg.norm(self.z[:n] - self.scenario.q_goal))
            self._watch_stall(float(np.linalg.norm(ee - self.scenario.goal_pos)), qdist, si)
        self.z = rollout(self.z, u[None], self.config.dt)[0]
        self.u_prev = u
        self.step_index += 1
        return rec

    def _governing(self, snapshot: Any) -> tuple[int | None, bool | None]:
        """The replan whose plan brought the robot here, and whether the agents are inside the
        set that plan assumed (None without a set)."""
        if self.plan is None or not self.log.replans:
            return None, None
        index = len(self.log.replans) - 1
        pred = self.prediction  # the prediction the governing plan was made against
        if pred is None or pred.set is None or not 1 <= self.plan_offset <= len(pred.centers):
            return index, None
        rotations = axes_of(snapshot, self.scenario.agents, self.step_index)
        ok = inside_set(
            pred,
            self.plan_offset,
            snapshot.centers,
            snapshot.matrices,
            snapshot.velocities,
            rotations,
        )
        return index, bool(np.all(ok))

    def at_goal(self, z: np.ndarray) -> bool:
        n = self.robot.n
        pos = self.robot.end_effector(z[:n]).pos
        return bool(
            np.linalg.norm(pos - self.scenario.goal_pos) <= GOAL_TOL
            and np.max(np.abs(z[n:])) <= REST_TOL
        )

    def run(
        self, max_steps: int | None = None, progress: Callable[[int], None] | None = None
    ) -> RunLog:
        """Run until the goal is reached (if ``stop_at_goal``) or for ``max_steps`` steps."""
        total = max_steps or self.scenario.max_steps
        for _ in range(total):
            self.step()
            if progress is not None:
                progress(self.step_index)
            if self.options.stop_at_goal and self.log.steps_to_goal is not None:
                break
        return self.log
