"""The paper's point-to-point study: AAC vs CTC vs CTC/MJ on the 7-DOF human arm.

``aac-ros experiment flash-hogan --out DIR [--quick] [--seed N] [--noise C[,C...]]
[--config FILE] [--through-ros]``

For every move of ``config/flash_hogan.yaml`` (hand targets T1…T6 in a horizontal plane, an
approximate Flash & Hogan layout) and every noise level ``c`` (the paper's ``c = 10`` first —
Table I — then smaller ones), the study

1. tunes the PID gains of CTC (a step to the end angles) and CTC/MJ (a straight-line
   minimum-jerk hand path mapped to joints by IK) by hierarchical grid search minimising the
   mean task error on *training* seeds (:func:`aac_ros.core.baselines.grid_search_pid`),
   rejecting gain sets that saturate the effort limits or go unstable;
2. evaluates CTC, CTC/MJ and AAC (the paper's weights) on separate *evaluation* seeds, the same
   seeds for the three controllers (common random numbers);
3. at the Table-I level, re-tunes both with every saturation cap of
   ``ctc.saturation_sensitivity`` and evaluates them again (how much the energy ratios depend
   on the cap), and reads AAC's feedback gains in the task window off the solved plans;
4. writes ``results.json``, ``table1.md``, ``trials.csv`` and four figures (see :func:`main`).

Every trial runs on :mod:`aac_ros.core` directly: :class:`~aac_ros.core.simulate.Simulator`
(noise ``c·√dt·N(0, I)`` on the joint velocity per step), the controller evaluated every
``dt``, torque held for the step (ZOH). AAC: the policy of ``reach_problem``/``solve`` run by
:class:`~aac_ros.core.policy.PolicyTracker`, torques by :class:`~aac_ros.core.model.TorqueMap`.

Measures (per trial, samples ``t_k = k dt``):

* task error ``φ = ∫_window |θ − ξ|² dt`` (rad²·s) over the 0.3 s task window after the flight,
  ``ξ`` = the end angles (the same for the three controllers);
* energy ``∫ τ'τ dt`` (N²m²s, the paper's "J/Ω" up to the motor constant) over flight and
  window, and ``∫ |τ − g(θ)|² dt`` without the gravity share;
* hand speed profile over normalised flight time, hand-position variability across trials,
  maximum deviation of the hand path from the straight start–end line.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import platform
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from aac_ros.errors import UserError

CONTROLLERS = ("ctc", "ctc_mj", "aac")
LABELS = {"ctc": "CTC", "ctc_mj": "CTC/MJ", "aac": "AAC"}
COLORS = {"ctc": "tab:red", "ctc_mj": "tab:orange", "aac": "tab:blue"}
#: Table I of the paper (task error, energy in J/Ω), scale of the error not stated there.
PAPER = {"error": {"ctc": 1481.0, "ctc_mj": 956.0, "aac": 718.0},
         "energy": {"ctc": 3820.0, "ctc_mj": 2946.0, "aac": 75.0}}
NORM_POINTS = 101          # samples of normalised flight time τ ∈ [0, 1]
WINDOW_POINTS = 34         # samples of the task window in the variability plot


# ============================================================================================
# settings
# ============================================================================================
@dataclass
class Settings:
    """Everything a run uses (from the YAML file, ``quick`` overrides and the command line)."""

    targets: dict[str, np.ndarray]
    moves: list[tuple[str, str, float]]
    window: float
    dt: float
    integrator: str
    start_posture: np.ndarray
    noise_levels: list[float]
    eval_trials: int
    train_trials: int
    aac: dict[str, Any]
    ctc: dict[str, Any]
    seed: int = 0
    quick: bool = False
    config_file: str = ""

    def to_dict(self) -> dict:
        return {
            "config_file": self.config_file, "quick": self.quick, "seed": self.seed,
            "targets": {k: v.tolist() for k, v in self.targets.items()},
            "moves": [[a, b, f] for a, b, f in self.moves], "window_s": self.window,
            "dt_s": self.dt, "integrator": self.integrator,
            "start_posture_rad": self.start_posture.tolist(), "noise_levels": self.noise_levels,
            "table1_noise": self.noise_levels[0], "eval_trials_per_move": self.eval_trials,
            "train_trials_per_move": self.train_trials, "aac": self.aac, "ctc": self.ctc,
            "error_definition": "integral over the task window of |theta - xi|^2 dt, rad^2 s",
            "energy_definition": "integral of tau'tau dt over flight and window, N^2 m^2 s",
            "ctc_integral": "integral of the error accumulated in the task window only"
            if self.ctc["integral"] == "window" else "integral from t = 0 (paper eq. 32)",
        }


def _num(x: Any, what: str, positive: bool = True) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError):
        raise UserError(f"flash_hogan config: {what} must be a number, got {x!r}") from None
    if not math.isfinite(v) or (positive and v <= 0) or (not positive and v < 0):
        raise UserError(f"flash_hogan config: {what} must be a finite number "
                        f"{'> 0' if positive else '>= 0'}, got {x!r}")
    return v


def _grid(x: Any, what: str) -> list[float]:
    if not isinstance(x, (list, tuple)) or not x:
        raise UserError(f"flash_hogan config: {what} must be a non-empty list of numbers")
    return [_num(v, what, positive=False) for v in x]


def load_settings(path: str | Path | None = None, *, quick: bool = False, seed: int = 0,
                  noise: Sequence[float] | None = None) -> Settings:
    """Read and validate ``config/flash_hogan.yaml`` (or ``path``); UserError on bad content."""
    import yaml

    from aac_ros.paths import config_path

    p = Path(path) if path is not None else config_path("flash_hogan.yaml")
    try:
        doc = yaml.safe_load(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise UserError(f"cannot read experiment config {str(p)!r}: "
                        f"{exc.strerror or exc}") from None
    except yaml.YAMLError as exc:
        raise UserError(f"experiment config {str(p)!r} is not valid YAML: "
                        f"{str(exc).splitlines()[0]}") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("flash_hogan"), dict):
        raise UserError(f"experiment config {str(p)!r}: expected a top-level 'flash_hogan:' "
                        "mapping")
    c = dict(doc["flash_hogan"])
    q = dict(c.get("quick") or {}) if quick else {}
    try:
        z = float(c.get("table_height", -0.25))
        targets = {}
        for name, xy in dict(c["targets"]).items():
            if not isinstance(xy, (list, tuple)) or len(xy) not in (2, 3):
                raise UserError(f"flash_hogan config: target {name!r} must be [x, y] (m)")
            xyz = [float(xy[0]), float(xy[1]), float(xy[2]) if len(xy) == 3 else z]
            targets[str(name)] = np.array(xyz)
        moves = []
        for m in q.get("moves", c["moves"]):
            if not isinstance(m, (list, tuple)) or len(m) != 3:
                raise UserError(f"flash_hogan config: move {m!r} must be [start, end, flight_s]")
            a, b, f = str(m[0]), str(m[1]), _num(m[2], f"flight time of move {m!r}")
            for t in (a, b):
                if t not in targets:
                    raise UserError(f"flash_hogan config: move {m!r} names unknown target {t!r} "
                                    f"(known: {', '.join(targets)})")
            if a == b:
                raise UserError(f"flash_hogan config: move {m!r} starts and ends at the same "
                                "target")
            moves.append((a, b, f))
        if not moves:
            raise UserError("flash_hogan config: no moves")
        aac = dict(c["aac"])
        ctc = dict(c["ctc"])
        for key in ("pareto_q_scales",):
            if key in q:
                aac[key] = q[key]
        for key in ("kp_grid", "kv_grid", "ki_grid", "levels"):
            if key in q:
                ctc[key] = q[key]
        aac_out = {k: _num(aac[k], f"aac.{k}", positive=(k == "q")) for k in
                   ("p_angle", "p_integral", "p_velocity", "q")}
        aac_out["pareto_q_scales"] = [_num(v, "aac.pareto_q_scales")
                                      for v in aac["pareto_q_scales"]]
        aac_out["torque_at_midstep"] = bool(aac.get("torque_at_midstep", True))
        integral = str(ctc.get("integral", "window"))
        if integral not in ("window", "full"):
            raise UserError("flash_hogan config: ctc.integral must be 'window' or 'full', "
                            f"got {integral!r}")
        lim = ctc.get("integral_limit")
        ctc_out = {
            "integral": integral,
            "integral_limit": None if lim is None else _num(lim, "ctc.integral_limit"),
            "max_saturation_fraction": _num(ctc.get("max_saturation_fraction", 0.01),
                                            "ctc.max_saturation_fraction", positive=False),
            "velocity_blowup": _num(ctc.get("velocity_blowup", 50.0), "ctc.velocity_blowup"),
            "kp_grid": _grid(ctc["kp_grid"], "ctc.kp_grid"),
            "kv_grid": _grid(ctc["kv_grid"], "ctc.kv_grid"),
            "ki_grid": _grid(ctc["ki_grid"], "ctc.ki_grid"),
            "levels": int(ctc.get("levels", 1)),
            "start_gains": [_num(v, "ctc.start_gains", positive=False)
                            for v in ctc.get("start_gains", [100.0, 20.0, 0.0])],
            "saturation_sensitivity": [
                None if v is None else _num(v, "ctc.saturation_sensitivity", positive=False)
                for v in q.get("saturation_sensitivity", ctc.get("saturation_sensitivity", []))],
        }
        if len(ctc_out["start_gains"]) != 3:
            raise UserError("flash_hogan config: ctc.start_gains must be [Kp, Kv, Ki]")
        levels = list(noise) if noise else q.get("noise_levels", c["noise_levels"])
        noise_levels = [_num(v, "noise level", positive=False) for v in levels]
        if not noise_levels:
            raise UserError("flash_hogan config: no noise levels")
        settings = Settings(
            targets=targets, moves=moves, window=_num(c.get("window", 0.3), "window"),
            dt=_num(c.get("dt", 1e-3), "dt"), integrator=str(c.get("integrator", "rk4")),
            start_posture=np.array([float(v) for v in c["start_posture"]]),
            noise_levels=noise_levels,
            eval_trials=int(q.get("eval_trials", c.get("eval_trials", 10))),
            train_trials=int(q.get("train_trials", c.get("train_trials", 2))),
            aac=aac_out, ctc=ctc_out, seed=int(seed), quick=quick, config_file=str(p))
    except KeyError as exc:
        raise UserError(f"experiment config {str(p)!r}: missing key {exc.args[0]!r}") from None
    except (TypeError, ValueError) as exc:
        if isinstance(exc, UserError):
            raise
        raise UserError(f"experiment config {str(p)!r}: {exc}") from None
    if settings.eval_trials < 2 or settings.train_trials < 1:
        raise UserError("flash_hogan config: need eval_trials >= 2 and train_trials >= 1")
    return settings


# ============================================================================================
# moves and trials
# ============================================================================================
@dataclass
class Move:
    """One point-to-point move: hand targets, joint start/end, the CTC/MJ joint path."""

    name: str
    start: str
    end: str
    flight: float
    hand_start: np.ndarray
    hand_end: np.ndarray
    q_start: np.ndarray
    q_end: np.ndarray
    mj: Any                        # baselines.JointPath
    steps: int                     # control steps (flight + window) / dt
    k_flight: int                  # first step of the task window
    window_mask: np.ndarray        # (steps,) bool


def prepare_moves(model: Any, s: Settings) -> list[Move]:
    """IK of the start targets, the straight-line minimum-jerk joint path of every move.

    The end angles ξ of a move are the end of its minimum-jerk IK chain, so the three
    controllers share the same joint target (and the hand is within 1e-10 m of the target).
    """
    from aac_ros.core.baselines import hand_line_minimum_jerk
    from aac_ros.core.model import IKError

    if s.start_posture.shape != (model.n,):
        raise UserError(f"flash_hogan config: start_posture has {s.start_posture.size} angles, "
                        f"the model has {model.n} joints")
    moves = []
    for a, b, flight in s.moves:
        try:
            q0 = model.inverse_kinematics(s.targets[a], s.start_posture, tol=1e-10)
            mj = hand_line_minimum_jerk(model, q0, s.targets[a], s.targets[b], flight, s.dt)
        except IKError as exc:
            raise UserError(f"flash_hogan config: move {a}->{b}: {exc}") from None
        steps = int(round((flight + s.window) / s.dt))
        k_flight = int(round(flight / s.dt))
        mask = np.zeros(steps, dtype=bool)
        mask[k_flight:] = True
        moves.append(Move(f"{a}-{b}", a, b, flight, s.targets[a].copy(), s.targets[b].copy(), q0,
                          mj.q[-1].copy(), mj, steps, k_flight, mask))
    return moves


@dataclass
class Trial:
    """Outcome of one simulated trial."""

    controller: str
    move: str
    seed: int
    noise: float
    error: float
    energy: float
    energy_nograv: float
    saturation_fraction: float
    unstable: bool
    hand: np.ndarray | None = None        # (steps+1, 3) or None when not kept
    q: np.ndarray | None = None
    peak_torque: float = math.nan         # max |τ_j| over the trial, N·m
    final_error: float = math.nan         # max_j |θ_j − ξ_j| at the trial's end, rad


def trial_seed(base: int, purpose: str, noise_index: int, move_index: int, trial: int) -> int:
    """Independent, reproducible seed per (purpose, noise level, move, trial)."""
    code = {"eval": 1, "train": 2}[purpose]
    ss = np.random.SeedSequence([int(base), code, noise_index, move_index, trial])
    return int(ss.generate_state(1, dtype=np.uint32)[0])


class TrialRunner:
    """Runs trials of the three controllers on :mod:`aac_ros.core` (no ROS)."""

    def __init__(self, model: Any, s: Settings) -> None:
        from aac_ros.core.model import TorqueMap

        self.model = model
        self.s = s
        # AAC's torque map as in the controller node (parameter torque_at_midstep, default on):
        # rnea at the mid-step state of the ZOH model, docs/math.md; CTC stays eq. 29 at the
        # measured state.
        self.torque_map = TorqueMap(model, midstep_dt=s.dt if s.aac["torque_at_midstep"] else 0.0)
        self._aac_cache: dict[tuple[str, float], Any] = {}
        #: further AAC controllers by name: ``factory(move)`` returns an object whose
        #: ``acceleration(k, q, v)`` gives the commanded acceleration at plan step k (torques
        #: by the same TorqueMap); e.g. the robustness study's offset-free re-planning
        self.aac_variants: dict[str, Any] = {}

    # ---------------------------------------------------------------- controllers
    def ctc_controller(self, kind: str, move: Move, gains: Sequence[float]) -> Any:
        from aac_ros.core.baselines import CTC, Reference

        if kind == "ctc":
            ref = Reference.step(move.q_end, move.flight, self.s.window, self.s.dt)
        else:
            ref = Reference.from_path(move.mj, move.flight, self.s.window, self.s.dt)
        c = self.s.ctc
        return CTC(*gains, ref, self.model, integral=c["integral"],
                   integral_limit=c["integral_limit"])

    def aac_policy(self, move: Move, q_scale: float = 1.0) -> Any:
        """The AAC policy of a move (deterministic: solved once, cached; noise-independent)."""
        key = (move.name, float(q_scale))
        if key not in self._aac_cache:
            self._aac_cache[key] = _aac_policy(self.model, move, self.s, q_scale)
        return self._aac_cache[key]

    # ---------------------------------------------------------------- one trial
    def run(self, controller: str, move: Move, noise: float, seed: int, *,
            gains: Sequence[float] | None = None, q_scale: float = 1.0,
            keep: bool = False, nograv: bool = True,
            sim_options: dict | None = None) -> Trial:
        """Simulate one trial from rest at ``move.q_start``; ``gains`` for CTC kinds.

        ``keep``: keep the joint and hand paths; ``nograv``: also compute the energy without
        gravity (NaN otherwise, saves the gravity evaluations during the gain search);
        ``sim_options``: model mismatch and disturbances of the simulated arm
        (:class:`aac_ros.core.simulate.Simulator` keywords; the controllers keep the model).
        """
        from aac_ros.core.simulate import Simulator

        s, model = self.s, self.model
        n, steps, dt = model.n, move.steps, s.dt
        sim = Simulator(model, dt=dt, integrator=s.integrator, noise_c=noise, seed=seed,
                        q0=move.q_start, v0=np.zeros(n), **(sim_options or {}))
        Q = np.empty((steps + 1, n))
        TAU = np.empty((steps, n))
        vmax = s.ctc["velocity_blowup"]
        if controller == "aac":
            from aac_ros.core.policy import PolicyTracker

            policy, hold_K = self.aac_policy(move, q_scale)
            tracker = PolicyTracker(n, hold_K, dt=dt)
            tracker.set_policy(policy)
            tmap = self.torque_map
            tmap.reset_counts()
            t0, dt_ns = policy.start_ns, int(round(dt * 1e9))

            def tick(k: int, q: np.ndarray, v: np.ndarray) -> np.ndarray:
                return tmap(q, v, tracker.acceleration(t0 + k * dt_ns, q, v))

            counter: Any = tmap
        elif controller in self.aac_variants:
            accel = self.aac_variants[controller](move).acceleration
            tmap = self.torque_map
            tmap.reset_counts()

            def tick(k: int, q: np.ndarray, v: np.ndarray) -> np.ndarray:
                return tmap(q, v, accel(k, q, v))

            counter = tmap
        else:
            ctc = self.ctc_controller(controller, move, gains)
            tick = ctc.step
            counter = ctc
        unstable = False
        try:
            for k in range(steps):
                q = sim.q
                Q[k] = q
                TAU[k] = tick(k, q, sim.v)
                sim.step(TAU[k])
                if k % 25 == 0 and not _sane(sim.v, vmax):
                    unstable = True
                    break
        except FloatingPointError:
            unstable = True
        saturated = counter.saturation_count
        if unstable:
            return Trial(controller, move.name, seed, noise, math.inf, math.inf, math.inf,
                         saturated / (steps * n), True)
        Q[steps] = sim.q
        if not _sane(sim.v, vmax) or not np.all(np.isfinite(Q)):
            return Trial(controller, move.name, seed, noise, math.inf, math.inf, math.inf,
                         saturated / (steps * n), True)
        return self.finish(controller, move, noise, seed, Q, TAU, saturated, keep=keep,
                           nograv=nograv)

    def finish(self, controller: str, move: Move, noise: float, seed: int, Q: np.ndarray,
               TAU: np.ndarray, saturated: int, *, keep: bool, nograv: bool) -> Trial:
        """The measures of a finished trial: ``Q`` (steps+1, n) angles, ``TAU`` (steps, n)
        applied torques, ``saturated`` clipped (tick, joint) pairs."""
        from aac_ros.core import metrics

        model, dt = self.model, self.s.dt
        steps, n = TAU.shape
        err = float(metrics.task_error(Q[:steps], move.q_end, move.window_mask, dt))
        energy = float(metrics.energy(TAU, dt))
        if nograv:
            grav = np.array([model.gravity_torque(q) for q in Q[:steps]])
            e_ng = float(metrics.energy_without_gravity(TAU, grav, dt))
        else:
            e_ng = math.nan
        hand = np.asarray(metrics.hand_path(model, Q)) if keep else None
        return Trial(controller, move.name, seed, noise, err, energy, e_ng,
                     saturated / (steps * n), False, hand, Q if keep else None,
                     peak_torque=float(np.max(np.abs(TAU))),
                     final_error=float(np.max(np.abs(Q[-1] - move.q_end))))


def _sane(v: np.ndarray, vmax: float) -> bool:
    m = float(np.max(np.abs(v)))
    return math.isfinite(m) and m <= vmax


def _aac_policy(model: Any, move: Move, s: Settings, q_scale: float) -> tuple[Any, np.ndarray]:
    """Solve the paper's reach problem for a move; returns ``(Policy, hold_K)``."""
    from aac_ros.core.aac_problem import ReachWeights
    from aac_ros.core.hold import hold_gains
    from aac_ros.core.planning import plan_goal

    a = s.aac
    weights = ReachWeights(p_angle=a["p_angle"], p_integral=a["p_integral"],
                           p_velocity=a["p_velocity"], q=a["q"] * q_scale)
    policy = plan_goal(move.q_end[None, :], [move.flight], move.q_end, dt=s.dt, window=s.window,
                       weights=weights, plan_id=1, start_ns=0).policy
    hold_K = hold_gains(s.dt, weights)
    return policy, hold_K


