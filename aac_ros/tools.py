"""Offline tools of the ``aac-ros`` command that need no ROS graph: ``aac-ros plan``.

``aac-ros plan GOAL.yaml --out policy.npz`` solves one AAC problem and writes the policy.
The goal file is a goal in the format of :func:`aac_ros.core.goal.parse_goals` plus optional
planning settings at the top level (defaults in brackets)::

    dt: 0.001                 # step, s                                  [0.001]
    window: 0.3               # task window after each target time, s    [0.3]
    weights: {p_angle: 2.0e5, p_integral: 500, p_velocity: 500, q: 1.0}   [the paper's]
    noise_c: 10.0             # additive acceleration noise per joint    [0]
    discount: null            # λ, s (null = none)                        [null]
    urdf: path/to/robot.urdf  # model                                    [config/human_arm.urdf]
    start: [0, 0, ...]        # start joint angles, rad, model order      [zeros, clipped to limits]
    points:                   # the goal: target pairs
      - {time: 0.8, positions: [...]}

Output ``.npz``: ``dt``, ``w1`` (T×n), ``w2`` (T×n×3n), ``x_mean`` ((T+1)×3n, state order
[θ, θ̄, θ̇]), ``joint_names``, plus ``times``, ``targets``, ``gate`` and ``value`` (expected
cost-to-go from the start state).
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from aac_ros.errors import UserError

SETTINGS = {"dt", "window", "weights", "noise_c", "discount", "urdf", "start"}


def _load_yaml(path: Path) -> Any:
    import yaml

    try:
        return yaml.safe_load(path.read_text())
    except OSError as exc:
        raise UserError(f"{path}: cannot read ({exc.strerror or exc})") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" at line {mark.line + 1}" if mark else ""
        raise UserError(f"{path}: invalid YAML{at}") from None


def _number(data: dict, key: str, default, source: Path, positive: bool = False):
    value = data.get(key, default)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) \
            or (positive and value <= 0):
        raise UserError(f"{source}: '{key}' must be a {'positive ' if positive else ''}number, "
                        f"got {value!r}")
    return float(value)


def plan_main(argv: Sequence[str] | None = None) -> int:
    """``aac-ros plan GOAL.yaml --out policy.npz``."""
    from aac_ros.core.aac_problem import ReachWeights
    from aac_ros.core.goal import parse_goals, validate_goal
    from aac_ros.core.model import ArmModel
    from aac_ros.core.planning import plan_goal

    ap = argparse.ArgumentParser(prog="aac-ros plan", description="Solve one AAC goal offline.")
    ap.add_argument("goal", type=Path, help="goal YAML (format: aac-ros plan --help / README)")
    ap.add_argument("--out", type=Path, default=Path("policy.npz"), help="output .npz [policy.npz]")
    args = ap.parse_args(argv)
    data = _load_yaml(args.goal)
    if not isinstance(data, dict):
        raise UserError(f"{args.goal}: expected a mapping with 'points' (and optional settings)")
    settings = {k: data.pop(k) for k in list(data) if k in SETTINGS}
    dt = _number(settings, "dt", 1e-3, args.goal, positive=True)
    window = _number(settings, "window", 0.3, args.goal)
    noise_c = _number(settings, "noise_c", 0.0, args.goal)
    discount = _number(settings, "discount", None, args.goal, positive=True)
    wdata = settings.get("weights") or {}
    if not isinstance(wdata, dict) or set(wdata) - {"p_angle", "p_integral", "p_velocity", "q"}:
        raise UserError(f"{args.goal}: 'weights' takes p_angle, p_integral, p_velocity, q")
    try:
        weights = ReachWeights(**{k: float(v) for k, v in wdata.items()})
        weights.validate()
    except (TypeError, ValueError) as exc:
        raise UserError(f"{args.goal}: weights: {exc}") from None
    model = ArmModel.from_urdf(settings["urdf"]) if "urdf" in settings else ArmModel.default()
    specs = parse_goals(data, str(args.goal))
    if len(specs) != 1:
        raise UserError(f"{args.goal}: 'aac-ros plan' takes one goal, found {len(specs)}")
    start = settings.get("start")
    q0 = (np.clip(np.zeros(model.n), model.position_lower, model.position_upper) if start is None
          else np.asarray(start, dtype=float))
    if q0.shape != (model.n,) or not np.all(np.isfinite(q0)):
        raise UserError(f"{args.goal}: 'start' must list {model.n} finite joint angles")
    names, positions, times = specs[0].complete(model.joint_names, dict(zip(model.joint_names, q0)))
    try:
        goal = validate_goal(names, positions, times, model_joint_names=model.joint_names,
                             lower=model.position_lower, upper=model.position_upper, now=0.0,
                             max_horizon=float("inf"), window=window, goal_id=specs[0].goal_id)
        plan = plan_goal(goal.targets, goal.times, goal.final_target, dt=dt, window=window,
                         weights=weights, noise_c=noise_c, discount=discount)
    except ValueError as exc:
        raise UserError(f"{args.goal}: {exc}") from None
    problem, solution = plan.problem, plan.solution
    x0 = np.concatenate([q0, np.zeros(model.n), np.zeros(model.n)])
    x_mean = solution.expected_trajectory(x0)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez(args.out, dt=dt, w1=solution.w1, w2=solution.w2, x_mean=x_mean,
             joint_names=np.array(model.joint_names), times=goal.times, targets=goal.targets,
             gate=problem.gate, value=solution.value(x0))
    err = np.abs(x_mean[-1, :model.n] - goal.final_target).max()
    print(f"aac-ros plan: {problem.steps} steps of {dt * 1e3:g} ms, {model.n} joints -> {args.out} "
          f"(expected final error {err * 1e3:.3f} mrad)")
    return 0
