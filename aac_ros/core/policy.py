r"""Time-indexed affine policy ``u_k = w1_k + w2_k x`` and the per-tick tracker the controller runs.

Flat message layout (``std_msgs/Float64MultiArray`` on ``/aac/policy``; README "Policy message")::

    data[0:H]   header, H = HEADER_FIXED + n:
                [0] format version (1)        [1] plan id
                [2] start time, whole seconds [3] start time, nanoseconds   (ROS time of step 0)
                [4] dt (s)                    [5] n (joints)
                [6] T (steps)                 [7] coefficients per row (3n + 3)
                [8 : 8+n] final target ξ_T (rad), held after the plan
    data[H + (k·n + j)·C + c]   row of step k, joint j, C = 3n + 3 coefficients:
                c = 0            w1_k[j]                 (rad/s²)
                c = 1 … 3n       w2_k[j, :]              (state order [θ, θ̄, θ̇])
                c = 3n + 1       ξ_k[j], target angle in force at step k (rad)
                c = 3n + 2       σ_k, task-window gate of step k (same for every j)

``layout.data_offset = H`` and ``layout.dim = [("step", T, T·n·C), ("joint", n, n·C),
("coefficient", C, C)]`` — the standard row-major MultiArray description of the block after the
header.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

FORMAT_VERSION = 1.0
HEADER_FIXED = 8


@dataclass
class Policy:
    """An AAC plan: affine gains per step plus the targets and gate the integral state needs.

    Attributes
    ----------
    plan_id : int
    start_sec, start_nanosec : int
        ROS time of step 0.
    dt : float
        Step (s).
    w1 : (T, n) ndarray
    w2 : (T, n, 3n) ndarray
    xi : (T, n) ndarray
        Target angles in force at each step (rad).
    gate : (T,) ndarray
        σ_k ∈ [0, 1]: the integral state integrates θ − ξ_k only where σ_k > 0.
    final_target : (n,) ndarray
        Held with the steady-state regulator after the last step.
    """

    plan_id: int
    start_sec: int
    start_nanosec: int
    dt: float
    w1: np.ndarray
    w2: np.ndarray
    xi: np.ndarray
    gate: np.ndarray
    final_target: np.ndarray

    @property
    def n(self) -> int:
        return self.w1.shape[1]

    @property
    def steps(self) -> int:
        return self.w1.shape[0]

    @property
    def header_size(self) -> int:
        """H, the number of header values before the per-step rows (``layout.data_offset``)."""
        return HEADER_FIXED + self.n

    @property
    def start_time(self) -> float:
        """Start time in seconds (float; use the integer fields for exact arithmetic)."""
        return self.start_sec + 1e-9 * self.start_nanosec

    @property
    def start_ns(self) -> int:
        return self.start_sec * 1_000_000_000 + self.start_nanosec

    @property
    def duration(self) -> float:
        return self.steps * self.dt

    def step_index(self, t_ns: int) -> int:
        """Step k with ``t_k = start + k·dt`` nearest to ROS time ``t_ns`` (ns); may be < 0 or ≥ T."""
        return int(round((t_ns - self.start_ns) * 1e-9 / self.dt))

    @classmethod
    def from_solution(cls, solution, xi: np.ndarray, final_target: np.ndarray, plan_id: int,
                      start_ns: int) -> "Policy":
        """Wrap an :class:`~aac_ros.core.riccati.AACSolution`.

        ``xi`` are the target angles in force per step, (T, n) or (T+1, n): for a
        :func:`~aac_ros.core.riccati.reach_problem` they are ``problem.y[:, :, 0]``.
        """
        T = solution.steps
        return cls(int(plan_id), int(start_ns // 1_000_000_000), int(start_ns % 1_000_000_000),
                   float(solution.dt), solution.w1, solution.w2, np.asarray(xi, float)[:T],
                   np.asarray(solution.gate, float), np.asarray(final_target, float))

    def to_array(self) -> np.ndarray:
        """Flat float64 array in the layout of the module docstring."""
        T, n = self.steps, self.n
        C = 3 * n + 3
        H = HEADER_FIXED + n
        out = np.empty(H + T * n * C)
        out[:HEADER_FIXED] = (FORMAT_VERSION, self.plan_id, self.start_sec, self.start_nanosec,
                              self.dt, n, T, C)
        out[HEADER_FIXED:H] = self.final_target
        body = out[H:].reshape(T, n, C)
        body[:, :, 0] = self.w1
        body[:, :, 1:3 * n + 1] = self.w2
        body[:, :, 3 * n + 1] = self.xi
        body[:, :, 3 * n + 2] = self.gate[:, None]
        return out

    @staticmethod
    def layout_dims(n: int, steps: int) -> list[tuple[str, int, int]]:
        """``(label, size, stride)`` of the MultiArray layout after the header."""
        C = 3 * n + 3
        return [("step", steps, steps * n * C), ("joint", n, n * C), ("coefficient", C, C)]

    @classmethod
    def from_array(cls, data) -> "Policy":
        """Parse :meth:`to_array` output; ValueError naming what is wrong."""
        data = np.asarray(data, dtype=float)
        if data.ndim != 1 or data.size < HEADER_FIXED:
            raise ValueError(f"policy message too short ({data.size} values)")
        version, plan_id, sec, nsec, dt, n, T, C = data[:HEADER_FIXED]
        if version != FORMAT_VERSION:
            raise ValueError(f"unsupported policy format version {version}")
        if not (n >= 1 and T >= 1 and n == int(n) and T == int(T)):
            raise ValueError(f"bad policy dimensions n={n}, T={T}")
        n, T = int(n), int(T)
        if C != 3 * n + 3:
            raise ValueError(f"policy rows have {C} coefficients, expected {3 * n + 3}")
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"bad policy step dt={dt}")
        H = HEADER_FIXED + n
        if data.size != H + T * n * (3 * n + 3):
            raise ValueError(f"policy message has {data.size} values, expected {H + T * n * (3 * n + 3)}")
        if not np.all(np.isfinite(data)):
            raise ValueError("policy message contains NaN or inf")
        body = data[H:].reshape(T, n, 3 * n + 3)
        return cls(int(plan_id), int(sec), int(nsec), float(dt),
                   np.ascontiguousarray(body[:, :, 0]),
                   np.ascontiguousarray(body[:, :, 1:3 * n + 1]),
                   np.ascontiguousarray(body[:, :, 3 * n + 1]),
                   np.ascontiguousarray(body[:, 0, 3 * n + 2]),
                   data[HEADER_FIXED:H].copy())


class PolicyTracker:
    """Evaluates the active plan (or the holding regulator) for one joint state per tick.

    Law, with ``x = [θ, θ̄, θ̇]``:

    * tracking (``0 ≤ k < T``): ``u = w1_k + w2_k x``; then the integral state advances exactly
      as the planner's ZOH model does: ``θ̄ ← θ̄ + σ_k (h(θ − ξ_k) + h²/2 θ̇ + h³/6 u)``;
    * holding (no plan, before a plan's start, after its end): ``u_j = −K·[θ_j − ξ_j, θ̄_j, θ̇_j]``
      with the steady-state gains ``K`` of :func:`~aac_ros.core.riccati.hold_gains`; the hold
      integral restarts at 0 whenever the held target changes and is clamped to
      ``±hold_integral_limit`` (anti-windup).

    Everything is preallocated: :meth:`acceleration` allocates no arrays.

    Parameters
    ----------
    n : int
        Number of joints.
    hold_K : (3,) array
        Per-joint holding gains (for ``[θ − ξ, θ̄, θ̇]``).
    dt : float
        Nominal tick (s), used for integral updates.
    hold_integral_limit : float
        Clamp of the hold integral (rad·s).
    """

    def __init__(self, n: int, hold_K: np.ndarray, dt: float = 1e-3,
                 hold_integral_limit: float = 0.01) -> None:
        self.n = int(n)
        self.dt = float(dt)
        self.hold_K = np.asarray(hold_K, float).reshape(3)
        self.hold_integral_limit = float(hold_integral_limit)
        self.policy: Optional[Policy] = None
        self.mode = "idle"
        self.hold_target = np.zeros(self.n)
        self._has_hold_target = False
        self._x = np.zeros(3 * self.n)
        self._integral = self._x[self.n:2 * self.n]      # θ̄ view inside x
        self._hold_integral = np.zeros(self.n)
        self._err = np.zeros(self.n)
        self._u = np.zeros(self.n)
        self._tmp = np.zeros(self.n)
        self.step = -1

    def set_policy(self, policy: Policy) -> None:
        """Make ``policy`` the active plan; its integral state starts at 0 (pre-empts any plan)."""
        if policy.n != self.n:
            raise ValueError(f"policy has {policy.n} joints, controller has {self.n}")
        self.policy = policy
        self._integral[:] = 0.0

    def set_hold_target(self, target: np.ndarray) -> None:
        """Hold ``target`` (rad) from now on when no plan step is active."""
        np.copyto(self.hold_target, target)
        self._hold_integral[:] = 0.0
        self._has_hold_target = True

    def acceleration(self, t_ns: int, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Desired joint acceleration u (rad/s²) at ROS time ``t_ns`` for state (q, v).

        Returns a view of an internal buffer (valid until the next call).
        """
        pol = self.policy
        if pol is not None:
            k = pol.step_index(t_ns)
            if 0 <= k < pol.steps:
                self.step = k
                self.mode = "tracking"
                x = self._x
                x[:self.n] = q
                x[2 * self.n:] = v
                u = self._u
                np.dot(pol.w2[k], x, out=u)
                u += pol.w1[k]
                sigma = pol.gate[k]
                if sigma != 0.0:
                    h = self.dt
                    e = self._err
                    np.subtract(q, pol.xi[k], out=e)
                    e *= h
                    np.multiply(v, 0.5 * h * h, out=self._tmp)
                    e += self._tmp
                    np.multiply(u, h * h * h / 6.0, out=self._tmp)
                    e += self._tmp
                    e *= sigma
                    self._integral += e
                return u
            if k >= pol.steps:               # plan finished: hold its final target
                self.set_hold_target(pol.final_target)
                self.policy = None
            elif not self._has_hold_target:  # plan not started yet and nothing held: hold here
                self.set_hold_target(q)
        elif not self._has_hold_target:
            self.set_hold_target(q)
        return self._hold(q, v)

    def _hold(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        self.mode = "holding"
        self.step = -1
        K0, K1, K2 = self.hold_K
        e, u, ib = self._err, self._u, self._hold_integral
        np.subtract(q, self.hold_target, out=e)
        np.multiply(e, -K0, out=u)
        np.multiply(ib, K1, out=self._tmp)
        u -= self._tmp
        np.multiply(v, K2, out=self._tmp)
        u -= self._tmp
        # exact ZOH update of the hold integral, then anti-windup clamp
        h = self.dt
        e *= h
        np.multiply(v, 0.5 * h * h, out=self._tmp)
        e += self._tmp
        np.multiply(u, h * h * h / 6.0, out=self._tmp)
        e += self._tmp
        ib += e
        np.clip(ib, -self.hold_integral_limit, self.hold_integral_limit, out=ib)
        return u