# ============================================================================================
# progress
# ============================================================================================
class Progress:
    """A plain-text progress bar on stderr (redrawn in place on a terminal, else every 5 %)."""

    def __init__(self, total: int, stream: Any = None, width: int = 30) -> None:
        self.total = max(1, int(total))
        self.done = 0
        self.stream = sys.stderr if stream is None else stream
        self.width = width
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.t0 = time.perf_counter()
        self._last_pct = -5

    def advance(self, n: int = 1, label: str = "") -> None:
        self.done = min(self.total, self.done + n)
        frac = self.done / self.total
        pct = int(100 * frac)
        if not self.tty and pct < self._last_pct + 5 and self.done < self.total:
            return
        self._last_pct = pct
        fill = int(self.width * frac)
        el = time.perf_counter() - self.t0
        eta = el / frac - el if frac > 0 else 0.0
        line = (f"[{'#' * fill}{'.' * (self.width - fill)}] {pct:3d}% "
                f"{el:5.0f}s eta {eta:4.0f}s {label}")
        if self.tty:
            self.stream.write("\r" + line[:110].ljust(110))
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


# ============================================================================================
# the study
# ============================================================================================
def _stats(trials: list[Trial]) -> dict:
    ok = [t for t in trials if not t.unstable]
    arr = lambda name: np.array([getattr(t, name) for t in ok])  # noqa: E731

    def ms(name: str) -> tuple[float, float]:
        x = arr(name)
        if x.size == 0:
            return math.nan, math.nan
        return float(x.mean()), float(x.std(ddof=1)) if x.size > 1 else 0.0

    em, es = ms("error")
    nm, ns = ms("energy")
    gm, gs = ms("energy_nograv")
    return {"error_mean": em, "error_sd": es, "energy_mean": nm, "energy_sd": ns,
            "energy_nograv_mean": gm, "energy_nograv_sd": gs,
            "saturation_fraction_mean": (float(arr("saturation_fraction").mean()) if ok
                                         else math.nan),
            "unstable_trials": len(trials) - len(ok)}


