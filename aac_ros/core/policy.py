r"""Time-indexed affine policy ``u_k = w1_k + w2_k x`` and the per-tick tracker the controller runs.

Flat message layout (``std_msgs/Float64MultiArray`` on ``/aac/policy``; README "Policy message")::

    data[0:H]   header, H = HEADER_FIXED + n + 1 (versions 3, 4; HEADER_FIXED + n in 1, 2):
                [0] format version (3 or 4)   [1] plan id
                [2] start time, whole seconds [3] start time, nanoseconds   (ROS time of step 0)
                [4] dt (s)                    [5] n (joints)
                [6] T (steps)                 [7] C, coefficients per row
                [8 : 8+n] final target ξ_T (rad), held after the plan
                [8+n] first step m₀: the step of the plan, as first planned, that row 0 is
                      (0 for a new plan, m for a re-plan from step m; not in versions 1, 2)
    data[H + (k·n + j)·C + c]   row of step k, joint j:

    version 3 (full rows, C = 3n + 3)        version 4 (per-joint rows, C = 6)
    c = 0        w1_k[j]          (rad/s²)   c = 0   w1_k[j]
    c = 1 … 3n   w2_k[j, :]  (state order    c = 1   w2_k[j, j]      (gain on θ_j)
                 [θ, θ̄, θ̇])                 c = 2   w2_k[j, n + j]  (gain on θ̄_j)
                                             c = 3   w2_k[j, 2n + j] (gain on θ̇_j)
    c = 3n + 1   ξ_k[j], target angle in     c = 4   ξ_k[j]
                 force at step k (rad)
    c = 3n + 2   σ_k, task-window gate of    c = 5   σ_k
                 step k (same for every j)

Version 4 is used when every ``u_j`` depends on joint j's own state only (``w2_k[j, i] = 0``
off the three per-joint columns — a separable problem such as the paper's reach, whose
sweep is per joint anyway): the same policy, exactly, in a quarter of the size for 7 joints
(0.44 MB instead of 1.75 MB for a 1.3 s plan). Coupled problems use version 3. Versions 1
and 2 (the same rows, without the first step: m₀ = 0) are still read.

A message with ``T = 0`` is a **cancel** (:meth:`Policy.cancel`): no rows; the controller drops
its plan and holds the posture it is in. The planner publishes one when its clock restarts,
so that a late controller never receives the plan of an earlier run.

A **re-plan** (planner parameter ``replan_rate``; :func:`~aac_ros.core.riccati.replan`) is the
remaining part of a running plan, re-anchored at a measured state: the same plan id, start =
the step m it was anchored at (``start + m·dt``), ``T − m`` steps, the rows of steps ``m … T−1``,
first step ``m₀ + m`` (:meth:`Policy.tail`, :func:`tail_array`). The plan's **origin**,
``start − m₀·dt``, is the same in every re-plan: the time the move began, whatever re-plan of
it a late reader receives (:attr:`Policy.origin_ns`). :class:`PolicyTracker` takes a policy
with the plan id of its active plan and a start not before that plan's as a re-plan: the
active plan runs on until the re-plan's start, then the re-plan takes over with the integral
state θ̄ carried (θ̄ is a state of the plan, not of the message).

``layout.data_offset = H`` and ``layout.dim = [("step", T, T·n·C), ("joint", n, n·C),
("coefficient", C, C)]`` — the standard row-major MultiArray description of the block after the
header.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from aac_ros.core.tick import hold_step, track_step

FORMAT_VERSION = 3.0           #: full rows, C = 3n + 3 (written)
FORMAT_VERSION_PER_JOINT = 4.0  #: per-joint rows, C = 6 (written)
#: version → (per-joint rows, has the first-step field); versions 1 and 2 are read only
FORMAT_VERSIONS = {1.0: (False, False), 2.0: (True, False), 3.0: (False, True),
                   4.0: (True, True)}
PER_JOINT_COEFFICIENTS = 6
HEADER_FIXED = 8       #: header values before the final target (every version)


def header_values(version: float, n: int) -> int:
    """H, the header length of a message of format ``version`` for ``n`` joints
    (``layout.data_offset``): ``8 + n``, plus the first step in versions 3 and 4."""
    return HEADER_FIXED + n + int(FORMAT_VERSIONS.get(float(version), (False, True))[1])


def _own(view: np.ndarray) -> np.ndarray:
    """A C-contiguous, aligned, writeable copy (``data`` may be a read-only view of message
    bytes, at an address that is not a multiple of 8: the compiled tick wants neither)."""
    return np.array(view, dtype=np.float64, order="C", copy=True)


def message_values(n: int, steps: int, per_joint: bool = False) -> int:
    """Length (float64 values) of the flat message of an ``n``-joint, ``steps``-step policy:
    ``H + T·n·C`` in the format the planner writes (versions 3, 4): ``H = HEADER_FIXED + n + 1``
    and ``C = 6`` (per-joint rows) or ``3n + 3`` (full rows)."""
    C = PER_JOINT_COEFFICIENTS if per_joint else 3 * n + 3
    return header_values(FORMAT_VERSION, n) + steps * n * C


MAX_JOINTS = 1000         #: bounds of the header's counts (a parser limit, not a policy check)
MAX_STEPS = 2**31 - 1


def _whole(x: float, lo: int, hi: int) -> bool:
    """Whether the header value ``x`` is a whole number in ``[lo, hi]`` (False for NaN/inf)."""
    return bool(np.isfinite(x) and x == np.floor(x) and lo <= x <= hi)


def per_joint_columns(n: int) -> np.ndarray:
    """(n, 3) column indices of joint j's own state ``[θ_j, θ̄_j, θ̇_j]`` in ``x``."""
    j = np.arange(n)
    return np.stack([j, n + j, 2 * n + j], axis=1)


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
    first_step : int
        m₀, the step of the plan as first planned that step 0 here is (0, or the anchor step
        of a re-plan): the plan began at :attr:`origin_ns` = ``start − m₀·dt``.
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
    first_step: int = 0

    @property
    def n(self) -> int:
        return self.w1.shape[1]

    @property
    def is_cancel(self) -> bool:
        """Whether this is a cancel message (no steps: drop the plan, hold the posture)."""
        return self.steps == 0

    @classmethod
    def cancel(cls, plan_id: int, n: int, start_ns: int = 0) -> "Policy":
        """A cancel message for ``n`` joints: ``T = 0`` steps (see the module docstring)."""
        return cls(int(plan_id), int(start_ns // 1_000_000_000), int(start_ns % 1_000_000_000),
                   1e-3, np.zeros((0, n)), np.zeros((0, n, 3 * n)), np.zeros((0, n)),
                   np.zeros(0), np.zeros(n))

    @property
    def steps(self) -> int:
        return self.w1.shape[0]

    @property
    def header_size(self) -> int:
        """H, the number of header values before the per-step rows of :meth:`to_array`
        (``layout.data_offset``)."""
        return header_values(FORMAT_VERSION, self.n)

    @property
    def start_time(self) -> float:
        """Start time in seconds (float; use the integer fields for exact arithmetic)."""
        return self.start_sec + 1e-9 * self.start_nanosec

    @property
    def start_ns(self) -> int:
        return self.start_sec * 1_000_000_000 + self.start_nanosec

    @property
    def origin_ns(self) -> int:
        """ROS time (ns) at which the plan began: ``start − first_step·dt`` (the start of a
        new plan; for a re-plan, the start of the plan it continues)."""
        return self.start_ns - int(round(self.first_step * self.dt * 1e9))

    @property
    def duration(self) -> float:
        return self.steps * self.dt

    def step_index(self, t_ns: int) -> int:
        """Step k with ``t_k = start + k·dt`` nearest to ROS time ``t_ns`` (ns); may be < 0 or
        ≥ T."""
        return int(round((t_ns - self.start_ns) * 1e-9 / self.dt))

    def tail(self, step: int, plan_id: Optional[int] = None) -> "Policy":
        """The plan from step ``m = step`` on (a re-plan anchored at step m; module docstring).

        Rows ``m … T−1`` (views), start ``start + m·dt`` (``round(m·dt·1e9)`` ns), first step
        ``first_step + m``, the same final target and, unless given, the same plan id.
        ValueError unless ``0 ≤ m < T``.
        """
        T, m = self.steps, int(step)
        if not 0 <= m < T:
            raise ValueError(f"step {step!r} is not in [0, {T}): no plan remains")
        start_ns = self.start_ns + int(round(m * self.dt * 1e9))
        return Policy(self.plan_id if plan_id is None else int(plan_id),
                      start_ns // 1_000_000_000, start_ns % 1_000_000_000, self.dt,
                      self.w1[m:], self.w2[m:], self.xi[m:], self.gate[m:], self.final_target,
                      self.first_step + m)

    @classmethod
    def from_solution(cls, solution, xi: np.ndarray, final_target: np.ndarray, plan_id: int,
                      start_ns: int) -> "Policy":
        """Wrap an :class:`~aac_ros.core.solution.AACSolution`.

        ``xi`` are the target angles in force per step, (T, n) or (T+1, n): for a
        :func:`~aac_ros.core.aac_problem.reach_problem` they are ``problem.y[:, :, 0]``.
        """
        T = solution.steps
        return cls(int(plan_id), int(start_ns // 1_000_000_000), int(start_ns % 1_000_000_000),
                   float(solution.dt), solution.w1, solution.w2, np.asarray(xi, float)[:T],
                   np.asarray(solution.gate, float), np.asarray(final_target, float))

    @property
    def per_joint(self) -> bool:
        """Whether every ``u_j`` depends only on joint j's own ``[θ_j, θ̄_j, θ̇_j]`` (exactly)."""
        n = self.n
        off = np.ones((n, 3 * n), dtype=bool)
        off[np.arange(n)[:, None], per_joint_columns(n)] = False
        return not np.any(self.w2[:, off])

    def coefficients(self, layout: str = "auto") -> int:
        """C, the coefficients per row of :meth:`to_array` with this ``layout``."""
        return PER_JOINT_COEFFICIENTS if self._layout(layout) == "per_joint" else 3 * self.n + 3

    def _layout(self, layout: str) -> str:
        if layout not in ("auto", "full", "per_joint"):
            raise ValueError(f"layout must be auto, full or per_joint, got {layout!r}")
        if layout == "auto":
            return "per_joint" if self.per_joint else "full"
        if layout == "per_joint" and not self.per_joint:
            raise ValueError("the policy couples joints: it has no per-joint layout")
        return layout

    def to_array(self, layout: str = "auto") -> np.ndarray:
        """Flat float64 array in the layout of the module docstring.

        ``layout``: ``"full"`` (version 3), ``"per_joint"`` (version 4; ValueError if the
        policy couples joints) or ``"auto"`` (version 4 when possible).
        """
        T, n = self.steps, self.n
        per_joint = self._layout(layout) == "per_joint"
        C = self.coefficients(layout)
        H = self.header_size
        out = np.empty(H + T * n * C)
        out[:HEADER_FIXED] = (FORMAT_VERSION_PER_JOINT if per_joint else FORMAT_VERSION,
                              self.plan_id, self.start_sec, self.start_nanosec, self.dt, n, T, C)
        out[HEADER_FIXED:HEADER_FIXED + n] = self.final_target
        out[H - 1] = self.first_step
        body = out[H:].reshape(T, n, C)
        body[:, :, 0] = self.w1
        if per_joint:
            body[:, :, 1:4] = self.w2[:, np.arange(n)[:, None], per_joint_columns(n)]
        else:
            body[:, :, 1:3 * n + 1] = self.w2
        body[:, :, C - 2] = self.xi
        body[:, :, C - 1] = self.gate[:, None]
        return out

    @staticmethod
    def layout_dims(n: int, steps: int, coefficients: int | None = None
                    ) -> list[tuple[str, int, int]]:
        """``(label, size, stride)`` of the MultiArray layout after the header.

        ``coefficients`` = C of the message (default the full rows' 3n + 3).
        """
        C = 3 * n + 3 if coefficients is None else int(coefficients)
        return [("step", steps, steps * n * C), ("joint", n, n * C), ("coefficient", C, C)]

    @classmethod
    def from_array(cls, data) -> "Policy":
        """Parse :meth:`to_array` output; ValueError naming what is wrong."""
        data = np.asarray(data, dtype=float)
        if data.ndim != 1 or data.size < HEADER_FIXED:
            raise ValueError(f"policy message too short ({data.size} values)")
        version, plan_id, sec, nsec, dt, n, T, C = data[:HEADER_FIXED]
        if version not in FORMAT_VERSIONS:
            raise ValueError(f"unsupported policy format version {version}")
        if not (_whole(n, 1, MAX_JOINTS) and _whole(T, 0, MAX_STEPS)):
            raise ValueError(f"bad policy dimensions n={n}, T={T}")
        # builtin_interfaces/Time: int32 seconds, nanoseconds in [0, 1e9); plan id a whole number
        if not (_whole(sec, -2**31, 2**31 - 1) and _whole(nsec, 0, 999_999_999)):
            raise ValueError(f"bad policy start time sec={sec}, nanosec={nsec}")
        if not _whole(plan_id, 0, 2**53):
            raise ValueError(f"bad policy plan id {plan_id}")
        n, T = int(n), int(T)
        per_joint, has_first_step = FORMAT_VERSIONS[float(version)]
        expected_C = PER_JOINT_COEFFICIENTS if per_joint else 3 * n + 3
        if C != expected_C:
            raise ValueError(f"policy rows have {C} coefficients, expected {expected_C} "
                             f"(format version {version:g})")
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"bad policy step dt={dt}")
        H = header_values(version, n)
        size = H + T * n * expected_C
        if data.size != size:
            raise ValueError(f"policy message has {data.size} values, expected {size}")
        if not np.all(np.isfinite(data)):
            raise ValueError("policy message contains NaN or inf")
        first_step = data[H - 1] if has_first_step else 0.0
        if not _whole(first_step, 0, MAX_STEPS):
            raise ValueError(f"bad policy first step {first_step}")
        body = data[H:].reshape(T, n, expected_C)
        if per_joint:
            w2 = np.zeros((T, n, 3 * n))
            w2[:, np.arange(n)[:, None], per_joint_columns(n)] = body[:, :, 1:4]
        else:
            w2 = _own(body[:, :, 1:3 * n + 1])
        return cls(int(plan_id), int(sec), int(nsec), float(dt), _own(body[:, :, 0]), w2,
                   _own(body[:, :, expected_C - 2]), _own(body[:, 0, expected_C - 1]),
                   data[HEADER_FIXED:HEADER_FIXED + n].copy(), int(first_step))


def tail_array(data: np.ndarray, step: int) -> np.ndarray:
    """The flat message of ``Policy.from_array(data).tail(step)``, straight from ``data``.

    The header is copied with the start moved by ``m·dt``, ``T`` replaced by ``T − m`` and the
    first step by ``m₀ + m`` (versions 3, 4; versions 1 and 2 carry none, so there the tail's
    m₀ reads as 0); the rows of steps ``m … T−1`` are one contiguous
    block of ``data`` (either layout), copied as is: the re-plan's coefficients are bitwise
    those of the plan. For the planner's re-plans (no parse, no per-row work: a copy of the
    remaining rows).

    Raises
    ------
    ValueError
        ``data`` has no rows or ``step`` is not in ``[0, T)``.
    """
    data = np.asarray(data, dtype=float)
    if data.ndim != 1 or data.size < HEADER_FIXED:
        raise ValueError(f"policy message too short ({data.size} values)")
    n, T, C = int(data[5]), int(data[6]), int(data[7])
    if float(data[0]) not in FORMAT_VERSIONS:
        raise ValueError(f"unsupported policy format version {data[0]}")
    H = header_values(data[0], n)
    m = int(step)
    if not 0 <= m < T or data.size != H + T * n * C:
        raise ValueError(f"step {step!r} is not in [0, {T}) or the message is malformed")
    start_ns = (int(data[2]) * 1_000_000_000 + int(data[3])
                + int(round(m * float(data[4]) * 1e9)))
    out = np.empty(H + (T - m) * n * C)
    out[:H] = data[:H]
    out[2], out[3] = divmod(start_ns, 1_000_000_000)
    out[6] = T - m
    if FORMAT_VERSIONS[float(data[0])][1]:
        out[H - 1] = data[H - 1] + m
    out[H:] = data[H + m * n * C:]
    return out


def tail_of(data: np.ndarray, previous_data: np.ndarray, previous: Policy) -> Optional[Policy]:
    """``previous.tail(m)`` if the flat message ``data`` is exactly that re-plan, else None.

    ``previous`` is the parsed (and checked) policy of the flat message ``previous_data``.
    ``data`` is its tail when its header has the same version, plan id, dt, n, C and final
    target, a start ``m·dt`` later (``0 ≤ m < T``, in whole steps), ``T − m`` steps, a first
    step ``m₀ + m``, and its rows are bitwise those of steps ``m … T−1`` of
    ``previous_data``. Then the tail (views of ``previous``'s arrays) is returned without
    parsing: every structural check of a policy (bounds of gains, feed-forward, gate, targets;
    horizon) holds for a subset of checked rows. Anything else (NaN, another layout, other
    rows, versions 1 and 2, which carry no first step) returns None: parse it in full.
    """
    data = np.asarray(data, dtype=float)
    prev = np.asarray(previous_data, dtype=float)
    n, T = previous.n, previous.steps
    if data.ndim != 1 or prev.size < HEADER_FIXED or T == 0 \
            or not FORMAT_VERSIONS.get(float(prev[0]), (False, False))[1]:
        return None
    H = header_values(prev[0], n)
    if data.size < H or prev.size < H:
        return None
    C = int(prev[7])
    if not (np.array_equal(data[[0, 1, 4, 5, 7]], prev[[0, 1, 4, 5, 7]])
            and np.array_equal(data[HEADER_FIXED:HEADER_FIXED + n],
                               prev[HEADER_FIXED:HEADER_FIXED + n])
            and _whole(data[2], -2**31, 2**31 - 1) and _whole(data[3], 0, 999_999_999)
            and _whole(data[6], 1, T)):
        return None
    start_ns = int(data[2]) * 1_000_000_000 + int(data[3])
    m = T - int(data[6])
    if (start_ns != previous.start_ns + int(round(m * previous.dt * 1e9))
            or data[H - 1] != prev[H - 1] + m
            or data.size != H + (T - m) * n * C
            or not np.array_equal(data[H:], prev[H + m * n * C:])):
        return None
    return previous.tail(m)


class PolicyTracker:
    """Evaluates the active plan (or the holding regulator) for one joint state per tick.

    Law, with ``x = [θ, θ̄, θ̇]``:

    * tracking (``0 ≤ k < T``): ``u = w1_k + w2_k x``; then the integral state advances exactly
      as the planner's ZOH model does: ``θ̄ ← θ̄ + σ_k (h(θ − ξ_k) + h²/2 θ̇ + h³/6 u)``;
    * holding (no plan, before a plan's start, after its end): ``u_j = −K·[θ_j − ξ_j, θ̄_j, θ̇_j]``
      with the steady-state gains ``K`` of :func:`~aac_ros.core.hold.hold_gains`; the hold
      integral restarts at 0 whenever the held target changes and is clamped to
      ``±hold_integral_limit`` (anti-windup). ξ is the posture of the first state after a new
      plan arrived (until that plan starts), the plan's final target after it ended, and the
      first posture seen with no plan ever or after :meth:`drop_plan`;
    * re-plans (module docstring): a policy with the active plan's id and a start not before
      its start waits until its start; on the first tick at or after it (step
      ``k' = round((t − start')/dt) ≥ 0``) it replaces the active plan, θ̄ carried. On that tick
      the replaced plan's command at the same state is evaluated too (the same kernel, θ̄ not
      advanced): :attr:`swap_jump` = ``max_j |u_j − u_replaced_j|`` (0 exactly for a re-plan
      that is the tail of the plan: the same rows at the same state), :attr:`u_replaced`.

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
        self._K0, self._K1, self._K2 = (float(k) for k in self.hold_K)
        self.hold_integral_limit = float(hold_integral_limit)
        self.policy: Optional[Policy] = None
        self.mode = "idle"
        self.hold_target = np.zeros(self.n)
        self._has_hold_target = False
        self._x = np.zeros(3 * self.n)
        self._integral = self._x[self.n:2 * self.n]      # θ̄ view inside x
        self._hold_integral = np.zeros(self.n)
        self._u = np.zeros(self.n)
        self._hold_next_posture = False
        self.step = -1
        # re-plans of the active plan (see the class docstring)
        self._next: Optional[Policy] = None   # waiting for its start
        self._u_replaced = np.zeros(self.n)
        self._du = np.zeros(self.n)
        self._compare = False
        self.swapped = False         #: the last call swapped a re-plan in
        self.swaps = 0               #: re-plans that took over
        self.swap_delay_ns = 0       #: t − the re-plan's start at the last swap (ns)
        self.swap_jump = 0.0         #: max |Δu| at the last swap (NaN: nothing to compare)
        self.max_swap_jump = 0.0     #: the largest swap_jump so far (rad/s²)

    def set_policy(self, policy: Policy) -> bool:
        """Make ``policy`` the active plan; its integral state starts at 0 (pre-empts any plan).

        Until the plan's start the tracker holds the posture of the next state it is given
        (the posture the new plan was made from), not the previous plan's target. A cancel
        (:attr:`Policy.is_cancel`) is :meth:`drop_plan`.

        A **re-plan** of the active plan (the same plan id, a start not before the active
        plan's) does not pre-empt it: it waits for its start, then takes over with θ̄ carried
        (class docstring). Returns whether ``policy`` was taken as a re-plan.
        """
        if policy.n != self.n:
            raise ValueError(f"policy has {policy.n} joints, controller has {self.n}")
        if policy.is_cancel:
            self.drop_plan()
            return False
        active = self.policy
        if (active is not None and policy.plan_id == active.plan_id
                and policy.start_ns >= active.start_ns):
            self._next = policy
            return True
        self.policy = policy
        self._next = None
        self._integral[:] = 0.0
        self._hold_next_posture = True
        return False

    @property
    def u_replaced(self) -> np.ndarray:
        """What the replaced plan commanded at the last swap's state (valid if ``swapped``)."""
        return self._u_replaced

    def _swap_if_due(self, t_ns: int, q: np.ndarray, v: np.ndarray) -> Optional[Policy]:
        """Swap the waiting re-plan in if its start has come; returns the plan to track."""
        nxt, old = self._next, self.policy
        k = nxt.step_index(t_ns)
        if k < 0:
            return old
        self._next = None
        if k >= nxt.steps or old is None:   # over already (it ends with the plan): drop it
            return old
        k_old = old.step_index(t_ns)
        self._compare = 0 <= k_old < old.steps
        if self._compare:  # the replaced plan's command at this state: σ = 0, θ̄ not advanced
            track_step(old.w1[k_old], old.w2[k_old], old.xi[k_old], 0.0, self.dt, q, v,
                       self._x, self._u_replaced)
        self.policy = nxt
        self.swapped = True
        self.swaps += 1
        self.swap_delay_ns = t_ns - nxt.start_ns
        return nxt

    def drop_plan(self) -> None:
        """Forget the active plan and hold the posture of the next state given (safe hold)."""
        self.policy = None
        self._next = None
        self._has_hold_target = False
        self._hold_next_posture = False

    def set_hold_target(self, target: np.ndarray) -> None:
        """Hold ``target`` (rad) from now on when no plan step is active."""
        np.copyto(self.hold_target, target)
        self._hold_integral[:] = 0.0
        self._has_hold_target = True

    def acceleration(self, t_ns: int, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Desired joint acceleration u (rad/s²) at ROS time ``t_ns`` for state (q, v).

        Returns a view of an internal buffer (valid until the next call).
        """
        self.swapped = False
        pol = self.policy if self._next is None else self._swap_if_due(t_ns, q, v)
        if pol is not None:
            k = pol.step_index(t_ns)
            if 0 <= k < pol.steps:
                self.step = k
                self.mode = "tracking"
                track_step(pol.w1[k], pol.w2[k], pol.xi[k], float(pol.gate[k]), self.dt,
                           q, v, self._x, self._u)
                if self.swapped:
                    self._measure_swap()
                return self._u
            if k >= pol.steps:               # plan finished: hold its final target
                self.set_hold_target(pol.final_target)
                self.policy = None
            elif self._hold_next_posture or not self._has_hold_target:
                self.set_hold_target(q)      # plan not started yet: hold where it was made from
                self._hold_next_posture = False
        elif not self._has_hold_target:
            self.set_hold_target(q)
        return self._hold(q, v)

    def _measure_swap(self) -> None:
        if not self._compare:
            self.swap_jump = float("nan")
            return
        du = self._du
        np.subtract(self._u, self._u_replaced, out=du)
        np.abs(du, out=du)
        self.swap_jump = float(du.max())
        if self.swap_jump > self.max_swap_jump:
            self.max_swap_jump = self.swap_jump

    def _hold(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        self.mode = "holding"
        self.step = -1
        # u = −K·[θ − ξ, θ̄, θ̇]; exact ZOH update of the hold integral, anti-windup clamp
        hold_step(self._K0, self._K1, self._K2, self.dt, self.hold_integral_limit, q, v,
                  self.hold_target, self._hold_integral, self._u)
        return self._u
