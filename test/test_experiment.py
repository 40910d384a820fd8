"""`aac-ros experiment flash-hogan --quick` end to end (a subprocess), and its bad-input paths."""
from __future__ import annotations

import csv
import json
import math
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

CONTROLLERS = ("ctc", "ctc_mj", "aac")
FIGURES = ("fig1_speed_profiles.png", "fig2_paths_T2_T6.png", "variability.png", "pareto.png")


def _cli(python, env, *args, timeout=120):
    return subprocess.run([python, "-m", "aac_ros.cli", "experiment", "flash-hogan", *args],
                          capture_output=True, text=True, env=env, timeout=timeout)


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    import os
    import sys

    from aac_ros.paths import ensure_ament_prefix

    ensure_ament_prefix()
    out = tmp_path_factory.mktemp("flash_hogan")
    t0 = time.perf_counter()
    proc = _cli(sys.executable, dict(os.environ), "--out", str(out), "--quick", "--seed", "3")
    elapsed = time.perf_counter() - t0
    return proc, out, elapsed


def test_quick_run_succeeds_with_progress(quick_run):
    """(Its speed is not asserted here: wall time depends on the machine's load.)"""
    proc, out, _ = quick_run
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "100%" in proc.stderr and "Traceback" not in proc.stderr
    assert "flash-hogan:" in proc.stdout


def test_quick_outputs_exist_and_are_consistent(quick_run):
    proc, out, _ = quick_run
    assert proc.returncode == 0, proc.stderr[-2000:]
    res = json.loads((out / "results.json").read_text())
    assert set(res) >= {"controllers", "claims", "settings", "versions"}
    assert set(res["controllers"]) == set(CONTROLLERS)
    assert res["settings"]["quick"] is True and res["settings"]["seed"] == 3
    table1_c = res["table1_noise_c"]
    assert table1_c == res["settings"]["noise_levels"][0] == 10.0
    assert len(res["by_noise"]) >= 2            # the paper's c and a smaller level

    for key, level in res["by_noise"].items():
        ctrl, claims = level["controllers"], level["claims"]
        for kind in CONTROLLERS:
            c = ctrl[kind]
            for field in ("error_mean", "error_sd", "energy_mean", "energy_sd",
                          "energy_nograv_mean", "moves", "trials", "gains"):
                assert field in c, (kind, field)
            assert c["energy_mean"] > 0 and c["energy_nograv_mean"] > 0 and c["error_mean"] > 0
            assert c["trials"] == len(c["moves"]) * res["settings"]["eval_trials_per_move"]
        # claim ratios are exactly those of the per-controller numbers
        for kind in ("ctc", "ctc_mj"):
            assert claims[f"energy_ratio_{kind}_over_aac"] == pytest.approx(
                ctrl[kind]["energy_mean"] / ctrl["aac"]["energy_mean"], rel=1e-12)
            assert claims[f"error_ratio_{kind}_over_aac"] == pytest.approx(
                ctrl[kind]["error_mean"] / ctrl["aac"]["error_mean"], rel=1e-12)
        assert claims["aac_less_energy_than_ctc"] == (
            ctrl["aac"]["energy_mean"] < ctrl["ctc"]["energy_mean"])
        assert claims["aac_minimum_intervention"] == (
            claims["variability_ratio_mid_over_end"]["aac"] > 1.0)
        for kind in CONTROLLERS:
            assert 0.0 <= claims["peak_time_fraction"][kind] <= 1.0
            assert 0.0 <= claims["speed_symmetry"][kind] <= 1.0
            assert claims["path_max_deviation_mm"][kind] >= 0.0
        assert claims["paper"]["energy_ratio_ctc_over_aac"] == pytest.approx(3820 / 75)

    # per-trial CSV: recompute the Table-I means independently
    with (out / "trials.csv").open() as f:
        rows = list(csv.DictReader(f))
    for kind in CONTROLLERS:
        sel = [r for r in rows if r["controller"] == kind and float(r["noise_c"]) == table1_c
               and r["unstable"] == "0"]
        ctl = res["controllers"][kind]
        assert len(sel) == ctl["trials"] - ctl["unstable_trials"]
        err = np.array([float(r["error_rad2s"]) for r in sel])
        en = np.array([float(r["energy"]) for r in sel])
        assert res["controllers"][kind]["error_mean"] == pytest.approx(err.mean(), rel=1e-5)
        assert res["controllers"][kind]["energy_mean"] == pytest.approx(en.mean(), rel=1e-5)
        assert res["controllers"][kind]["error_sd"] == pytest.approx(err.std(ddof=1), rel=1e-4)

    table = (out / "table1.md").read_text()
    assert "| CTC | CTC/MJ | AAC |" in table
    assert "1481" in table and "3820" in table and "| 75 |" in table
    ours = f"{res['controllers']['aac']['energy_mean']:.3g}"
    assert ours in table

    for name in FIGURES:
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000, name