def _resample(y: np.ndarray, k0: int, k1: int, points: int) -> np.ndarray:
    """Samples ``y[k0..k1]`` linearly resampled onto ``points`` equally spaced instants."""
    x = np.arange(k0, k1 + 1)
    xs = np.linspace(k0, k1, points)
    if y.ndim == 1:
        return np.interp(xs, x, y[k0:k1 + 1])
    return np.stack([np.interp(xs, x, y[k0:k1 + 1, j]) for j in range(y.shape[1])], axis=1)


def kinematics(trials: list[Trial], moves: dict[str, Move], dt: float) -> dict:
    """Speed profiles, projections, variability and path deviation of kept trials.

    Returns arrays over normalised flight time τ (NORM_POINTS) and over the task window
    (WINDOW_POINTS), pooled over moves: ``speed`` (trials, τ) hand speed × flight/distance,
    ``proj`` (trials, τ) hand progress along the start–end line (0 → 1), per move the hand
    positions (trials, τ+window, 3), and per-trial max deviation from the straight line (m).
    """
    from aac_ros.core import metrics

    speed, proj, dev = [], [], []
    per_move: dict[str, list[np.ndarray]] = {}
    for t in trials:
        if t.unstable or t.hand is None:
            continue
        m = moves[t.move]
        h = t.hand
        sp = np.asarray(metrics.speed_profile(h, dt), dtype=float)
        if sp.shape[0] == h.shape[0] - 1:   # forward differences
            sp = np.concatenate([sp, sp[-1:]])
        d = m.hand_end - m.hand_start
        dist = float(np.linalg.norm(d))
        u = d / dist
        speed.append(_resample(sp, 0, m.k_flight, NORM_POINTS) * m.flight / dist)
        rel = h - m.hand_start
        proj.append(_resample(rel @ u, 0, m.k_flight, NORM_POINTS) / dist)
        flight_h = rel[: m.k_flight + 1]
        perp = flight_h - np.outer(flight_h @ u, u)
        dev.append(float(np.max(np.linalg.norm(perp, axis=1))))
        both = np.concatenate([_resample(h, 0, m.k_flight, NORM_POINTS),
                               _resample(h, m.k_flight, m.steps, WINDOW_POINTS)[1:]])
        per_move.setdefault(t.move, []).append(both)
    hands = {k: np.array(v) for k, v in per_move.items()}
    # speed of the across-trial mean hand path of each move (the controller's mean movement)
    mean_speed = []
    for name, hs in hands.items():
        m = moves[name]
        mean_h = hs[:, :NORM_POINTS].mean(axis=0)
        dist = float(np.linalg.norm(m.hand_end - m.hand_start))
        sp = np.linalg.norm(np.gradient(mean_h, 1.0 / (NORM_POINTS - 1), axis=0), axis=1) / dist
        mean_speed.append(sp)
    return {"speed": np.array(speed), "proj": np.array(proj), "deviation": np.array(dev),
            "hand": hands, "mean_path_speed": np.array(mean_speed)}


def variability_curve(kin: dict) -> np.ndarray:
    """Hand-position sd across trials, ``sqrt(tr Cov)`` (m), averaged over moves, per instant."""
    curves = [np.sqrt(np.sum(np.var(h, axis=0, ddof=1), axis=1)) for h in kin["hand"].values()
              if h.shape[0] >= 2]
    return np.mean(curves, axis=0)


