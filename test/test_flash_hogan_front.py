"""The flash-hogan study's AAC front, saturation-cap sensitivity and window gains.

* the front's monotone envelope drops dominated points and is monotone; the equal-error
  energy uses it (a front that doubles back does not count twice);
* a re-tune with another saturation cap re-runs no cached training trial, and lifting the cap
  never gives a worse training objective;
* the window gains are those of the solved plan's feedback at the window steps;
* docs/experiment.md quotes the committed results.json (window gains, sensitivity table).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from test_experiment import _tiny_config

ROOT = Path(__file__).resolve().parents[1]


def _pt(q, energy, error):
    return {"q_scale": q, "energy": energy, "error": error}


def test_envelope_drops_dominated_points_and_is_monotone():
    from aac_ros.experiments.flash_hogan import front_energy_at, pareto_envelope

    # q = 1e-4 doubles back: more energy and more error than q = 1e-3
    front = [_pt(1e-5, 900.0, 3e-4), _pt(1e-4, 500.0, 2e-4), _pt(1e-3, 300.0, 1e-4),
             _pt(1e-2, 120.0, 4e-4), _pt(1.0, 40.0, 9e-3), _pt(10.0, 40.0, 2e-2),
             _pt(100.0, 30.0, float("nan"))]
    env = pareto_envelope(front)
    assert [p["q_scale"] for p in env] == [1.0, 1e-2, 1e-3]
    energies = [p["energy"] for p in env]
    errors = [p["error"] for p in env]
    assert energies == sorted(energies) and errors == sorted(errors, reverse=True)
    assert all(np.diff(energies) > 0) and all(np.diff(errors) < 0)
    # no envelope point is dominated by any front point
    for p in env:
        assert not any(o is not p and o["energy"] <= p["energy"] and o["error"] <= p["error"]
                       for o in front if np.isfinite(o["error"]))
    # equal-error energy on the envelope: at 2e-4 between q = 1e-2 and 1e-3 (log-log), not the
    # dominated q = 1e-4 point's 500
    e = front_energy_at(front, 2e-4)
    want = np.exp(np.interp(np.log(2e-4), np.log([1e-4, 4e-4]), np.log([300.0, 120.0])))
    assert e == pytest.approx(want, rel=1e-12)
    assert front_energy_at(front, 5e-5) is None and front_energy_at(front, 3e-4) is not None
    assert front_energy_at(front, 1e-2) is None            # beyond the envelope's largest error


def test_retune_with_another_cap_reuses_the_trials_and_lifting_it_never_hurts(tmp_path):
    from aac_ros.core.model import ArmModel
    from aac_ros.experiments.flash_hogan import Study, load_settings

    s = load_settings(_tiny_config(tmp_path, midstep=True), quick=True, noise=[10.0])
    study = Study(ArmModel.default(), s)
    calls = []
    run = study.runner.run
    study.runner.run = lambda *a, **k: calls.append(a) or run(*a, **k)
    capped = study.tune("ctc", 0, 10.0)
    n = len(calls)
    assert study.tune("ctc", 0, 10.0, max_saturation=s.ctc["max_saturation_fraction"]
                      ).best.gains == capped.best.gains
    assert len(calls) == n                                  # all cached
    free = study.tune("ctc", 0, 10.0, max_saturation=None)
    assert free.best.error <= capped.best.error
    assert not any(r.reason == "saturation" for r in free.history)
    tight = study.tune("ctc", 0, 10.0, max_saturation=0.0)
    assert tight.best.error >= capped.best.error


def test_window_gains_are_the_plans_feedback_in_the_window(tmp_path):
    from aac_ros.core.model import ArmModel
    from aac_ros.experiments.flash_hogan import Study, load_settings, window_gains_text

    s = load_settings(_tiny_config(tmp_path, midstep=True), quick=True, noise=[1.0])
    study = Study(ArmModel.default(), s)
    g = study.window_gains()
    move = study.moves[0]
    policy, _ = study.runner.aac_policy(move)
    n = policy.n
    k = np.flatnonzero(move.window_mask)
    for j in range(n):   # independent: the rows of the policy message (per-joint layout)
        rows = policy.to_array("per_joint")[policy.header_size:].reshape(policy.steps, n, 6)
        assert g["median"]["Kp"][j] == pytest.approx(-np.median(rows[k, j, 1]), rel=1e-12)
        assert g["median"]["Ki"][j] == pytest.approx(-np.median(rows[k, j, 2]), rel=1e-12)
        assert g["median"]["Kv"][j] == pytest.approx(-np.median(rows[k, j, 3]), rel=1e-12)
    assert g["p10"]["Kp"][0] <= g["median"]["Kp"][0] <= g["p90"]["Kp"][0]
    text = window_gains_text({"aac_window_gains": g})
    assert f"Kp {g['median']['Kp'][0]:.3g}" in text


def test_experiment_doc_quotes_the_committed_results():
    from aac_ros.experiments.flash_hogan import sensitivity_table, window_gains_text

    res = json.loads((ROOT / "docs/results/results.json").read_text())
    doc = " ".join((ROOT / "docs/experiment.md").read_text().split())
    assert " ".join(window_gains_text(res).split()) in doc
    table = sensitivity_table(res)
    assert table and all(line in doc for line in table.splitlines())
    assert (ROOT / "docs/results/table1.md").read_text().count(table.splitlines()[2]) == 1