def test_quick_gain_search_respects_its_rules(quick_run):
    proc, out, _ = quick_run
    res = json.loads((out / "results.json").read_text())
    for level in res["by_noise"].values():
        for kind in ("ctc", "ctc_mj"):
            gs = level["controllers"][kind]["grid_search"]
            assert gs["best"]["ok"] and gs["best"]["error"] <= gs["start"]["error"]
            g = level["controllers"][kind]["gains"]
            best = gs["best"]
            assert (g["Kp"], g["Kv"], g["Ki"]) == (best["Kp"], best["Kv"], best["Ki"])
            assert level["controllers"][kind]["saturation_fraction_mean"] <= 0.05


@pytest.mark.parametrize("args,needle", [
    (["--noise", "ten"], "--noise"),
    (["--noise", "-1"], "--noise"),
    (["--config", "/nonexistent/flash.yaml"], "cannot read experiment config"),
    (["--bogus"], "unrecognized arguments"),
])
def test_bad_input_is_one_line_exit_2(python, ros_env, tmp_path, args, needle):
    proc = _cli(python, ros_env, "--out", str(tmp_path / "o"), *args, timeout=60)
    assert proc.returncode == 2
    assert needle in proc.stderr and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_bad_config_content_names_the_problem(python, ros_env, tmp_path):
    cfg = tmp_path / "bad.yaml"
    from aac_ros.paths import config_path

    text = config_path("flash_hogan.yaml").read_text().replace("[T1, T2, 0.60]", "[T1, T9, 0.60]")
    cfg.write_text(text)
    proc = _cli(python, ros_env, "--out", str(tmp_path / "o"), "--config", str(cfg), timeout=60)
    assert proc.returncode == 2 and "T9" in proc.stderr and "Traceback" not in proc.stderr


def test_front_interpolation_is_exact_for_a_power_law():
    from aac_ros.experiments.flash_hogan import front_dominance, front_energy_at

    # energy = 3 * error^-0.5 is a straight line in log-log coordinates
    front = [{"error": e, "energy": 3.0 * e ** -0.5} for e in (1e-6, 1e-4, 1e-2)]
    for e in (1e-6, 3e-5, 7e-3):
        assert front_energy_at(front, e) == pytest.approx(3.0 * e ** -0.5, rel=1e-12)
    assert front_energy_at(front, 1e-7) is None and front_energy_at(front, 0.1) is None
    dom = front_dominance(front, [(1e-5, 3.0 * 1e-5 ** -0.5 * 1.1), (1e-5, 1.0), (1.0, 5.0)])
    assert dom == {"compared": 2, "dominated": 1, "fraction": 0.5}


def test_runner_aac_follows_its_plan_and_trials_are_reproducible():
    """In-process trial runner: noiseless AAC = the plan's mean trajectory; seeds reproduce."""
    from aac_ros.core.aac_problem import reach_problem
    from aac_ros.core.riccati import solve
    from aac_ros.core.model import ArmModel
    from aac_ros.experiments.flash_hogan import TrialRunner, load_settings, prepare_moves

    arm = ArmModel.default()
    s = load_settings(quick=True)
    move = prepare_moves(arm, s)[0]
    runner = TrialRunner(arm, s)
    tr = runner.run("aac", move, 0.0, 0, keep=True)
    pr = reach_problem(move.q_end[None], [move.flight], dt=s.dt, window=s.window)
    plan = solve(pr).expected_trajectory(np.concatenate([move.q_start, np.zeros(14)]))
    assert np.abs(tr.q - plan[:, :arm.n]).max() < 1e-4
    assert np.abs(tr.q[-1] - move.q_end).max() < 1e-3
    # hand ends at the target hand position
    assert np.linalg.norm(tr.hand[-1] - move.hand_end) < 1e-3
    a = runner.run("ctc_mj", move, 10.0, 123, gains=(1000.0, 60.0, 0.0))
    b = runner.run("ctc_mj", move, 10.0, 123, gains=(1000.0, 60.0, 0.0))
    c = runner.run("ctc_mj", move, 10.0, 124, gains=(1000.0, 60.0, 0.0))
    assert a.error == b.error and a.energy == b.energy and a.error != c.error