def shape_claims(kin: dict) -> dict:
    """Peak time (fraction of flight), symmetry, variability ratio and path deviation."""
    tau = np.linspace(0.0, 1.0, NORM_POINTS)
    def peak_symmetry(profile: np.ndarray) -> tuple[float, float]:
        rev = profile[::-1]
        return (float(tau[int(np.argmax(profile))]),
                float(1.0 - np.sum(np.abs(profile - rev)) / np.sum(profile + rev)))

    peak, symmetry = peak_symmetry(kin["speed"].mean(axis=0))
    peak_mp, symmetry_mp = peak_symmetry(kin["mean_path_speed"].mean(axis=0))
    per_trial_peak = float(np.mean(tau[np.argmax(kin["speed"], axis=1)]))
    var = variability_curve(kin)
    mid = float(var[NORM_POINTS // 2])
    end_window = float(np.mean(var[NORM_POINTS:]))
    end_flight = float(var[NORM_POINTS - 1])
    mean_paths = [h.mean(axis=0) for h in kin["hand"].values()]
    return {"peak_time_fraction": peak_mp, "speed_symmetry": symmetry_mp,
            "peak_time_fraction_trial_speed": peak, "speed_symmetry_trial_speed": symmetry,
            "peak_time_fraction_per_trial_mean": per_trial_peak,
            "variability_mid_m": mid, "variability_end_window_m": end_window,
            "variability_end_flight_m": end_flight,
            "variability_ratio_mid_over_end": mid / end_window if end_window > 0 else math.inf,
            "path_max_deviation_mm": float(1e3 * np.mean(kin["deviation"])),
            "_mean_paths": mean_paths}


class Study:
    """Runs the whole study for the settings; ``results`` is what goes into results.json."""

    def __init__(self, model: Any, s: Settings, progress: Progress | None = None,
                 runner: TrialRunner | None = None) -> None:
        self.model = model
        self.s = s
        self.moves = prepare_moves(model, s)
        self.by_name = {m.name: m for m in self.moves}
        self.runner = runner or TrialRunner(model, s)
        self.progress = progress
        self.trials: list[Trial] = []
        self.kin: dict[float, dict[str, dict]] = {}
        self.grid: dict[float, dict[str, Any]] = {}
        self.pareto_aac: dict[float, list[dict]] = {}
        self._train_cache: dict[tuple, Trial] = {}
        self.sensitivity: list[dict] = []

    # ---------------------------------------------------------------- work estimate
    def planned_units(self) -> int:
        c = self.s.ctc
        coarse = len(c["kp_grid"]) * len(c["kv_grid"]) * len(c["ki_grid"]) + 1 + 27 * c["levels"]
        per_level = (2 * coarse * len(self.moves) * self.s.train_trials
                     + 3 * len(self.moves) * self.s.eval_trials
                     + len(self.s.aac["pareto_q_scales"]) * len(self.moves) * self.s.train_trials)
        return per_level * len(self.s.noise_levels)

    def sensitivity_units(self) -> int:
        """Progress units of :meth:`saturation_sensitivity` (Table-I level only)."""
        c = self.s.ctc
        extra = sum(1 for cap in c["saturation_sensitivity"] if cap != c["max_saturation_fraction"])
        coarse = len(c["kp_grid"]) * len(c["kv_grid"]) * len(c["ki_grid"]) + 1 + 27 * c["levels"]
        return 2 * extra * len(self.moves) * (coarse * self.s.train_trials + self.s.eval_trials)

    def _tick(self, n: int, label: str) -> None:
        if self.progress is not None:
            self.progress.advance(n, label)

    # ---------------------------------------------------------------- grid search
    def tune(self, kind: str, noise_index: int, noise: float,
             max_saturation: float | None | str = "config") -> Any:
        """Grid search of ``kind``'s gains on the training seeds; a gain set is rejected when a
        training trial saturates more than ``max_saturation`` of its (tick, joint) pairs
        (default the config's ``ctc.max_saturation_fraction``; None: never). Training trials
        are cached per (kind, noise, gains, move, seed): a re-tune with another cap re-runs
        none of them."""
        from aac_ros.core.baselines import GainResult, grid_search_pid

        s = self.s
        cap = s.ctc["max_saturation_fraction"] if max_saturation == "config" else max_saturation
        per_gain = len(self.moves) * s.train_trials
        seeds = [[trial_seed(s.seed, "train", noise_index, mi, j) for j in range(s.train_trials)]
                 for mi in range(len(self.moves))]
        label = f"tune {LABELS[kind]} c={noise:g}" + ("" if max_saturation == "config" else
                                                      f" (saturation cap {cap})")

        def trial(mi: int, seed: int, gains: tuple) -> Trial:
            key = (kind, noise, gains, mi, seed)
            if key not in self._train_cache:
                self._train_cache[key] = self.runner.run(kind, self.moves[mi], noise, seed,
                                                         gains=gains, nograv=False)
            return self._train_cache[key]

        def evaluate(kp: float, kv: float, ki: float) -> GainResult:
            errs, ens, done = [], [], 0
            for mi in range(len(self.moves)):
                for seed in seeds[mi]:
                    tr = trial(mi, seed, (kp, kv, ki))
                    done += 1
                    reason = ("unstable" if tr.unstable else "saturation"
                              if cap is not None and tr.saturation_fraction > cap else "")
                    if reason:
                        self._tick(per_gain - done + 1, label)
                        return GainResult(kp, kv, ki, math.inf, math.inf, ok=False, reason=reason,
                                          extra={"saturation_fraction": tr.saturation_fraction})
                    errs.append(tr.error)
                    ens.append(tr.energy)
                    self._tick(1, label)
            return GainResult(kp, kv, ki, float(np.mean(errs)), float(np.mean(ens)))

        def skipped(res: GainResult) -> None:
            if res.reason == "routh-hurwitz":
                self._tick(per_gain, label)

        c = s.ctc
        result = grid_search_pid(evaluate, c["kp_grid"], c["kv_grid"], c["ki_grid"],
                                 levels=c["levels"], start=tuple(c["start_gains"]),
                                 progress=skipped)
        # refinement may evaluate fewer than 27 new points (cached): settle the progress estimate
        planned = len(c["kp_grid"]) * len(c["kv_grid"]) * len(c["ki_grid"]) + 1 + 27 * c["levels"]
        missing = planned - len(result.history)
        if missing > 0:
            self._tick(missing * per_gain, label)
        return result

    def saturation_sensitivity(self, noise_index: int, noise: float, grid_hist: dict,
                               level_trials: dict[str, list[Trial]]) -> list[dict]:
        """CTC and CTC/MJ re-tuned with every saturation cap of ``ctc.saturation_sensitivity``
        (None: no cap) and evaluated on the evaluation seeds: gains, error, energy and their
        ratios to AAC's (the same seeds). The config's cap is the study's own result."""
        s = self.s
        aac = _stats(level_trials["aac"])
        rows = []
        for cap in s.ctc["saturation_sensitivity"]:
            row: dict[str, Any] = {"max_saturation_fraction": cap}
            for kind in ("ctc", "ctc_mj"):
                own = cap == s.ctc["max_saturation_fraction"]
                res = grid_hist[kind] if own else self.tune(kind, noise_index, noise,
                                                            max_saturation=cap)
                gains = tuple(res.best.gains)
                if own or gains == tuple(grid_hist[kind].best.gains):
                    trs = level_trials[kind]
                    if not own:
                        self._tick(len(self.moves) * s.eval_trials, "saturation sensitivity")
                else:
                    trs = []
                    for mi, move in enumerate(self.moves):
                        for j in range(s.eval_trials):
                            trs.append(self.runner.run(
                                kind, move, noise, trial_seed(s.seed, "eval", noise_index, mi, j),
                                gains=gains))
                            self._tick(1, f"saturation sensitivity {LABELS[kind]} cap {cap}")
                st = _stats(trs)
                row[kind] = {
                    "gains": dict(zip(("Kp", "Kv", "Ki"), gains)),
                    "error_mean": st["error_mean"], "energy_mean": st["energy_mean"],
                    "saturation_fraction_mean": st["saturation_fraction_mean"],
                    "unstable_trials": st["unstable_trials"],
                    "energy_ratio_over_aac": st["energy_mean"] / aac["energy_mean"],
                    "error_ratio_over_aac": st["error_mean"] / aac["error_mean"],
                    "rejected_for_saturation": sum(1 for r in res.history
                                                   if r.reason == "saturation")}
            rows.append(row)
        return rows

    def window_gains(self) -> dict:
        """The feedback gains of AAC's plan in the task window (paper's weights, q scale 1):
        ``u_j = w1 − Kp θ_j − Ki θ̄_j − Kv θ̇_j`` with ``(Kp, Ki, Kv) = −w2_k[j, (j, n+j, 2n+j)]``
        at every window step of every move, per joint: median and 10/90 % over those steps;
        beside them the steady-state (infinite-horizon) regulator of the same weights and the
        controller's holding regulator (``hold_gains`` with its own weights)."""
        from aac_ros.core.hold import hold_gains

        n = self.model.n
        cols = {"Kp": 0, "Ki": n, "Kv": 2 * n}
        per: dict[str, list[np.ndarray]] = {k: [] for k in cols}
        hold_K = None
        for move in self.moves:
            policy, hold_K = self.runner.aac_policy(move)
            w2 = policy.w2[move.window_mask[:policy.steps]]
            for name, c in cols.items():
                per[name].append(-w2[:, np.arange(n), c + np.arange(n)])
        out: dict[str, Any] = {}
        for stat, f in (("median", np.median), ("p10", lambda a, axis: np.percentile(a, 10, axis)),
                        ("p90", lambda a, axis: np.percentile(a, 90, axis))):
            out[stat] = {name: f(np.concatenate(v), axis=0).tolist() for name, v in per.items()}
        out["steady_state_same_weights"] = dict(zip(("Kp", "Ki", "Kv"), map(float, hold_K)))
        out["holding_regulator"] = dict(zip(("Kp", "Ki", "Kv"),
                                            map(float, hold_gains(self.s.dt))))
        out["definition"] = ("per joint, over the task-window steps of every move: "
                             "Kp, Ki, Kv = -w2_k[j, (j, n+j, 2n+j)] of the solved plan "
                             "(q scale 1); steady_state_same_weights: hold_gains of the "
                             "paper's window weights (infinite horizon); holding_regulator: "
                             "hold_gains with its default weights (HOLD_WEIGHTS: p_integral "
                             "1e6), what the controller holds a posture with")
        return out

    # ---------------------------------------------------------------- run
    def run(self) -> dict:
        s = self.s
        t_start = time.perf_counter()
        levels_out: dict[str, dict] = {}
        for ni, noise in enumerate(s.noise_levels):
            gains: dict[str, Any] = {}
            grid_hist: dict[str, Any] = {}
            for kind in ("ctc", "ctc_mj"):
                res = self.tune(kind, ni, noise)
                gains[kind] = res.best.gains
                grid_hist[kind] = res
            self.grid[noise] = grid_hist
            # evaluation: the same seeds for every controller
            level_trials: dict[str, list[Trial]] = {k: [] for k in CONTROLLERS}
            for mi, move in enumerate(self.moves):
                for j in range(s.eval_trials):
                    seed = trial_seed(s.seed, "eval", ni, mi, j)
                    for kind in CONTROLLERS:
                        tr = self.runner.run(kind, move, noise, seed,
                                             gains=gains.get(kind), keep=True)
                        level_trials[kind].append(tr)
                        self._tick(1, f"evaluate c={noise:g} {move.name}")
            # AAC over the q scale (Pareto), on the training seeds
            pts = []
            for scale in s.aac["pareto_q_scales"]:
                errs, ens = [], []
                for mi, move in enumerate(self.moves):
                    for j in range(s.train_trials):
                        tr = self.runner.run("aac", move, noise,
                                             trial_seed(s.seed, "train", ni, mi, j), q_scale=scale,
                                             nograv=False)
                        if not tr.unstable:
                            errs.append(tr.error)
                            ens.append(tr.energy)
                        self._tick(1, f"AAC Pareto c={noise:g} q×{scale:g}")
                pts.append({"q_scale": scale, "error": float(np.mean(errs)) if errs else math.nan,
                            "energy": float(np.mean(ens)) if ens else math.nan,
                            "trials": len(errs)})
            self.pareto_aac[noise] = pts
            # statistics and claims
            ctrl_out = {}
            self.kin[noise] = {}
            for kind in CONTROLLERS:
                trs = level_trials[kind]
                self.trials.extend(trs)
                st = _stats(trs)
                st["moves"] = [m.name for m in self.moves]
                st["trials"] = len(trs)
                if kind == "aac":
                    st["gains"] = {"p_angle": s.aac["p_angle"], "p_integral": s.aac["p_integral"],
                                   "p_velocity": s.aac["p_velocity"], "q": s.aac["q"]}
                else:
                    kp, kv, ki = gains[kind]
                    st["gains"] = {"Kp": kp, "Kv": kv, "Ki": ki}
                    st["grid_search"] = grid_hist[kind].to_dict()
                st["per_move"] = {m.name: {k: v for k, v in _stats(
                    [t for t in trs if t.move == m.name]).items() if k in
                    ("error_mean", "error_sd", "energy_mean", "energy_sd")} for m in self.moves}
                kin = kinematics(trs, self.by_name, s.dt)
                self.kin[noise][kind] = kin
                sc = shape_claims(kin)
                sc.pop("_mean_paths")
                st["shape"] = sc
                ctrl_out[kind] = st
            levels_out[f"{noise:g}"] = {"noise_c": noise, "controllers": ctrl_out,
                                        "claims": claims(ctrl_out, pts, {
                                            k: (grid_hist[k].best.error, grid_hist[k].best.energy)
                                            for k in ("ctc", "ctc_mj")}, {
                                            k: [(r.error, r.energy) for r in grid_hist[k].history
                                                if r.ok and math.isfinite(r.error)]
                                            for k in ("ctc", "ctc_mj")}),
                                        "claims_ci": claim_intervals(level_trials, s.seed),
                                        "pareto_aac": pts,
                                        "pareto_aac_envelope": pareto_envelope(pts)}
            if ni == 0:
                self.sensitivity = self.saturation_sensitivity(ni, noise, grid_hist, level_trials)
        main_key = f"{s.noise_levels[0]:g}"
        return {
            "controllers": levels_out[main_key]["controllers"],
            "claims": levels_out[main_key]["claims"],
            "saturation_sensitivity": self.sensitivity,
            "aac_window_gains": self.window_gains(),
            "table1_noise_c": s.noise_levels[0],
            "by_noise": levels_out,
            "settings": s.to_dict(),
            "versions": versions(),
            "runtime_s": time.perf_counter() - t_start,
        }


#: Claims on ratios of mean measures, tested with a bootstrap interval: (name, numerator
#: controller, denominator controller, measure, threshold: the claim is ratio > threshold).
RATIO_CLAIMS = (
    ("aac_less_energy_than_ctc", "ctc", "aac", "energy", 1.0),
    ("aac_less_energy_than_ctc_mj", "ctc_mj", "aac", "energy", 1.0),
    ("aac_less_error_than_ctc", "ctc", "aac", "error", 1.0),
    ("aac_less_error_than_ctc_mj", "ctc_mj", "aac", "error", 1.0),
    ("aac_error_within_2x_of_ctc_mj", "ctc_mj", "aac", "error", 0.5),
)


def claim_intervals(trials: dict[str, list[Trial]], seed: int = 0, n: int = 2000) -> dict:
    """Each :data:`RATIO_CLAIMS` ratio of means with a 95 % bootstrap interval over the
    evaluation units (move, seed) — resampled together for every controller, since they share
    the seeds — and a verdict: "holds" (the interval lies above the threshold), "does not
    hold" (below it) or "undetermined" (it straddles it)."""
    keys = sorted({(t.move, t.seed) for t in trials["aac"]})
    index = {k: i for i, k in enumerate(keys)}
    values: dict[tuple[str, str], np.ndarray] = {}
    for kind, trs in trials.items():
        for measure in ("energy", "error"):
            v = np.full(len(keys), np.nan)
            for t in trs:
                if not t.unstable:
                    v[index[(t.move, t.seed)]] = getattr(t, measure)
            values[(kind, measure)] = v
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, len(keys), size=(n, len(keys)))
    out: dict[str, Any] = {}
    for name, num, den, measure, threshold in RATIO_CLAIMS:
        a, b = values[(num, measure)], values[(den, measure)]
        ratio = float(np.nanmean(a) / np.nanmean(b))
        boot = np.nanmean(a[picks], axis=1) / np.nanmean(b[picks], axis=1)
        lo, hi = (float(x) for x in np.nanpercentile(boot, [2.5, 97.5]))
        verdict = ("holds" if lo > threshold else "does not hold" if hi < threshold
                   else "undetermined")
        out[name] = {"ratio": f"{measure} {LABELS[num]} / {LABELS[den]}", "value": ratio,
                     "ci95": [lo, hi], "threshold": threshold, "verdict": verdict}
    return out


def pareto_envelope(front: list[dict]) -> list[dict]:
    """The non-dominated points of the AAC front (over the q scale): those no other point
    matches or beats on both energy and error. Sorted by energy, their errors strictly fall
    (the monotone envelope; the q-scale front itself can double back: a stiffer AAC that
    saturates uses more energy for more error)."""
    pts = sorted((p for p in front if math.isfinite(p["error"]) and math.isfinite(p["energy"])
                  and p["error"] > 0), key=lambda p: (p["energy"], p["error"]))
    out: list[dict] = []
    for p in pts:
        if not out or p["error"] < out[-1]["error"]:
            out.append(p)
    return out


def front_energy_at(front: list[dict], error: float) -> float | None:
    """Energy of the AAC front's monotone envelope (:func:`pareto_envelope`) at a given task
    error, log-log interpolated; None when ``error`` is outside the envelope's range."""
    pts = sorted((p["error"], p["energy"]) for p in pareto_envelope(front))
    if not pts or not math.isfinite(error) or error < pts[0][0] or error > pts[-1][0]:
        return None
    le = np.log([p[0] for p in pts])
    ln = np.log([p[1] for p in pts])
    return float(np.exp(np.interp(math.log(error), le, ln)))


def front_dominance(front: list[dict], points: list[tuple[float, float]]) -> dict:
    """How many (error, energy) gain-grid points the AAC front (its monotone envelope) beats on
    energy at equal error.

    Only points whose error lies inside the front's error range count (``compared``);
    ``dominated`` of them need more energy than the front at their error.
    """
    compared = dominated = 0
    for err, en in points:
        a = front_energy_at(front, err)
        if a is None:
            continue
        compared += 1
        dominated += int(a < en)
    return {"compared": compared, "dominated": dominated,
            "fraction": dominated / compared if compared else None}


def claims(ctrl: dict, front: list[dict] | None = None,
           tuned: dict[str, tuple[float, float]] | None = None,
           grids: dict[str, list[tuple[float, float]]] | None = None) -> dict:
    """The paper's claims as measured values and booleans (see docs/experiment.md).

    ``front``: the AAC points over the q scale (training seeds); ``tuned``: per CTC kind the
    (error, energy) of its chosen gains on the same training seeds — for the comparison of
    energies at equal error.
    """
    e = {k: ctrl[k]["error_mean"] for k in CONTROLLERS}
    en = {k: ctrl[k]["energy_mean"] for k in CONTROLLERS}
    eg = {k: ctrl[k]["energy_nograv_mean"] for k in CONTROLLERS}
    sh = {k: ctrl[k]["shape"] for k in CONTROLLERS}
    out: dict[str, Any] = {
        "energy_ratio_ctc_over_aac": en["ctc"] / en["aac"],
        "energy_ratio_ctc_mj_over_aac": en["ctc_mj"] / en["aac"],
        "energy_nograv_ratio_ctc_over_aac": eg["ctc"] / eg["aac"],
        "energy_nograv_ratio_ctc_mj_over_aac": eg["ctc_mj"] / eg["aac"],
        "error_ratio_ctc_over_aac": e["ctc"] / e["aac"],
        "error_ratio_ctc_mj_over_aac": e["ctc_mj"] / e["aac"],
        "paper": {
            "energy_ratio_ctc_over_aac": PAPER["energy"]["ctc"] / PAPER["energy"]["aac"],
            "energy_ratio_ctc_mj_over_aac": PAPER["energy"]["ctc_mj"] / PAPER["energy"]["aac"],
            "error_ratio_ctc_over_aac": PAPER["error"]["ctc"] / PAPER["error"]["aac"],
            "error_ratio_ctc_mj_over_aac": PAPER["error"]["ctc_mj"] / PAPER["error"]["aac"],
        },
        "peak_time_fraction": {k: sh[k]["peak_time_fraction"] for k in CONTROLLERS},
        "speed_symmetry": {k: sh[k]["speed_symmetry"] for k in CONTROLLERS},
        "peak_time_fraction_trial_speed": {k: sh[k]["peak_time_fraction_trial_speed"]
                                           for k in CONTROLLERS},
        "speed_symmetry_trial_speed": {k: sh[k]["speed_symmetry_trial_speed"] for k in CONTROLLERS},
        "variability_ratio_mid_over_end": {k: sh[k]["variability_ratio_mid_over_end"]
                                           for k in CONTROLLERS},
        "path_max_deviation_mm": {k: sh[k]["path_max_deviation_mm"] for k in CONTROLLERS},
    }
    for kind in ("ctc", "ctc_mj"):
        if front is None or tuned is None or kind not in tuned:
            continue
        t_err, t_en = tuned[kind]
        a_en = front_energy_at(front, t_err)
        out[f"aac_front_energy_at_{kind}_error"] = a_en
        out[f"energy_ratio_{kind}_over_aac_at_equal_error"] = (
            None if a_en is None else t_en / a_en)
        out[f"aac_less_energy_at_equal_error_than_{kind}"] = (
            None if a_en is None else bool(a_en < t_en))
    for kind, pts in (grids or {}).items():
        if front is not None:
            out[f"aac_front_dominates_{kind}_grid"] = front_dominance(front, pts)
    out["aac_less_energy_than_ctc"] = bool(en["aac"] < en["ctc"])
    out["aac_less_energy_than_ctc_mj"] = bool(en["aac"] < en["ctc_mj"])
    out["aac_lowest_error"] = bool(e["aac"] <= min(e["ctc"], e["ctc_mj"]))
    out["aac_error_within_2x_of_best_ctc"] = bool(e["aac"] <= 2.0 * min(e["ctc"], e["ctc_mj"]))
    out["aac_bell_shaped"] = bool(0.4 <= sh["aac"]["peak_time_fraction"] <= 0.6
                                  and sh["aac"]["speed_symmetry"] >= 0.8)
    out["ctc_peaks_early"] = bool(sh["ctc"]["peak_time_fraction"] < 0.4)
    out["aac_minimum_intervention"] = bool(sh["aac"]["variability_ratio_mid_over_end"] > 1.0)
    out["definitions"] = {
        "peak_time_fraction": "argmax over normalised flight time of the speed of the mean "
                              "hand path (mean over the trials of a move, then speed, then "
                              "averaged over moves)",
        "speed_symmetry": "1 - sum|s(tau) - s(1-tau)| / sum(s(tau) + s(1-tau)) of that "
                          "profile (1 = symmetric)",
        "peak_time_fraction_trial_speed": "the same for the mean of the per-trial hand speeds "
                                          "(includes the noise-driven speed)",
        "aac_bell_shaped": "peak in [0.4, 0.6] and symmetry >= 0.8",
        "ctc_peaks_early": "CTC peak before 0.4 of the flight",
        "variability_ratio_mid_over_end": "sd of hand position across trials at mid-flight over "
                                          "its mean in the task window (sqrt(trace cov), moves "
                                          "averaged)",
        "path_max_deviation_mm": "max distance of the hand from the straight start-end line "
                                 "during the flight, mean over trials",
        "energy_ratio_X_over_aac_at_equal_error": "energy of X's tuned gains over the energy of "
                                                  "the AAC q-scale front (log-log interpolated) "
                                                  "at X's error, training seeds; null if X's "
                                                  "error is outside the front",
        "aac_front_dominates_X_grid": "of X's feasible gain-grid points whose error lies in "
                                      "the AAC front's range, how many need more energy than "
                                      "the front at the same error",
    }
    return out


def versions() -> dict:
    import matplotlib
    import pinocchio
    import scipy

    import aac_ros

    out = {"python": platform.python_version(), "numpy": np.__version__, "scipy": scipy.__version__,
           "pinocchio": pinocchio.__version__, "matplotlib": matplotlib.__version__,
           "aac_ros": aac_ros.__version__, "platform": platform.platform()}
    try:
        out["git_commit"] = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=Path(__file__).resolve().parent,
            capture_output=True, text=True, timeout=5).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        out["git_commit"] = None
    return out


