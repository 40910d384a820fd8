"""``aac-ros experiment robustness``: how each controller holds up when the model is wrong.

The paper's moves on the human arm at noise c = 1, with the simulated arm differing from the
model every controller uses (:class:`aac_ros.core.simulate.Simulator` options; the controllers
and the planner keep the URDF):

* ``mass ×s``: every body's mass and inertia scaled by s (0.7 … 1.5);
* ``payload m kg``: a point mass at the hand (0 … 1 kg);
* ``friction``: Coulomb friction (0.2 N·m) and viscous friction (0.05 N·m·s/rad) in every joint;
* ``push``: a 15 N push on the hand, sideways (world y), for 50 ms at half the flight time.

Controllers: CTC and CTC/MJ with the gains tuned on the nominal model (the flash-hogan study's
grid search, the same settings), AAC with its one plan, and "AAC re-plan": the same plan
re-planned 100 times a second (``REPLAN``) with an estimated acceleration disturbance in the model
(offset-free re-planning, :mod:`aac_ros.core.offset_free`; in-process only: the node stack has
no such planner, so ``--through-ros`` skips it). Per controller and level, over
moves × trials: the task error ∫_window |θ − ξ|² dt and the energy ∫ τ'τ dt (mean ± sd and a
95 % bootstrap interval of the mean), the failure rate (the end error max_j |θ_j − ξ_j| above
``tolerance``, or unstable), and the peak torque. Output in ``--out``: ``results.json``,
``table.md``, ``trials.csv``, and the figures ``error_vs_mismatch.png``, ``push_hand_paths.png``
and ``front_worst.png``.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from aac_ros.errors import UserError

CONTROLLERS = ("ctc", "ctc_mj", "aac", "aac_replan")
ROS_CONTROLLERS = ("ctc", "ctc_mj", "aac")   # what --through-ros can run (no re-plan node)
LABELS = {"ctc": "CTC", "ctc_mj": "CTC/MJ", "aac": "AAC", "aac_replan": "AAC re-plan"}
#: offset-free re-planning (:class:`aac_ros.core.offset_free.OffsetFreeReplanner`)
REPLAN = {"replan_rate_hz": 100.0, "time_constant_s": 0.005, "cost": "physical", "row": "angle"}
NOISE_C = 1.0
TOLERANCE = 0.05   # rad (~3°): a trial fails when an end error exceeds it
PUSH_FORCE = (0.0, 15.0, 0.0)  # N, world axes, on the hand
PUSH_DURATION = 0.05           # s


def levels(quick: bool) -> list[tuple[str, str, float, dict]]:
    """``(family, label, level value, Simulator options without the push)`` per level; the
    push's time depends on the move and is added per trial (:func:`_options`)."""
    masses = (0.7, 1.5) if quick else (0.7, 0.85, 1.15, 1.3, 1.5)
    payloads = (1.0,) if quick else (0.25, 0.5, 1.0)
    out: list[tuple[str, str, float, dict]] = [("nominal", "nominal", 1.0, {})]
    out += [("mass", f"mass x{s:g}", s, {"mass_scale": s}) for s in masses]
    out += [("payload", f"payload {m:g} kg", m, {"payload_mass": m}) for m in payloads]
    out += [("friction", "friction", 1.0, {"coulomb_friction": 0.2, "friction": 0.05})]
    out += [("push", "push", 1.0, {"push": True})]
    return out


def _options(opts: dict, move: Any) -> dict:
    from aac_ros.core.simulate import Push

    opts = dict(opts)
    if opts.pop("push", False):
        opts["pushes"] = [Push("hand", PUSH_FORCE, 0.5 * move.flight, PUSH_DURATION)]
    return opts


