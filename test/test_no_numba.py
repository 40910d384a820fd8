"""The numpy fallback: the planner side without numba gives the numba path's policies.

numba is a declared dependency and the speed path (:mod:`aac_ros.core.sweep_kernels`), but the
numpy path is product-critical: the planner plans with it while its kernels compile, and
everything must keep working when numba does not import. A child process blocks ``numba`` (a
meta-path finder that refuses it and its submodules, installed before ``aac_ros`` is
imported) and runs, on a separable (reach) problem and on a coupled one (full ``p``):
``solve``, ``expected_trajectory``, ``retarget``, ``replan``, ``warm_up`` (0 s: nothing to
compile), ``BackgroundWarmUp`` (finishes, no error), the controller's ``PolicyTracker`` ticks
and :func:`~aac_ros.core.planning.plan_goal` (the planner's goal → policy). This process
computes the same with numba; the gains, feed-forward and trajectories agree to 1e-9
(relative to their size).
"""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from aac_ros.core import riccati
from aac_ros.core.aac_problem import AACProblem, reach_problem
from aac_ros.core.hold import hold_gains
from aac_ros.core.planning import plan_goal
from aac_ros.core.policy import Policy, PolicyTracker
from aac_ros.core.sweep_kernels import HAVE_NUMBA

REPO = Path(__file__).resolve().parents[1]
TARGETS = np.array([[0.3, -0.2, 0.5], [-0.4, 0.1, 0.2]])
TIMES = [0.3, 0.6]
NEW_TARGETS = TARGETS + 0.05
REPLAN_STEP = 137
TICKS = (0, 50, 333, 700, 899)

#: Everything the child computes, as a function of the ``riccati`` API (run in both processes).
CASES = textwrap.dedent('''
    import numpy as np

    def cases(riccati, AACProblem, reach_problem, hold_gains, Policy, PolicyTracker, plan_goal):
        targets = np.array(TARGETS)
        out = {}
        sep = reach_problem(targets, TIMES, dt=1e-3, window=0.1, noise_c=2.0)
        new = reach_problem(targets + 0.05, TIMES, dt=1e-3, window=0.1, noise_c=2.0)
        pr = sep.to_coupled()
        rng = np.random.default_rng(3)
        X = rng.standard_normal((9, 9))
        p = pr.p.copy()
        p[p.any(axis=(1, 2))] = X @ X.T / 9 + np.eye(9)
        full = AACProblem(pr.dt, p, pr.q, pr.y, pr.omega, pr.k, pr.gate)
        newfull = AACProblem(pr.dt, p, pr.q, new.to_coupled().y, pr.omega, new.to_coupled().k,
                             pr.gate)
        x0 = np.concatenate([[0.1, -0.1, 0.2], np.zeros(3), [0.0, 0.3, -0.2]])
        for name, problem, other in (("separable", sep, new), ("to_coupled", pr, None),
                                     ("coupled", full, newfull)):
            sol = riccati.solve(problem)
            out[name + ".w1"], out[name + ".w2"] = sol.w1, sol.w2
            out[name + ".value"] = np.array([sol.value(x0)])
            out[name + ".traj"] = sol.expected_trajectory(x0)
            re = riccati.retarget(sol, other if other is not None else problem)
            out[name + ".retarget.w1"] = re.w1
            out[name + ".retarget.traj"] = re.expected_trajectory(x0)
            tail = riccati.replan(sol, REPLAN_STEP)
            out[name + ".replan.w1"], out[name + ".replan.w2"] = tail.w1, tail.w2
            out[name + ".replan.P"] = tail.P
            out[name + ".replan.traj"] = tail.expected_trajectory(x0)
        sol = riccati.solve(sep)
        pol = Policy.from_solution(sol, sep.y[:, :, 0], targets[-1], 1, 0)
        tracker = PolicyTracker(3, hold_gains(1e-3), dt=1e-3)
        tracker.set_policy(pol)
        u = []
        for k in TICKS:
            q = 0.01 * k * np.array([1.0, -0.5, 0.3])
            u.append(np.array(tracker.acceleration(k * 1_000_000, q, -q)))
        out["tracker.u"] = np.array(u)
        plan = plan_goal(targets, TIMES, targets[-1], dt=1e-3, window=0.1, noise_c=2.0,
                         plan_id=3, start_ns=5)        # what the planner node runs per goal
        out["plan_goal.w1"], out["plan_goal.w2"] = plan.policy.w1, plan.policy.w2
        return out
''').replace("TARGETS", repr(TARGETS.tolist())).replace("TIMES", repr(TIMES)).replace(
    "REPLAN_STEP", str(REPLAN_STEP)).replace("TICKS", repr(TICKS))

CHILD = '''
import importlib.abc
import sys


class BlockNumba(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name == "numba" or name.startswith("numba."):
            raise ImportError(f"{name} is blocked by test_no_numba")
        return None


sys.meta_path.insert(0, BlockNumba())

import numpy as np

from aac_ros.core import riccati, sweep_kernels
from aac_ros.core.aac_problem import AACProblem, reach_problem
from aac_ros.core.hold import hold_gains
from aac_ros.core.planning import plan_goal
from aac_ros.core.policy import Policy, PolicyTracker

assert not sweep_kernels.HAVE_NUMBA and "numba" not in sys.modules
assert sweep_kernels.warm_up() == 0.0
bg = sweep_kernels.BackgroundWarmUp()
assert bg.wait(60) and bg.done and bg.error is None, bg.error
bg = sweep_kernels.BackgroundWarmUp(("separable",))   # what the planner starts
assert bg.wait(60) and bg.error is None, bg.error
problem = reach_problem(np.zeros((1, 2)), [0.01], dt=1e-3, window=0.005)
try:
    sweep_kernels.sweep_coupled(sweep_kernels.coupled_source(problem.to_coupled()))
except RuntimeError as exc:
    assert "numba" in str(exc)
else:
    raise AssertionError("the coupled kernel ran without numba")
CASES
out = cases(riccati, AACProblem, reach_problem, hold_gains, Policy, PolicyTracker, plan_goal)
assert "numba" not in sys.modules
np.savez(sys.argv[1], **out)
'''.replace("CASES", CASES)


@pytest.mark.skipif(not HAVE_NUMBA, reason="compares with the numba path")
def test_planner_side_without_numba_equals_numba_path(tmp_path):
    path = tmp_path / "no_numba.npz"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(REPO)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
    r = subprocess.run([sys.executable, "-c", CHILD, str(path)], cwd=REPO, env=env,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    child = dict(np.load(path))

    ns: dict = {}
    exec(CASES, ns)
    parent = ns["cases"](riccati, AACProblem, reach_problem, hold_gains, Policy, PolicyTracker,
                         plan_goal)
    assert sorted(child) == sorted(parent)
    for key, ref in parent.items():
        got = child[key]
        assert got.shape == ref.shape, key
        scale = max(1.0, float(np.abs(ref).max()))
        assert np.abs(got - ref).max() <= 1e-9 * scale, (key, np.abs(got - ref).max(), scale)