# ============================================================================================
# outputs
# ============================================================================================
def _json_default(o: Any) -> Any:
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.bool_,)):
        return bool(o)
    raise TypeError(type(o))


def _clean(o: Any) -> Any:
    """Replace non-finite floats by None (valid JSON)."""
    if isinstance(o, dict):
        return {k: _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o


def write_json(results: dict, path: Path) -> None:
    path.write_text(json.dumps(_clean(json.loads(json.dumps(results, default=_json_default,
                                                             allow_nan=True))),
                               indent=1, allow_nan=False) + "\n")


def write_csv(trials: list[Trial], path: Path) -> None:
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["noise_c", "controller", "move", "seed", "error_rad2s", "energy",
                    "energy_nograv", "saturation_fraction", "unstable"])
        for t in trials:
            w.writerow([f"{t.noise:g}", t.controller, t.move, t.seed, f"{t.error:.6g}",
                        f"{t.energy:.6g}", f"{t.energy_nograv:.6g}",
                        f"{t.saturation_fraction:.4g}", int(t.unstable)])


def _pm(m: float, sd: float, fmt: str = ".3g") -> str:
    return f"{m:{fmt}} ± {sd:{fmt}}"


def _ratio_cell(x: float | None) -> str:
    return "n/a (error outside the AAC front)" if x is None else f"{x:.3g}"