class ReplanFactory:
    """``TrialRunner.aac_variants["aac_replan"]``: per move, an
    :class:`~aac_ros.core.offset_free.OffsetFreeReplanner` of the move's AAC plan (the runner's
    own policy; the problem it came from is rebuilt here for the re-plans and checked to give
    the same feed-forward)."""

    def __init__(self, runner: Any) -> None:
        self.runner = runner
        self._cache: dict[str, tuple] = {}

    def _plan(self, move: Any) -> tuple:
        from aac_ros.core.aac_problem import ReachWeights
        from aac_ros.core.planning import plan_goal

        s = self.runner.s
        policy, hold_K = self.runner.aac_policy(move)
        weights = ReachWeights(**{key: s.aac[key] for key in
                                  ("p_angle", "p_integral", "p_velocity", "q")})
        plan = plan_goal(move.q_end[None, :], [move.flight], move.q_end, dt=s.dt,
                         window=s.window, weights=weights)
        if not np.array_equal(plan.policy.w1, policy.w1):
            raise RuntimeError(f"{move.name}: the rebuilt AAC problem is not the plan's")
        return plan.problem, plan.solution, policy, hold_K

    def __call__(self, move: Any) -> Any:
        from aac_ros.core.offset_free import OffsetFreeReplanner

        if move.name not in self._cache:
            self._cache[move.name] = self._plan(move)
        return OffsetFreeReplanner(*self._cache[move.name], self.runner.s.dt,
                                   replan_rate=REPLAN["replan_rate_hz"],
                                   time_constant=REPLAN["time_constant_s"],
                                   cost=REPLAN["cost"], row=REPLAN["row"])


