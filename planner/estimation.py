"""The estimation block of a run with exact sensing (section 4.2): the estimator a scenario and a
prediction call for, a set estimator's first measurement before the start, and the agents' axes a
measurement carries.

:class:`~planner.simulation.Simulation` builds its estimator here; the noise modes of chapter 6
build theirs in :mod:`planner.agents.noise`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from planner.agents.estimators import (
    AgentMeasurement,
    Estimator,
    JointSpaceEstimator,
    TaskSpaceEstimator,
)
from planner.agents.set_estimators import JointSpaceSetEstimator, TaskSpaceSetEstimator
from planner.agents.world import as_master
from planner.scenario.loader import Scenario


def axes_of(snapshot: Any, agents: Any, step: int) -> np.ndarray | None:
    """The agents' axes at ``step``: the snapshot's, else the model's, else None."""
    if getattr(snapshot, "rotations", None) is not None:
        return snapshot.rotations
    try:
        return agents.rotations(step)
    except AttributeError:  # a model without axes: the containment uses eigenvectors
        return None


def exact_sensing_estimator(scenario: Scenario, prediction: str, mode: str) -> Estimator:
    """The estimation block for exact sensing: the predictor ``mode`` (``RunOptions.estimator``)
    of the agent centres (4.1)–(4.3) or of the master's joints (4.4)–(4.5), of one motion
    (``prediction`` "point") or of every motion within the scenario's agent bounds ("set")."""
    agents, sc = scenario.agents, scenario
    if agents.kind == "robot":
        master = as_master(agents)

        def through_fk(
            q_m: np.ndarray, qd_m: np.ndarray
        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            centers, matrices = master.ellipsoids_from_joints(q_m)
            return centers, matrices, master.ellipsoid_velocities(q_m, qd_m)

        if prediction == "set":
            return JointSpaceSetEstimator(
                sc.dt, sc.Tc, sc.agent_bounds, master.robot, through_fk, master.base_rot
            )
        return JointSpaceEstimator(sc.dt, sc.Tc, through_fk, mode=mode)
    if prediction == "set":
        return TaskSpaceSetEstimator(sc.dt, sc.Tc, sc.agent_bounds)
    return TaskSpaceEstimator(sc.dt, sc.Tc, mode)


def prime_set_estimator(estimator: Estimator, scenario: Scenario, N: int) -> None:
    """A set estimator first measures the agents one sensor period before the start (the
    sensor runs before the robot moves): without a velocity the set is every velocity up to
    v_max and the first replan could only brake. Other estimators are left alone."""
    est, agents, Tc = estimator, scenario.agents, scenario.Tc
    if isinstance(est, TaskSpaceSetEstimator):
        snap = agents.snapshot(-Tc)
        est.predict(AgentMeasurement(snap.centers, snap.matrices, agents.rotations(-Tc)), N)
    elif isinstance(est, JointSpaceSetEstimator):
        est.predict(AgentMeasurement(q=as_master(agents).joint_position(-Tc)), N)