def _tiny_config(tmp_path: Path, midstep: bool) -> Path:
    import yaml

    from aac_ros.paths import config_path

    doc = yaml.safe_load(config_path("flash_hogan.yaml").read_text())
    q = doc["flash_hogan"]["quick"]
    q.update(moves=[["T5", "T1", 0.55]], noise_levels=[1.0], eval_trials=2, train_trials=1,
             kp_grid=[100.0, 1000.0], kv_grid=[60.0], ki_grid=[0.0], pareto_q_scales=[1.0])
    doc["flash_hogan"]["aac"]["torque_at_midstep"] = midstep
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def test_through_ros_equals_in_process(python, ros_env, tmp_path):
    """Lockstep through sim_arm/planner/controller processes = the in-process trials, bit for bit
    (same seeds, same torque convention: the config's torque_at_midstep is passed on)."""
    cfg = _tiny_config(tmp_path, midstep=True)
    rows = {}
    for tag, extra in (("core", []), ("ros", ["--through-ros"])):
        out = tmp_path / tag
        proc = _cli(python, ros_env, "--out", str(out), "--quick", "--config", str(cfg), *extra,
                    timeout=240)
        assert proc.returncode == 0, proc.stderr[-3000:]
        with (out / "trials.csv").open() as f:
            rows[tag] = list(csv.DictReader(f))
    res = json.loads((tmp_path / "ros" / "results.json").read_text())
    assert res["settings"]["through_ros"] is True and res["settings"]["trials_through_ros"] == 6
    # the controller (wait_for_plan) answers t = 0 only once it has the plan: no trial redone
    assert res["settings"]["through_ros_retries"] == 0
    assert len(rows["core"]) == len(rows["ros"]) == 6
    for a, b in zip(rows["core"], rows["ros"]):
        assert (a["controller"], a["seed"]) == (b["controller"], b["seed"])
        for key in ("error_rad2s", "energy", "energy_nograv"):
            assert float(a[key]) == pytest.approx(float(b[key]), rel=1e-5), (a, b)


def test_claim_intervals_give_verdicts_from_bootstrap_intervals():
    """holds / does not hold / undetermined from the 95 % interval of a ratio of means, with
    the (move, seed) units resampled together for every controller."""
    from aac_ros.experiments.flash_hogan import Trial, claim_intervals

    rng = np.random.default_rng(3)

    def trials(kind, energy, error):
        return [Trial(kind, f"m{i % 3}", i, 1.0, float(err), float(en), math.nan, 0.0, False)
                for i, (en, err) in enumerate(zip(energy, error))]

    n = 60
    base = rng.lognormal(0.0, 0.3, n)
    out = claim_intervals({
        "aac": trials("aac", base, base),
        "ctc": trials("ctc", 3.0 * base * rng.lognormal(0, 0.1, n), 0.5 * base),
        "ctc_mj": trials("ctc_mj", base * rng.lognormal(0, 0.3, n), 0.9 * base),
    }, seed=1)
    c = out["aac_less_energy_than_ctc"]
    assert c["ci95"][0] < c["value"] < c["ci95"][1] and c["verdict"] == "holds"
    assert out["aac_less_error_than_ctc"]["verdict"] == "does not hold"      # CTC: half the error
    assert out["aac_less_energy_than_ctc_mj"]["verdict"] == "undetermined"   # ratio ~1, noisy
    assert out["aac_error_within_2x_of_ctc_mj"]["verdict"] == "holds"        # 0.9 > 0.5