def table1(results: dict) -> str:
    """Markdown: the paper's Table I layout with its numbers beside ours, per noise level."""
    lines = ["# Table I — task error and energy", "",
             "Paper: CTC / CTC-MJ / AAC from the paper's Table I (error scale not stated there; "
             "energy in J/Ω). Ours: mean ± sd over moves × evaluation seeds; error "
             "φ = ∫_window |θ − ξ|² dt in rad²·s, energy ∫τ'τ dt in N²·m²·s. Table I proper is "
             f"the paper's noise level c = {results['table1_noise_c']:g}; other levels follow.", ""]
    for key, lev in results["by_noise"].items():
        c = lev["controllers"]
        cl = lev["claims"]
        tag = " (Table I, the paper's level)" if float(key) == results["table1_noise_c"] else ""
        lines += [f"## Noise c = {key}{tag}", "",
                  "| | CTC | CTC/MJ | AAC |", "|---|---|---|---|",
                  f"| Error, paper | {PAPER['error']['ctc']:.0f} | "
                  f"{PAPER['error']['ctc_mj']:.0f} | {PAPER['error']['aac']:.0f} |",
                  "| Error, ours (rad²·s) | " + " | ".join(
                      _pm(c[k]["error_mean"], c[k]["error_sd"]) for k in CONTROLLERS) + " |",
                  "| Error × 2e5 (scaled by the cost's p on angles), ours | " + " | ".join(
                      f"{c[k]['error_mean'] * 2e5:.3g}" for k in CONTROLLERS) + " |",
                  f"| Energy, paper | {PAPER['energy']['ctc']:.0f} | "
                  f"{PAPER['energy']['ctc_mj']:.0f} | {PAPER['energy']['aac']:.0f} |",
                  "| Energy ∫τ'τ dt, ours | " + " | ".join(
                      _pm(c[k]["energy_mean"], c[k]["energy_sd"]) for k in CONTROLLERS) + " |",
                  "| Energy without gravity ∫\\|τ−g\\|² dt, ours | " + " | ".join(
                      _pm(c[k]["energy_nograv_mean"], c[k]["energy_nograv_sd"])
                      for k in CONTROLLERS) + " |",
                  "| Error / AAC error: paper | "
                  f"{cl['paper']['error_ratio_ctc_over_aac']:.2f} | "
                  f"{cl['paper']['error_ratio_ctc_mj_over_aac']:.2f} | 1 |",
                  f"| Error / AAC error: ours | {cl['error_ratio_ctc_over_aac']:.3g} | "
                  f"{cl['error_ratio_ctc_mj_over_aac']:.3g} | 1 |",
                  "| Energy / AAC energy: paper | "
                  f"{cl['paper']['energy_ratio_ctc_over_aac']:.1f} | "
                  f"{cl['paper']['energy_ratio_ctc_mj_over_aac']:.1f} | 1 |",
                  f"| Energy / AAC energy: ours | {cl['energy_ratio_ctc_over_aac']:.3g} | "
                  f"{cl['energy_ratio_ctc_mj_over_aac']:.3g} | 1 |",
                  "| Energy / AAC-front energy at the same error (training seeds), ours | "
                  + " | ".join(_ratio_cell(cl.get(f"energy_ratio_{k}_over_aac_at_equal_error"))
                               for k in ("ctc", "ctc_mj")) + " | 1 |",
                  "| Gains | " + " | ".join(
                      "Kp {Kp:.3g}, Kv {Kv:.3g}, Ki {Ki:.3g}".format(**c[k]["gains"])
                      for k in ("ctc", "ctc_mj")) + " | p {p_angle:.3g}/{p_integral:.3g}/"
                  "{p_velocity:.3g}, q = {q:g}·I |".format(**c["aac"]["gains"])
                  if "Kp" in c["ctc"]["gains"] else "",
                  f"| Trials | {c['ctc']['trials']} | {c['ctc_mj']['trials']} | "
                  f"{c['aac']['trials']} |",
                  ""]
    if "aac_window_gains" in results:
        lines += ["## AAC's gains in the task window", "", window_gains_text(results), ""]
    if results.get("saturation_sensitivity"):
        lines += [f"## Saturation cap of the gain search (c = {results['table1_noise_c']:g})", "",
                  "CTC and CTC/MJ re-tuned with the cap on saturated (tick, joint) pairs "
                  "(`ctc.max_saturation_fraction`) varied; evaluation seeds, ratios to AAC.", "",
                  sensitivity_table(results)]
    return "\n".join(lines) + "\n"


