"""``aac-ros plan`` (offline solve) and ``aac-ros bench plan`` (JSON schema), as a user runs
them."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from aac_ros.core.aac_problem import reach_problem
from aac_ros.core.dense import solve_dense

GOAL = """\
dt: 0.001
window: 0.3
noise_c: 10.0
weights: {p_angle: 2.0e5, p_integral: 500, p_velocity: 500, q: 1.0}
start: [0.1, 0.2, 0.0, 0.5, 0.0, 0.0, 0.0]
points:
  - {time: 0.5, positions: [0.3, 0.25, 0.1, 1.2, 0.0, 0.1, 0.0]}
"""


def _aac(*args, **kw):
    return subprocess.run([sys.executable, "-m", "aac_ros.cli", *args], capture_output=True,
                          text=True, timeout=300, **kw)


def test_plan_writes_policy_that_reaches_the_goal(tmp_path):
    goal = tmp_path / "goal.yaml"
    goal.write_text(GOAL)
    out = tmp_path / "policy.npz"
    r = _aac("plan", str(goal), "--out", str(out))
    assert r.returncode == 0, r.stderr
    d = np.load(out)
    T, n = 800, 7
    assert d["w1"].shape == (T, n) and d["w2"].shape == (T, n, 3 * n)
    assert d["x_mean"].shape == (T + 1, 3 * n)
    assert float(d["dt"]) == 1e-3 and len(d["joint_names"]) == n
    target = np.array([0.3, 0.25, 0.1, 1.2, 0.0, 0.1, 0.0])
    window = np.arange(T + 1) * 1e-3 >= 0.5 - 1e-9
    move = np.abs(target - d["x_mean"][0, :n]).max()
    # the paper's weights: a few % of the move at the window's start, < 1 mrad at its end
    assert np.abs(d["x_mean"][window, :n] - target).max() < 0.05 * move
    assert np.abs(d["x_mean"][-1, :n] - target).max() < 1e-3
    # independent check: the dense reference sweep of the same problem gives the same gains
    ref = solve_dense(reach_problem(target[None], [0.5], noise_c=10.0).to_coupled())
    np.testing.assert_allclose(d["w2"], ref.w2, rtol=1e-9, atol=1e-9 * np.abs(ref.w2).max())
    np.testing.assert_allclose(d["w1"], ref.w1, rtol=1e-9, atol=1e-9 * np.abs(ref.w1).max())


def test_plan_bad_files_give_one_line_errors(tmp_path):
    cases = {
        "missing.yaml": None,
        "typo.yaml": GOAL.replace("points:", "pionts:"),
        "badyaml.yaml": "points: [\n",
        "limits.yaml": GOAL.replace("1.2, 0.0, 0.1", "9.0, 0.0, 0.1"),
        "steps.yaml": GOAL.replace("time: 0.5", "time: 0.5004"),
        "weights.yaml": GOAL.replace("q: 1.0", "q: -1.0"),
    }
    for name, text in cases.items():
        path = tmp_path / name
        if text is not None:
            path.write_text(text)
        r = _aac("plan", str(path), "--out", str(tmp_path / "x.npz"))
        assert r.returncode == 2, (name, r.stderr)
        assert "Traceback" not in r.stderr, (name, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1, (name, r.stderr)
        assert name in r.stderr, (name, r.stderr)


def test_bench_plan_json_schema(tmp_path):
    out = tmp_path / "bench.json"
    r = _aac("bench", "plan", "--json", str(out), "--runs", "5")
    assert r.returncode == 0, r.stderr[-2000:]
    data = json.loads(out.read_text())
    assert {"cases", "machine", "versions"} <= set(data)
    names = [c["name"] for c in data["cases"]]
    assert names == ["7dof_separable", "7dof_coupled", "30dof_coupled", "retarget"]
    for c in data["cases"]:
        assert {"name", "dof", "steps", "coupled", "median_s", "min_s", "runs",
                "baseline_median_s"} <= set(c)
        assert c["steps"] == 1300 and c["runs"] >= 5 and 0 < c["min_s"] <= c["median_s"]
        assert c["baseline_median_s"] > 0
        assert c["baseline_max_rel_diff"] < 1e-8   # the fast solve and the baseline agree
