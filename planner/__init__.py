"""ellipsafe's planner: the method of Tsai (2014) as pure numerics (no viser, no app).

The public names are importable from here (``from planner import load_scenario, Simulation``);
each is loaded from its module on first use, so ``import planner`` stays light (NumPy, CVXPY and
OSQP are imported only when a name that needs them is used). ``examples/`` shows them at work.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from planner.agents import AgentPrediction, JointSpaceEstimator, TaskSpaceEstimator
    from planner.decision import DecisionMaker, Goal, PlannerConfig, ReplanResult
    from planner.exceptions import EllipsafeError, SpecError
    from planner.prediction_set import MotionBounds
    from planner.qp import QPWeights
    from planner.robot import Robot, load_robot
    from planner.safety import SafetyParams, SafetyTerms, evaluate
    from planner.scenario import Scenario, list_scenarios, load_scenario
    from planner.simulation import RunLog, RunOptions, Simulation, summarize
    from planner.world import AgentModel, AgentSnapshot, ellipsoid_matrices, rotation_2d

#: public name -> the module that defines it (the same names as ``__all__``)
_WHERE = {
    "AgentPrediction": "planner.agents",
    "JointSpaceEstimator": "planner.agents",
    "TaskSpaceEstimator": "planner.agents",
    "DecisionMaker": "planner.decision",
    "Goal": "planner.decision",
    "PlannerConfig": "planner.decision",
    "ReplanResult": "planner.decision",
    "EllipsafeError": "planner.exceptions",
    "SpecError": "planner.exceptions",
    "MotionBounds": "planner.prediction_set",
    "QPWeights": "planner.qp",
    "Robot": "planner.robot",
    "load_robot": "planner.robot",
    "SafetyParams": "planner.safety",
    "SafetyTerms": "planner.safety",
    "evaluate": "planner.safety",
    "Scenario": "planner.scenario",
    "list_scenarios": "planner.scenario",
    "load_scenario": "planner.scenario",
    "RunLog": "planner.simulation",
    "RunOptions": "planner.simulation",
    "Simulation": "planner.simulation",
    "summarize": "planner.simulation",
    "AgentModel": "planner.world",
    "AgentSnapshot": "planner.world",
    "ellipsoid_matrices": "planner.world",
    "rotation_2d": "planner.world",
}

__all__ = [
    "AgentModel",
    "AgentPrediction",
    "AgentSnapshot",
    "DecisionMaker",
    "EllipsafeError",
    "Goal",
    "JointSpaceEstimator",
    "MotionBounds",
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
