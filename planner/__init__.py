"""ellipsafe's planner: the method of Tsai (2014) as pure numerics (no viser, no app).

The public names are importable from here (``from planner import load_scenario, Simulation``);
each is loaded from its module on first use, so ``import planner`` stays light (NumPy, CVXPY and
OSQP are imported only when a name that needs them is used). ``examples/`` shows them at work.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from planner.agents.estimators import (
        AgentMeasurement,
        AgentPrediction,
        Estimator,
        JointSpaceEstimator,
        TaskSpaceEstimator,
    )
    from planner.agents.prediction_set import MotionBounds
    from planner.agents.world import AgentModel, AgentSnapshot, ellipsoid_matrices, rotation_2d
    from planner.exceptions import EllipsafeError, SpecError
    from planner.model.robot import Robot, load_robot
    from planner.optimization.config import Goal, Planner, PlannerConfig, ReplanResult
    from planner.optimization.decision import DecisionMaker
    from planner.optimization.problem import QPWeights
    from planner.run_log import RunLog, summarize
    from planner.safety.index import SafetyParams, SafetyTerms, evaluate
    from planner.scenario.loader import Scenario, list_scenarios, load_scenario
    from planner.simulation import RunOptions, Simulation

#: public name -> the module that defines it (the same names as ``__all__``)
_WHERE = {
    "AgentMeasurement": "planner.agents.estimators",
    "AgentPrediction": "planner.agents.estimators",
    "Estimator": "planner.agents.estimators",
    "JointSpaceEstimator": "planner.agents.estimators",
    "TaskSpaceEstimator": "planner.agents.estimators",
    "DecisionMaker": "planner.optimization.decision",
    "Goal": "planner.optimization.config",
    "Planner": "planner.optimization.config",
    "PlannerConfig": "planner.optimization.config",
    "ReplanResult": "planner.optimization.config",
    "EllipsafeError": "planner.exceptions",
    "SpecError": "planner.exceptions",
    "MotionBounds": "planner.agents.prediction_set",
    "QPWeights": "planner.optimization.problem",
    "Robot": "planner.model.robot",
    "load_robot": "planner.model.robot",
    "SafetyParams": "planner.safety.index",
    "SafetyTerms": "planner.safety.index",
    "evaluate": "planner.safety.index",
    "Scenario": "planner.scenario.loader",
    "list_scenarios": "planner.scenario.loader",
    "load_scenario": "planner.scenario.loader",
    "RunLog": "planner.run_log",
    "RunOptions": "planner.simulation",
    "Simulation": "planner.simulation",
    "summarize": "planner.run_log",
    "AgentModel": "planner.agents.world",
    "AgentSnapshot": "planner.agents.world",
    "ellipsoid_matrices": "planner.agents.world",
    "rotation_2d": "planner.agents.world",
}

__all__ = [
    "AgentMeasurement",
    "AgentModel",
    "AgentPrediction",
    "AgentSnapshot",
    "DecisionMaker",
    "EllipsafeError",
    "Estimator",
    "Goal",
    "JointSpaceEstimator",
    "MotionBounds",
    "Planner",
    "PlannerConfig",
    "QPWeights",
    "ReplanResult",
    "Robot",
    "RunLog",
    "RunOptions",
    "SafetyParams",
    "SafetyTerms",
    "Scenario",
    "Simulation",
    "SpecError",
    "TaskSpaceEstimator",
    "ellipsoid_matrices",
    "evaluate",
    "list_scenarios",
    "load_robot",
    "load_scenario",
    "rotation_2d",
    "summarize",
]


def __getattr__(name: str) -> Any:
    """Load a public name from its module on first use (PEP 562)."""
    try:
        module = _WHERE[name]
    except KeyError:
        raise AttributeError(f"module 'planner' has no attribute {name!r}") from None
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
