r"""Offset-free re-planning of an AAC plan: the plan re-run with an estimated disturbance.

An exact re-plan from the measured state with the nominal model returns the tail of the plan
bit for bit (:func:`aac_ros.core.riccati.replan`: the affine law is already optimal from every
state), so re-planning can only help when the re-plan *learns* something. As offset-free MPC
does, :class:`OffsetFreeReplanner` learns a constant acceleration disturbance ``d`` (per joint)
from the measured states and re-plans the remaining steps with it in the model.

**The model with a disturbance.** The planner's ZOH model of every joint is
``x_{k+1} = A_k x_k + B_k u_k + D_k k_k`` (``x = [θ, θ̄, θ̇]``; ``zoh_joint``).
The arm instead accelerates by ``u + d``; a ``d`` held over the step adds ``B_k d``, i.e. the
drift of the velocity row::

    k'_k = k_k + [0, 0, d]   (per joint)  ⇒  D_k k'_k = D_k k_k + B_k d,
    B_k d = [h²/2·d, σ_k h³/6·d, h·d]   (angle, integral, velocity)

(``D_k [0, 0, 1]' = B_k`` exactly, so the drift is the ZOH image of the constant acceleration).

**The estimate.** With the state ``(θ_k, θ̇_k)`` measured at every tick and ``u_k`` the commanded
acceleration, the one-step prediction error of the model's *angle* row gives the raw estimate::

    d_raw,k = 2 (θ_{k+1} − θ_k − h θ̇_k − h²/2 u_k) / h²

and it is low-pass filtered (first order, time constant ``τ``, exact discretisation)::

    d̂_{k+1} = d̂_k + (1 − e^{−h/τ}) (d_raw,k − d̂_k),   d̂_0 = 0.

The angle row is used because the model's noise ``c dB`` enters the velocity row only (the
planner's ``c``, and the simulator's Euler–Maruyama increment after each step): there the
velocity-row error ``(θ̇_{k+1} − θ̇_k)/h − u_k`` carries ``c/√h`` of noise (32 rad/s² per
sample at c = 1, h = 1 ms), the angle row none. With noisy angle *measurements* (σ_θ) the angle
row would carry ``2σ_θ/h²`` instead: ``row="velocity"`` selects the other row. ``τ`` (default
5 ms) filters what varies within a step and smooths the loop through ``u`` (a wrong inertia
makes ``d`` depend on ``u``). With the noise-free angle row a short ``τ`` only helps: on the
arm at c = 1 (two moves × two seeds) the task error with a 1 kg payload was 2.8e-4, 1.1e-3 and
3.3e-3 rad²·s at τ = 5, 20 and 50 ms (one plan: 2.4e-2), with 0.2 N·m Coulomb friction
3.0e-4, 1.4e-3 and 3.8e-3 (one plan: 5.4e-3); at mass ×0.7 and ×1.5 τ hardly mattered.

**The re-plan.** Every ``1/rate`` s (step ``m`` a multiple of ``round(1/(rate·h))``, ``m > 0``)
the remaining problem :func:`~aac_ros.core.riccati.tail_problem` ``(problem, m)`` gets the
drift ``k'`` above with the current ``d̂`` held over all its steps, and
:func:`~aac_ros.core.riccati.retarget` re-runs its feed-forward pass (the gains do not depend
on ``k``: ``w2`` is reused, only ``w1`` changes)::

    u_k = w1'_k(d̂_m) + w2_k x_k,   m ≤ k < next re-plan,

with ``θ̄`` carried (the tracker's re-plan swap, :class:`~aac_ros.core.policy.PolicyTracker`).

**Which acceleration the cost penalises.** ``cost="physical"`` (the default) puts the cost on
the arm's acceleration ``u + d̂`` (``ω' = ω − d̂``); ``cost="commanded"`` keeps it on the
commanded ``u`` (``ω`` unchanged). In the nominal plan the model's ``u`` *is* the arm's
acceleration, so the physical variant keeps the cost the plan was designed with. Substituting
``u' = u + d̂`` turns its problem into the nominal one, so its re-plan is exactly

    w1'_k = w1_k − d̂        (tested; ``retarget`` computes it, the identity checks it)

i.e. the nominal closed loop restored: with the right ``d̂`` the arm moves as the nominal plan
without a disturbance, to the end of the horizon. The commanded variant instead trades the
effort of fighting ``d̂`` against the task error; near the end of the horizon the remaining
error costs less than holding against ``d̂``, so it gives up there (in the exact ZOH model with
a constant ``d`` of 2–6 rad/s²: end error 6 mrad against 45 µrad without ``d`` — the physical
variant reaches the 45 µrad). On the arm (c = 1, two moves × two seeds, τ = 20 ms) the
physical variant had the smaller end errors (what a 0.05 rad failure counts: 29 against 49
mrad at mass ×1.5, 128 against 246 mrad with 1 kg) at −3 … +4 % of the commanded variant's
energy; the commanded one is kept as an option.

With ``d̂ = 0`` the re-plan is the plan (``retarget`` of the unchanged tail: equal to 1e-12);
a re-plan is one feed-forward pass over the remaining steps (separable kernel: tens of µs for
a 1 s plan of 7 joints) plus a few array copies.
"""
from __future__ import annotations

