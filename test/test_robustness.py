"""``aac-ros experiment robustness`` on a tiny configuration (one move, two trials).

Checked against independent computations: the nominal level's trials equal the in-process
flash-hogan trials of the same seeds; a mass scale of 1 changes nothing; the bootstrap interval
holds the mean; a heavier arm makes every controller's error grow; AAC with offset-free
re-planning does what one plan does on the nominal arm and better under a mismatch; the
figures hold drawn data.
"""
from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

from test_experiment import _tiny_config


def test_bootstrap_interval_holds_the_mean_and_shrinks_with_n():
    from aac_ros.experiments.robustness import bootstrap_ci

    rng = np.random.default_rng(0)
    x = rng.normal(1.0, 0.5, 200)
    lo, hi = bootstrap_ci(x, np.random.default_rng(1))
    assert lo < x.mean() < hi
    # ~ ±1.96 σ/√n
    assert (hi - lo) == pytest.approx(2 * 1.96 * x.std(ddof=1) / np.sqrt(len(x)), rel=0.2)
    lo4, hi4 = bootstrap_ci(x[:50], np.random.default_rng(1))
    assert hi4 - lo4 > hi - lo


def test_robustness_quick_run(python, ros_env, tmp_path):
    import matplotlib.image as mpimg

    from aac_ros.core.model import ArmModel
    from aac_ros.experiments.flash_hogan import (TrialRunner, load_settings, prepare_moves,
                                                 trial_seed)

    cfg = _tiny_config(tmp_path, midstep=True)
    out = tmp_path / "rob"
    r = subprocess.run([python, "-m", "aac_ros.cli", "experiment", "robustness", "--out",
                        str(out), "--quick", "--config", str(cfg)], env=ros_env,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "100%" in r.stderr                                  # the progress bar ran
    res = json.loads((out / "results.json").read_text())
    rows = {row["label"]: row for row in res["levels"]}
    assert {"nominal", "mass x0.7", "mass x1.5", "payload 1 kg", "friction", "push"} <= set(rows)
    # the nominal level = the in-process study's trials for the same seeds
    s = load_settings(cfg, quick=True, noise=[1.0])
    arm = ArmModel.default()
    move = prepare_moves(arm, s)[0]
    runner = TrialRunner(arm, s)
    errs = [runner.run("aac", move, 1.0, trial_seed(s.seed, "eval", 0, 0, j)).error
            for j in range(s.eval_trials)]
    nominal = rows["nominal"]["controllers"]
    assert nominal["AAC"]["error"]["mean"] == pytest.approx(np.mean(errs), rel=1e-12)
    for name, c in nominal.items():
        lo, hi = c["error"]["ci95"]
        assert lo <= c["error"]["mean"] <= hi, (name, c)
    # a heavier arm: every controller's error grows (the model they use is the nominal one)
    for name in ("CTC", "CTC/MJ", "AAC"):
        assert rows["mass x1.5"]["controllers"][name]["error"]["mean"] > \
            nominal[name]["error"]["mean"], name
    # offset-free re-planning: without a mismatch what one plan does (the estimate is ~0);
    # with one, less error than the one plan
    assert nominal["AAC re-plan"]["error"]["mean"] == pytest.approx(
        nominal["AAC"]["error"]["mean"], rel=0.05)
    for level in ("mass x1.5", "payload 1 kg", "friction"):
        c = rows[level]["controllers"]
        assert c["AAC re-plan"]["error"]["mean"] < c["AAC"]["error"]["mean"], level
    assert res["settings"]["aac_replan"]["cost"] == "physical"
    assert res["versions"]["git_commit"]
    assert len(res["verdicts"]) == 4 and all("nominal" in v for v in res["verdicts"])
    assert all("AAC re-plan" in v for v in res["verdicts"])
    assert (out / "table.md").read_text().count("\n") == 2 + 4 * len(rows)
    header, *lines = (out / "trials.csv").read_text().splitlines()
    assert sum(",AAC re-plan," in line for line in lines) == len(lines) // 4
    for png in ("error_vs_mismatch.png", "push_hand_paths.png", "front_worst.png"):
        img = mpimg.imread(out / png)
        assert img.std() > 0.05, png                           # not a blank canvas


def test_robustness_level_through_ros_agrees_with_in_process(python, ros_env, tmp_path):
    """One level (payload 1 kg) through sim_arm (its mismatch parameters), planner and
    controller processes in lockstep: the same errors and energies to 1 %."""
    cfg = _tiny_config(tmp_path, midstep=True)
    out = tmp_path / "rob"
    r = subprocess.run([python, "-m", "aac_ros.cli", "experiment", "robustness", "--out",
                        str(out), "--quick", "--config", str(cfg), "--through-ros"],
                       env=ros_env, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    check = json.loads((out / "results.json").read_text())["through_ros_check"]
    assert check["level"] == "payload 1 kg" and check["trials"] == 6
    assert check["agree_within_1_percent"], check
