"""From a validated goal to a solved policy: the one path of the planner node, ``aac-ros plan``
and the study.

A goal (target angles ξ_i reached at times t_i, :func:`aac_ros.core.goal.validate_goal`) with
the planner's settings (step ``dt``, task ``window``,
:class:`~aac_ros.core.aac_problem.ReachWeights`, noise, discount) is the paper's reach problem
(:func:`~aac_ros.core.aac_problem.reach_problem`);
:func:`~aac_ros.core.riccati.solve` gives its affine policy and the controller runs it as a
:class:`~aac_ros.core.policy.Policy` (gains, feed-forward, the targets ξ_k in force per step
and the gate σ_k). :func:`plan_goal` does the three steps; its callers differ only in where
the goal comes from and what they do with the plan.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from aac_ros.core.aac_problem import ReachWeights, SeparableAACProblem, reach_problem
from aac_ros.core.policy import Policy
from aac_ros.core.riccati import solve
from aac_ros.core.solution import AACSolution


@dataclass(frozen=True)
class GoalPlan:
    """A solved goal: the reach problem, its solution and the controller's policy of it."""

    problem: SeparableAACProblem
    solution: AACSolution
    policy: Policy


def plan_goal(targets: np.ndarray, times: np.ndarray, final_target: np.ndarray, *, dt: float,
              window: float, weights: ReachWeights = ReachWeights(),
              noise_c: float | np.ndarray = 0.0, discount: Optional[float] = None,
              fast: bool = True, plan_id: int = 1, start_ns: int = 0) -> GoalPlan:
    """Solve a validated goal and wrap it as a :class:`~aac_ros.core.policy.Policy`.

    Parameters
    ----------
    targets : (P, n) array
        Target joint angles ξ_i (rad).
    times : (P,) array
        Times t_i (s, from the plan's start) at which ξ_i must be reached.
    final_target : (n,) array
        The posture the controller holds after the plan.
    dt, window : float
        Step and task-window length (s).
    weights, noise_c, discount
        As :func:`~aac_ros.core.aac_problem.reach_problem`.
    fast : bool
        :func:`~aac_ros.core.riccati.solve`'s ``fast`` (False: the numpy sweep, nothing compiles).
    plan_id, start_ns : int
        The policy's id and start (ROS time, ns).

    Returns
    -------
    GoalPlan
        ``problem``, ``solution`` and ``policy`` (whose ξ_k are ``problem.y[:, :, 0]``).

    Raises
    ------
    ValueError
        Invalid weights, targets, times, window or a horizon that is not a whole number of steps.
    """
    problem = reach_problem(targets, times, dt=dt, window=window, weights=weights,
                            noise_c=noise_c, discount=discount)
    solution = solve(problem, fast=fast)
    policy = Policy.from_solution(solution, problem.y[:, :, 0], final_target, plan_id, start_ns)
    return GoalPlan(problem, solution, policy)