import math
from typing import Optional, Union

import numpy as np

from aac_ros.core import riccati
from aac_ros.core.policy import Policy, PolicyTracker

Problem = Union[riccati.AACProblem, riccati.SeparableAACProblem]
COSTS = ("physical", "commanded")
ROWS = ("angle", "velocity")


class DisturbanceEstimator:
    """Low-pass filtered one-step prediction error of the ZOH model (module docstring).

    Parameters
    ----------
    n : int
        Number of joints.
    dt : float
        Step h (s).
    time_constant : float
        τ of the first-order filter (s), > 0.
    row : {"angle", "velocity"}
        Which row's prediction error gives the raw estimate.
    """

    def __init__(self, n: int, dt: float, time_constant: float = 0.005,
                 row: str = "angle") -> None:
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be > 0 s, got {dt!r}")
        if not (math.isfinite(time_constant) and time_constant > 0):
            raise ValueError(f"time_constant must be > 0 s, got {time_constant!r}")
        if row not in ROWS:
            raise ValueError(f"row must be one of {ROWS}, got {row!r}")
        self.n, self.dt, self.time_constant, self.row = int(n), float(dt), float(time_constant), row
        self.alpha = 1.0 - math.exp(-self.dt / self.time_constant)
        self.d_hat = np.zeros(self.n)
        self.d_raw = np.zeros(self.n)
        self._q = np.zeros(self.n)
        self._v = np.zeros(self.n)
        self._u = np.zeros(self.n)
        self._have = False

    def reset(self) -> None:
        self.d_hat[:] = 0.0
        self._have = False

    def update(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Take the state measured now (after the last :meth:`commanded`); returns ``d̂``."""
        if self._have:
            h = self.dt
            if self.row == "angle":
                self.d_raw[:] = 2.0 * (q - self._q - h * self._v) / (h * h) - self._u
            else:
                self.d_raw[:] = (v - self._v) / h - self._u
            self.d_hat += self.alpha * (self.d_raw - self.d_hat)
        self._q[:] = q
        self._v[:] = v
        self._have = False
        return self.d_hat

    def commanded(self, u: np.ndarray) -> None:
        """The acceleration commanded for the state last given to :meth:`update`."""
        self._u[:] = u
        self._have = True


def disturbed_tail(problem: Problem, step: int, d_hat: np.ndarray,
                   cost: str = "physical") -> Problem:
    """:func:`~aac_ros.core.riccati.tail_problem` ``(problem, step)`` with the constant
    acceleration ``d_hat`` (n,) held over every remaining step: the velocity row of the drift
    ``k`` plus ``d_hat`` (so ``D k`` gains ``B d_hat``); with ``cost="physical"`` also
    ``ω − d_hat``. New arrays for ``k`` (and ``ω``); everything else is a view."""
    if cost not in COSTS:
        raise ValueError(f"cost must be one of {COSTS}, got {cost!r}")
    tail = riccati.tail_problem(problem, step)
    n = tail.n
    d = np.asarray(d_hat, float).reshape(n)
    k = tail.k.copy()
    if isinstance(tail, riccati.SeparableAACProblem):
        k[:, :, 2] += d
    else:
        k[:, 2 * n:] += d
    tail.k = k
    if cost == "physical":
        tail.omega = tail.omega - d
    return tail


def replan_feedforward(problem: Problem, solution: riccati.AACSolution, step: int,
                       d_hat: np.ndarray, cost: str = "physical") -> np.ndarray:
    """``w1'`` (T − m, n) of the offset-free re-plan at ``m = step`` (feed-forward pass only,
    the gains of ``solution``)."""
    tail = disturbed_tail(problem, step, d_hat, cost)
    return riccati.retarget(riccati.replan(solution, step), tail).w1


class OffsetFreeReplanner:
    """AAC with offset-free re-planning: a :class:`PolicyTracker` whose plan is re-planned with
    the estimated disturbance every ``1/replan_rate`` s (module docstring: the law).

    Parameters
    ----------
    problem : AACProblem or SeparableAACProblem
        The problem ``policy`` was solved from.
    solution : AACSolution
        Its solution (the gains every re-plan reuses).
    policy : Policy
        The plan (``Policy.from_solution`` of ``solution``).
    hold_K : (3,) array
        Holding gains of the tracker (before the plan's start, after its end).
    dt : float
        Control step h (s): the plan's step.
    replan_rate : float
        Re-plans per second (> 0; at most one per step).
    time_constant : float
        τ of the disturbance filter (s).
    cost : {"physical", "commanded"}
        Which acceleration the re-plan's cost penalises (module docstring).
    row : {"angle", "velocity"}
        The estimator's row (:class:`DisturbanceEstimator`).
    """

    def __init__(self, problem: Problem, solution: riccati.AACSolution, policy: Policy,
                 hold_K: np.ndarray, dt: float, *, replan_rate: float = 100.0,
                 time_constant: float = 0.005, cost: str = "physical",
                 row: str = "angle") -> None:
        if cost not in COSTS:
            raise ValueError(f"cost must be one of {COSTS}, got {cost!r}")
        if not (math.isfinite(replan_rate) and replan_rate > 0):
            raise ValueError(f"replan_rate must be > 0 Hz, got {replan_rate!r}")
        if abs(policy.dt - dt) > 1e-12 * dt or policy.steps != solution.steps:
            raise ValueError("the policy's dt and steps must be the solution's and dt")
        self.problem, self.solution, self.policy = problem, solution, policy
        self.dt, self.cost = float(dt), cost
        self.period = max(1, int(round(1.0 / (replan_rate * self.dt))))
        self.tracker = PolicyTracker(policy.n, hold_K, dt=self.dt)
        self.tracker.set_policy(policy)
        self.estimator = DisturbanceEstimator(policy.n, self.dt, time_constant, row)
        self.replans = 0
        self.last_w1: Optional[np.ndarray] = None
        self._dt_ns = int(round(self.dt * 1e9))

    @property
    def d_hat(self) -> np.ndarray:
        return self.estimator.d_hat

    def replan(self, step: int) -> Policy:
        """The re-plan at ``step`` with the current ``d̂`` (taken over by the tracker now)."""
        base = self.policy
        w1 = replan_feedforward(self.problem, self.solution, step, self.estimator.d_hat,
                                self.cost)
        start_ns = base.start_ns + step * self._dt_ns
        tail = Policy(base.plan_id, start_ns // 1_000_000_000, start_ns % 1_000_000_000,
                      base.dt, w1, base.w2[step:], base.xi[step:], base.gate[step:],
                      base.final_target, base.first_step + step)
        self.tracker.set_policy(tail)
        self.replans += 1
        self.last_w1 = w1
        return tail

    def acceleration(self, step: int, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """The commanded acceleration at plan step ``step`` (ticks since the plan's start,
        consecutive) for the measured state; a view valid until the next call."""
        self.estimator.update(q, v)
        if 0 < step < self.policy.steps and step % self.period == 0:
            self.replan(step)
        u = self.tracker.acceleration(self.policy.start_ns + step * self._dt_ns, q, v)
        self.estimator.commanded(u)
        return u