def _joints_same(values: list[float]) -> str:
    """``"520"`` when every joint has the same value (to 3 digits), else ``"a–b"``."""
    lo, hi = f"{min(values):.3g}", f"{max(values):.3g}"
    return lo if lo == hi else f"{lo}–{hi}"


def window_gains_text(results: dict) -> str:
    """One sentence (for docs/experiment.md and table1.md) on AAC's gains in the task window,
    from ``results["aac_window_gains"]``."""
    g = results["aac_window_gains"]
    med, lo, hi = g["median"], g["p10"], g["p90"]
    parts = [f"{k} {_joints_same(med[k])} ({_joints_same(lo[k])} … {_joints_same(hi[k])})"
             for k in ("Kp", "Kv", "Ki")]

    def gains(d: dict) -> str:
        return f"Kp {d['Kp']:.3g}, Kv {d['Kv']:.3g}, Ki {d['Ki']:.3g}"

    return ("In the task window AAC's plan has the feedback gains " + ", ".join(parts)
            + " (median, and 10–90 % in brackets, over the window steps of all moves; "
            "the same on every joint). The steady-state regulator of the same weights would "
            f"have {gains(g['steady_state_same_weights'])}; the regulator the controller holds "
            f"a posture with after a plan (`hold_gains`, p_integral 10⁶) has "
            f"{gains(g['holding_regulator'])}.")