def bootstrap_ci(x: Sequence[float], rng: np.random.Generator, n: int = 2000,
                 level: float = 0.95) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean of ``x`` (NaN, NaN for fewer than 2 values)."""
    a = np.asarray([v for v in x if math.isfinite(v)], float)
    if len(a) < 2:
        return math.nan, math.nan
    means = a[rng.integers(0, len(a), size=(n, len(a)))].mean(axis=1)
    lo, hi = np.percentile(means, [50 * (1 - level), 50 * (1 + level)])
    return float(lo), float(hi)


def summarise(trials: list[Any], rng: np.random.Generator) -> dict:
    """Mean, sd, 95 % bootstrap interval of error and energy; failure rate; peak torque."""
    ok = [t for t in trials if not t.unstable]
    out: dict[str, Any] = {"trials": len(trials), "unstable": len(trials) - len(ok)}
    for key in ("error", "energy"):
        vals = [getattr(t, key) for t in ok]
        out[key] = {"mean": float(np.mean(vals)) if vals else math.nan,
                    "sd": float(np.std(vals, ddof=1)) if len(vals) > 1 else math.nan,
                    "ci95": bootstrap_ci(vals, rng)}
    failed = sum(1 for t in trials if t.unstable or not t.final_error <= TOLERANCE)
    out["failure_rate"] = failed / len(trials) if trials else math.nan
    out["final_error_max_mrad"] = max((t.final_error for t in ok), default=math.nan) * 1e3
    out["peak_torque"] = max((t.peak_torque for t in ok), default=math.nan)
    return out


class Robustness:
    """Tunes the CTC gains on the nominal model, then runs every level × controller."""

    def __init__(self, quick: bool, seed: int, config: str | None, progress: Any) -> None:
        from aac_ros.core.model import ArmModel
        from aac_ros.experiments.flash_hogan import Study, load_settings

        self.s = load_settings(config, quick=quick, seed=seed, noise=[NOISE_C])
        self.model = ArmModel.default()
        self.quick = quick
        self.levels = levels(quick)
        self.study = Study(self.model, self.s, progress=progress)
        self.study.runner.aac_variants["aac_replan"] = ReplanFactory(self.study.runner)
        self.progress = progress
        self.trials: dict[str, dict[str, list]] = {}
        self.gains: dict[str, tuple] = {}

    def planned_units(self) -> int:
        moves = len(self.study.moves)
        tune = self.study.planned_units() - 3 * moves * self.s.eval_trials - len(
            self.s.aac["pareto_q_scales"]) * moves * self.s.train_trials
        return tune + len(self.levels) * len(CONTROLLERS) * moves * self.s.eval_trials

    def run(self) -> None:
        from aac_ros.experiments.flash_hogan import trial_seed

        for kind in ("ctc", "ctc_mj"):
            self.gains[kind] = tuple(self.study.tune(kind, 0, NOISE_C).best.gains)
        runner = self.study.runner
        for family, label, _value, opts in self.levels:
            per: dict[str, list] = {k: [] for k in CONTROLLERS}
            for mi, move in enumerate(self.study.moves):
                sim_opts = _options(opts, move)
                for j in range(self.s.eval_trials):
                    seed = trial_seed(self.s.seed, "eval", 0, mi, j)
                    for kind in CONTROLLERS:
                        tr = runner.run(kind, move, NOISE_C, seed, gains=self.gains.get(kind),
                                        keep=family == "push" or label == "nominal",
                                        sim_options=sim_opts)
                        per[kind].append(tr)
                        self.progress.advance(1, f"{label} {LABELS[kind]}")
            self.trials[label] = per

    def check_through_ros(self, label: str) -> dict:
        """The trials of level ``label`` again through the node stack (lockstep sim_arm with
        the level's mismatch parameters, planner, controller; :mod:`through_ros`): the largest
        relative difference of error and energy from the in-process trials."""
        from aac_ros.experiments.flash_hogan import TrialRunner, trial_seed
        from aac_ros.experiments.through_ros import make_runner

        row = next((r for r in self.levels if r[1] == label), None)
        if row is None:
            raise UserError(f"--through-ros: no level {label!r} (levels: "
                            f"{', '.join(r[1] for r in self.levels)})")
        runner = make_runner(self.model, self.s, TrialRunner(self.model, self.s))
        diffs = {"error": 0.0, "energy": 0.0}
        count = 0
        try:
            for mi, move in enumerate(self.study.moves):
                sim_opts = _options(row[3], move)
                for j in range(self.s.eval_trials):
                    seed = trial_seed(self.s.seed, "eval", 0, mi, j)
                    for kind in ROS_CONTROLLERS:
                        ros = runner.run(kind, move, NOISE_C, seed, gains=self.gains.get(kind),
                                         keep=True, sim_options=sim_opts)
                        ref = next(t for t in self.trials[label][kind]
                                   if t.move == move.name and t.seed == seed)
                        for key in diffs:
                            a, b = getattr(ros, key), getattr(ref, key)
                            diffs[key] = max(diffs[key], abs(a - b) / max(abs(b), 1e-300))
                        count += 1
                        self.progress.advance(1, f"through ROS: {label} {LABELS[kind]}")
        finally:
            runner.close()
        return {"level": label, "trials": count,
                "max_relative_difference": diffs,
                "agree_within_1_percent": all(d <= 0.01 for d in diffs.values())}

    def results(self) -> dict:
        from aac_ros.experiments.flash_hogan import versions

        rng = np.random.default_rng(self.s.seed)
        out: dict[str, Any] = {"experiment": "robustness", "settings": {
            "noise_c": NOISE_C, "quick": self.quick, "moves": [m.name for m in self.study.moves],
            "eval_trials": self.s.eval_trials, "tolerance_rad": TOLERANCE,
            "push": {"frame": "hand", "force_N": PUSH_FORCE, "duration_s": PUSH_DURATION,
                     "start": "half the flight time"},
            "gains_tuned_on_nominal": {LABELS[k]: v for k, v in self.gains.items()},
            "aac_replan": dict(REPLAN, law="offset-free re-planning: aac_ros.core.offset_free"),
            "through_ros_controllers": [LABELS[k] for k in ROS_CONTROLLERS]},
            "levels": []}
        for family, label, value, opts in self.levels:
            row = {"family": family, "label": label, "value": value,
                   "options": {k: v for k, v in opts.items() if k != "push"},
                   "controllers": {LABELS[k]: summarise(self.trials[label][k], rng)
                                   for k in CONTROLLERS}}
            out["levels"].append(row)
        out["verdicts"] = verdicts(out["levels"])
        out["versions"] = versions()
        return out


def verdicts(rows: list[dict]) -> list[str]:
    """Plain statements of how each controller's error changes from the nominal model to the
    worst level of each family (ratio of mean errors), and which fails."""
    nominal = next(r for r in rows if r["family"] == "nominal")["controllers"]
    out = []
    for family in ("mass", "payload", "friction", "push"):
        fam = [r for r in rows if r["family"] == family]
        if not fam:
            continue
        parts = []
        for name in LABELS.values():
            worst = max(fam, key=lambda r: r["controllers"][name]["error"]["mean"])
            e0 = nominal[name]["error"]["mean"]
            e1 = worst["controllers"][name]["error"]["mean"]
            fail = worst["controllers"][name]["failure_rate"]
            parts.append(f"{name} x{e1 / e0:.3g} at {worst['label']} (failures {fail:.0%})"
                         if e0 > 0 and math.isfinite(e1) else f"{name}: unstable at "
                         f"{worst['label']}")
        out.append(f"{family}: task error vs nominal: " + "; ".join(parts))
    return out


def table(res: dict) -> str:
    """A markdown table: per level and controller, error, energy, failures, peak torque."""
    lines = ["| level | controller | task error (rad²·s) mean ± sd [95 % CI] | energy (N²·m²·s) "
             "| failures | end error max (mrad) | peak torque (N·m) |",
             "|---|---|---|---|---|---|---|"]
    for row in res["levels"]:
        for name, c in row["controllers"].items():
            e, en = c["error"], c["energy"]
            lines.append(f"| {row['label']} | {name} | {e['mean']:.3g} ± {e['sd']:.2g} "
                         f"[{e['ci95'][0]:.3g}, {e['ci95'][1]:.3g}] | {en['mean']:.4g} | "
                         f"{c['failure_rate']:.0%} | {c['final_error_max_mrad']:.3g} | "
                         f"{c['peak_torque']:.3g} |")
    return "\n".join(lines) + "\n"


def figures(exp: Robustness, res: dict, out: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    colours = {"CTC": "tab:blue", "CTC/MJ": "tab:orange", "AAC": "tab:green",
               "AAC re-plan": "tab:purple"}
    # 1. error against the mismatch level, per family with a numeric axis
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, family, xlabel in ((axes[0], "mass", "mass and inertia scale"),
                               (axes[1], "payload", "payload at the hand (kg)")):
        rows = [r for r in res["levels"] if r["family"] in (family, "nominal")]
        xs = [r["value"] if r["family"] == family else (1.0 if family == "mass" else 0.0)
              for r in rows]
        order = np.argsort(xs)
        for name, col in colours.items():
            m = np.array([rows[i]["controllers"][name]["error"]["mean"] for i in order])
            lo = np.array([rows[i]["controllers"][name]["error"]["ci95"][0] for i in order])
            hi = np.array([rows[i]["controllers"][name]["error"]["ci95"][1] for i in order])
            x = np.array(xs)[order]
            ax.plot(x, m, "o-", color=col, label=name)
            ax.fill_between(x, lo, hi, color=col, alpha=0.2)
        ax.set_yscale("log")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("task error (rad²·s)")
        ax.grid(alpha=0.3)
    axes[0].legend()
    fig.suptitle(f"Task error under model mismatch (c = {NOISE_C:g}; mean, 95 % CI)")
    fig.tight_layout()
    written.append(_save(fig, out / "error_vs_mismatch.png"))
    plt.close(fig)
    # 2. hand paths under the push (first move, first trial), against the nominal ones
    fig, ax = plt.subplots(figsize=(6, 5))
    move = exp.study.moves[0].name
    for label, style in (("nominal", ":"), ("push", "-")):
        for kind in CONTROLLERS:
            tr = next(t for t in exp.trials[label][kind] if t.move == move)
            if tr.hand is None:
                continue
            ax.plot(tr.hand[:, 0], tr.hand[:, 1], style, color=colours[LABELS[kind]],
                    label=f"{LABELS[kind]} {label}")
    ax.set_xlabel("hand x (m)")
    ax.set_ylabel("hand y (m)")
    ax.set_title(f"Hand paths, {move}: {PUSH_FORCE[1]:g} N push for "
                 f"{PUSH_DURATION * 1e3:g} ms at half the flight")
    ax.axis("equal")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    written.append(_save(fig, out / "push_hand_paths.png"))
    plt.close(fig)
    # 3. the error-energy plane at the worst level (largest mean error over controllers)
    worst = max((r for r in res["levels"] if r["family"] != "nominal"),
                key=lambda r: max(c["error"]["mean"] for c in r["controllers"].values()))
    fig, ax = plt.subplots(figsize=(6, 5))
    for kind in CONTROLLERS:
        trs = [t for t in exp.trials[worst["label"]][kind] if not t.unstable]
        ax.scatter([t.energy for t in trs], [t.error for t in trs], s=12,
                   color=colours[LABELS[kind]], label=LABELS[kind], alpha=0.7)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("energy ∫τ'τ dt (N²·m²·s)")
    ax.set_ylabel("task error (rad²·s)")
    ax.set_title(f"Error and energy per trial at the worst level: {worst['label']}")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    written.append(_save(fig, out / "front_worst.png"))
    plt.close(fig)
    return written


def _save(fig: Any, path: Path) -> str:
    fig.savefig(path, dpi=110)
    return path.name


def write_trials(exp: Robustness, path: Path) -> None:
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["level", "controller", "move", "seed", "error_rad2s", "energy",
                    "final_error_rad", "peak_torque", "unstable"])
        for label, per in exp.trials.items():
            for kind, trials in per.items():
                for t in trials:
                    w.writerow([label, LABELS[kind], t.move, t.seed, f"{t.error:.6g}",
                                f"{t.energy:.6g}", f"{t.final_error:.6g}",
                                f"{t.peak_torque:.6g}", int(t.unstable)])


class _ArgParser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2 via UserError (cli.py)
        raise UserError(message)


def main(argv: Sequence[str] | None = None) -> int:
    from aac_ros.experiments.flash_hogan import Progress, _clean

    p = _ArgParser(prog="aac-ros experiment robustness", description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--quick", action="store_true", help="fewer levels, moves and trials")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--config", help="study settings (default config/flash_hogan.yaml)")
    p.add_argument("--through-ros", nargs="?", const="payload 1 kg", metavar="LEVEL",
                   help="also run one level's trials through the node stack (default "
                        "'payload 1 kg') and compare with the in-process ones")
    ns = p.parse_args(list(argv) if argv is not None else None)
    try:
        ns.out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"{ns.out}: cannot create the output directory: "
                        f"{exc.strerror or exc}") from None
    t0 = time.perf_counter()
    progress = Progress(1)
    exp = Robustness(ns.quick, ns.seed, ns.config, progress)
    ros_trials = (len(exp.study.moves) * exp.s.eval_trials * len(ROS_CONTROLLERS)
                  if ns.through_ros else 0)
    progress.total = exp.planned_units() + ros_trials
    exp.run()
    check = exp.check_through_ros(ns.through_ros) if ns.through_ros else None
    progress.close()
    res = exp.results()
    if check is not None:
        res["through_ros_check"] = check
    res["wall_s"] = time.perf_counter() - t0
    res["figures"] = figures(exp, res, ns.out)
    (ns.out / "results.json").write_text(json.dumps(_clean(res), indent=2) + "\n")
    (ns.out / "table.md").write_text(table(res))
    write_trials(exp, ns.out / "trials.csv")
    print(table(res))
    for line in res["verdicts"]:
        print(line)
    if check is not None:
        d = check["max_relative_difference"]
        print(f"through ROS ({check['level']}, {check['trials']} trials): error and energy "
              f"within {d['error']:.2g} and {d['energy']:.2g} of the in-process trials")
    print(f"aac-ros experiment robustness: results in {ns.out} ({res['wall_s']:.0f} s)",
          file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