def sensitivity_table(results: dict) -> str:
    """Markdown rows of ``results["saturation_sensitivity"]``: the Table-I level re-tuned with
    other saturation caps."""
    rows = results.get("saturation_sensitivity") or []
    if not rows:
        return ""

    def cap_cell(c: float | None) -> str:
        return "none" if c is None else f"{100 * c:g} %"

    lines = ["| saturation cap | CTC gains Kp, Kv, Ki | CTC energy / AAC | CTC error / AAC "
             "| CTC/MJ gains Kp, Kv, Ki | CTC/MJ energy / AAC | CTC/MJ error / AAC |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        cells = [cap_cell(r["max_saturation_fraction"])]
        for kind in ("ctc", "ctc_mj"):
            k = r[kind]
            cells += ["{Kp:.3g}, {Kv:.3g}, {Ki:.3g}".format(**k["gains"]),
                      f"{k['energy_ratio_over_aac']:.3g}", f"{k['error_ratio_over_aac']:.3g}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _save(plt: Any, fig: Any, path: Path) -> list[str]:
    """Write a figure as a small PNG (80 dpi) and close it; returns ``[file name]``."""
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return [path.name]


def _level_panels(plt: Any, levels: int, height: float) -> tuple[Any, Any]:
    """One panel per noise level, side by side."""
    return plt.subplots(1, levels, figsize=(5 * levels, height), squeeze=False)


def _fig1(plt: Any, study: "Study", noise: float, tau: np.ndarray, mj_speed: np.ndarray,
          path: Path) -> list[str]:
    """Fig. 1: progress along the start-end line and normalised hand speed, per controller."""
    kin = study.kin[noise]
    fig, axes = plt.subplots(2, 3, figsize=(10, 5.2), sharex=True, sharey="row")
    for j, kind in enumerate(CONTROLLERS):
        k = kin[kind]
        for row, (data, ylabel) in enumerate([(k["proj"], "progress along line"),
                                              (k["speed"], "speed × T / D")]):
            ax = axes[row, j]
            for y in data[: min(15, len(data))]:
                ax.plot(tau, y, color=COLORS[kind], alpha=0.25, lw=0.7)
            ax.plot(tau, data.mean(axis=0), color="k", lw=1.5, label="mean of trials")
            if row == 1:
                ax.plot(tau, k["mean_path_speed"].mean(axis=0), color="m", lw=1.5,
                        label="speed of mean path")
                ax.plot(tau, mj_speed, "--", color="gray", lw=1.2, label="minimum jerk")
                ax.set_xlabel("normalised flight time")
            if j == 0:
                ax.set_ylabel(ylabel)
            if row == 0:
                ax.set_title(LABELS[kind])
    axes[1, 0].legend(fontsize=7, loc="upper right")
    fig.suptitle(f"Hand progress and speed, all moves, 15 sample trials (c = {noise:g})",
                 fontsize=10)
    return _save(plt, fig, path)


def _fig2(plt: Any, study: "Study", noise: float, path: Path) -> list[str]:
    """Fig. 2: three sample T2→T6 hand paths per controller in the horizontal plane."""
    s = study.s
    kin = study.kin[noise]
    name = "T2-T6" if "T2-T6" in study.by_name else study.moves[-1].name
    move = study.by_name[name]
    pts = [xyz[:2] for xyz in s.targets.values()]
    for kind in CONTROLLERS:
        hands = kin[kind]["hand"].get(name)
        if hands is not None:
            pts += [p[:2] for h in hands[:3] for p in h]
    pts = np.array(pts)
    lo, hi = pts.min(axis=0) - 0.03, pts.max(axis=0) + 0.03
    aspect = (hi[0] - lo[0]) / (hi[1] - lo[1])
    fig, axes = plt.subplots(1, 3, figsize=(10, min(6.0, 1.3 + 3.0 * aspect)))
    for j, kind in enumerate(CONTROLLERS):
        ax = axes[j]
        hands = kin[kind]["hand"].get(name)
        if hands is not None:
            for h in hands[:3]:
                ax.plot(h[:, 1], h[:, 0], color=COLORS[kind], lw=1.0)
        ax.plot([move.hand_start[1], move.hand_end[1]], [move.hand_start[0], move.hand_end[0]],
                "--", color="gray", lw=0.8)
        for tn, xyz in s.targets.items():
            ax.plot(xyz[1], xyz[0], "ko", ms=3)
            ax.annotate(tn, (xyz[1], xyz[0]), fontsize=7, xytext=(3, 3), textcoords="offset points")
        ax.set_title(f"{LABELS[kind]}: {name.replace('-', '→')}")
        ax.set_xlabel("y (m, left +)")
        ax.set_xlim(hi[1], lo[1])          # left (+y) on the left, as seen from above
        ax.set_ylim(lo[0], hi[0])
        ax.set_aspect("equal", adjustable="box")
    axes[0].set_ylabel("x (m, forward)")
    fig.suptitle(f"Three sample hand paths, hand plane seen from above (c = {noise:g})",
                 fontsize=10)
    return _save(plt, fig, path)


def figures(study: Study, out: Path) -> list[str]:
    """Write the four PNG figures for the Table-I noise level (and Pareto for every level)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = study.s
    tau = np.linspace(0.0, 1.0, NORM_POINTS)
    mj_speed = 30.0 * tau**2 * (1 - tau) ** 2
    written = []
    for li, noise in enumerate(s.noise_levels):
        suffix = "" if li == 0 else f"_c{noise:g}"
        written += _fig1(plt, study, noise, tau, mj_speed, out / f"fig1_speed_profiles{suffix}.png")
        written += _fig2(plt, study, noise, out / f"fig2_paths_T2_T6{suffix}.png")

    # variability through normalised time
    fig, axes = _level_panels(plt, len(s.noise_levels), 3.6)
    x = np.concatenate([tau, 1.0 + np.linspace(0, 1 / 3, WINDOW_POINTS)[1:]])
    for i, c in enumerate(s.noise_levels):
        ax = axes[0, i]
        for kind in CONTROLLERS:
            ax.plot(x, 1e3 * variability_curve(study.kin[c][kind]), color=COLORS[kind],
                    label=LABELS[kind])
        ax.axvline(1.0, color="gray", lw=0.8, ls=":")
        ax.set_xlabel("normalised time (flight 0–1, task window 1–1.33)")
        ax.set_ylabel("hand sd across trials (mm)")
        ax.set_title(f"c = {c:g}")
        ax.legend(fontsize=8)
    written += _save(plt, fig, out / "variability.png")

    # Pareto: error vs energy
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    fig, axes = _level_panels(plt, len(s.noise_levels), 4.4)
    for i, c in enumerate(s.noise_levels):
        ax = axes[0, i]
        for kind in ("ctc", "ctc_mj"):
            hist = [r for r in study.grid[c][kind].history if r.ok and math.isfinite(r.error)]
            if hist:
                ax.scatter([r.energy for r in hist], [r.error for r in hist], s=12,
                           color=COLORS[kind], alpha=0.6, label=f"{LABELS[kind]} gain grid")
                b = study.grid[c][kind].best
                ax.scatter([b.energy], [b.error], s=70, marker="*", color=COLORS[kind],
                           edgecolor="k", label=f"{LABELS[kind]} chosen: Kp {b.Kp:.3g}, "
                           f"Kv {b.Kv:.3g}, Ki {b.Ki:.3g}")
        pts = [p for p in study.pareto_aac[c] if math.isfinite(p["error"])]
        env = pareto_envelope(pts)
        ax.scatter([p["energy"] for p in pts], [p["error"] for p in pts], s=22,
                   facecolors="none", edgecolors=COLORS["aac"], label="AAC, q scale (all)")
        ax.plot([p["energy"] for p in env], [p["error"] for p in env], "o-", color=COLORS["aac"],
                label="AAC front (non-dominated)")
        for p in pts:
            ax.annotate(f"{p['q_scale']:g}", (p["energy"], p["error"]), fontsize=6,
                        xytext=(3, 3), textcoords="offset points")
        ax.set_xscale("log")
        ax.set_yscale("log")
        # energy: labels at 1, 2, 5 × 10^k only (matplotlib's minor labels overlapped)
        ax.xaxis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
        ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _pos: f"{x:g}"))
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.yaxis.set_minor_formatter(NullFormatter())
        ax.tick_params(axis="x", labelrotation=30)
        ax.set_xlabel("energy ∫τ'τ dt (training trials)")
        ax.set_ylabel("task error (rad²·s)")
        ax.set_title(f"c = {c:g}")
        ax.legend(fontsize=6, loc="best")
    written += _save(plt, fig, out / "pareto.png")
    return written


# ============================================================================================
# CLI
# ============================================================================================
class _ArgParser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2 via UserError (cli.py)
        raise UserError(message)


def _parser() -> argparse.ArgumentParser:
    p = _ArgParser(prog="aac-ros experiment flash-hogan",
                                description="The paper's study: Table I, figures, Pareto fronts.")
    p.add_argument("--out", required=True, help="output directory (created)")
    p.add_argument("--quick", action="store_true",
                   help="smoke run: two moves, few trials, a coarse grid (the 'quick' block)")
    p.add_argument("--seed", type=int, default=0, help="base seed (default 0)")
    p.add_argument("--noise", default=None,
                   help="noise level(s) c, comma-separated; the first is Table I's "
                        "(default: the config's, 10 then 1)")
    p.add_argument("--config", default=None,
                   help="experiment YAML (default config/flash_hogan.yaml)")
    p.add_argument("--through-ros", action="store_true",
                   help="run the evaluation trials through the node stack (sim_arm, planner, "
                        "controller processes) in lockstep")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``aac-ros experiment flash-hogan``; returns the exit code."""
    args = _parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    noise = None
    if args.noise is not None:
        try:
            noise = [float(x) for x in str(args.noise).split(",") if x.strip()]
        except ValueError:
            raise UserError(f"--noise: expected comma-separated numbers, "
                            f"got {args.noise!r}") from None
        if not noise or any(not math.isfinite(c) or c < 0 for c in noise):
            raise UserError(f"--noise: levels must be finite numbers >= 0, got {args.noise!r}")
    settings = load_settings(args.config, quick=args.quick, seed=args.seed, noise=noise)
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"--out {str(out)!r}: cannot create directory: "
                        f"{exc.strerror or exc}") from None

    from aac_ros.core.model import ArmModel

    model = ArmModel.default()
    runner = None
    if args.through_ros:
        from aac_ros.experiments import through_ros

        runner = through_ros.make_runner(model, settings, TrialRunner(model, settings))
    t0 = time.perf_counter()
    try:
        study = Study(model, settings, runner=runner)
        progress = Progress(study.planned_units() + study.sensitivity_units())
        study.progress = progress
        try:
            results = study.run()
        except RuntimeError as exc:
            if runner is None:
                raise
            raise UserError(str(exc)) from None     # a node-stack failure, said in one line
        finally:
            progress.close()
    finally:
        if runner is not None:
            runner.close()
    results["settings"]["through_ros"] = bool(args.through_ros)
    if runner is not None:
        results["settings"]["trials_through_ros"] = runner.trials_through_ros
        results["settings"]["through_ros_retries"] = runner.retries
    write_json(results, out / "results.json")
    (out / "table1.md").write_text(table1(results))
    write_csv(study.trials, out / "trials.csv")
    figs = figures(study, out)
    results["runtime_s"] = time.perf_counter() - t0
    write_json(results, out / "results.json")
    cl = results["claims"]
    c = results["controllers"]
    print(f"flash-hogan: {len(study.trials)} evaluation trials in {results['runtime_s']:.0f} s; "
          f"c = {settings.noise_levels[0]:g}: error CTC {c['ctc']['error_mean']:.3g}, "
          f"CTC/MJ {c['ctc_mj']['error_mean']:.3g}, AAC {c['aac']['error_mean']:.3g}; "
          f"energy CTC/AAC {cl['energy_ratio_ctc_over_aac']:.3g}, "
          f"CTC_MJ/AAC {cl['energy_ratio_ctc_mj_over_aac']:.3g}; wrote {out}/"
          f"{{results.json, table1.md, trials.csv, {', '.join(figs)}}}")
    for key, level in results["by_noise"].items():
        for name, cl in level.get("claims_ci", {}).items():
            print(f"flash-hogan: c = {key}: {name}: {cl['ratio']} = {cl['value']:.3g} "
                  f"[{cl['ci95'][0]:.3g}, {cl['ci95'][1]:.3g}] vs {cl['threshold']:g}: "
                  f"{cl['verdict']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
