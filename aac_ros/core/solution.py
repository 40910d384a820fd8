"""The solved policy and value of an AAC problem: :class:`AACSolution`, whatever sweep made it.

Every solver (:func:`aac_ros.core.riccati.solve`, :func:`aac_ros.core.dense.solve_dense`,
:func:`~aac_ros.core.riccati.retarget`, :func:`~aac_ros.core.riccati.replan`) returns one. It
also rolls the policy out (:meth:`AACSolution.expected_trajectory`) and fills the coupled
kernel's lazy value Hessians (:func:`aac_ros.core.sweep_kernels.coupled_value_hessians`).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from aac_ros.core.aac_problem import joint_to_state_index, zoh
from aac_ros.core.sweep_kernels import coupled_value_hessians, rollout_separable


@dataclass
class AACSolution:
    """Policy ``u_k = w1_k + w2_k x`` and value ``V_k(x) = x'P_k x − 2 s_k'x + c_k``.

    For a separable problem the gains are kept compact (``K_joint`` (T, J, 3) in per-joint
    order, ``P_joint`` (T+1, J, 3, 3)); ``w2`` and ``P`` expand them on first use.

    The coupled kernel does not store the T+1 value Hessians (84 MB at n = 30) nor ``Quu``
    while sweeping: it keeps ``P_0`` and, on the first access of ``P`` or ``Quu``, re-runs the
    same sweep on the problem's arrays (kept by reference, like ``gate`` and ``k``) to fill
    them — bit-identical to storing them the first time. Do not modify the problem's arrays in
    place before reading ``P``.
    """

    dt: float
    n: int
    w1: np.ndarray                       # (T, n)
    s: np.ndarray                        # (T+1, 3n) stacked order
    const: np.ndarray                    # (T+1,)
    gate: np.ndarray                     # (T,)
    _k: Optional[np.ndarray]             # (T, 3n) drift, stacked order (None: from _k_joint)
    _w2: Optional[np.ndarray] = None     # (T, n, 3n)
    _P: Optional[np.ndarray] = None      # (T+1, 3n, 3n)
    K_joint: Optional[np.ndarray] = None  # (T, J, 3)
    P_joint: Optional[np.ndarray] = None  # (T+1, J, 3, 3)
    _Quu: Optional[np.ndarray] = None    # (T, n, n) coupled, or (T, J) separable
    _P0: Optional[np.ndarray] = field(default=None, repr=False)        # (3n, 3n) P_0 when P is lazy
    _P_source: Optional[tuple] = field(default=None, repr=False)       # coupled sweep inputs for P
    _k_joint: Optional[np.ndarray] = field(default=None, repr=False)   # (T, n, 3) drift, per joint
    _numpy: bool = field(default=False, repr=False)  # from the numpy path: no kernel on its methods

    @property
    def steps(self) -> int:
        return self.w1.shape[0]

    @property
    def separable(self) -> bool:
        return self.K_joint is not None

    @property
    def w2(self) -> np.ndarray:
        """Feedback gains (T, n, 3n), ``w2 = −K``."""
        if self._w2 is None:
            T, n = self.steps, self.n
            w2 = np.zeros((T, n, 3 * n))
            K = np.broadcast_to(self.K_joint, (T, n, 3))
            j = np.arange(n)
            for c in range(3):
                w2[:, j, c * n + j] = -K[:, :, c]
            self._w2 = w2
        return self._w2

    @property
    def k(self) -> np.ndarray:
        """Drift held over each step (T, 3n), stacked order."""
        if self._k is None:
            self._k = _stacked(self._k_joint, self.n)
        return self._k

    def _fill_lazy(self) -> None:
        if self._P_source is not None and (self._P is None or self._Quu is None):
            self._P, self._Quu = coupled_value_hessians(self._P_source)

    @property
    def Quu(self) -> Optional[np.ndarray]:
        """``h q + B'P̃B`` per step: (T, n, n) coupled, (T, J) separable (for the feed-forward)."""
        if self._Quu is None:
            self._fill_lazy()
        return self._Quu

    @property
    def P(self) -> np.ndarray:
        """Value Hessians (T+1, 3n, 3n)."""
        if self._P is None:
            self._fill_lazy()
        if self._P is None:
            T, n = self.steps, self.n
            perm = joint_to_state_index(n)
            P = np.zeros((T + 1, 3 * n, 3 * n))
            Pj = np.broadcast_to(self.P_joint, (T + 1, n, 3, 3))
            for j in range(n):
                idx = perm[3 * j:3 * j + 3]
                P[:, idx[:, None], idx[None, :]] = Pj[:, j]
            self._P = P
        return self._P

    def value(self, x: np.ndarray, step: int = 0) -> float:
        """Expected cost-to-go ``V_k(x)`` from state x at step k."""
        x = np.asarray(x, float)
        T = self.steps
        if self._P is None and self._P0 is not None and step in (0, -(T + 1)):
            Pk = self._P0                      # no need to fill the lazy P for the initial value
        else:
            Pk = self.P[step]
        return float(x @ Pk @ x - 2 * self.s[step] @ x + self.const[step])

    def control(self, x: np.ndarray, step: int) -> np.ndarray:
        """``u_k = w1_k + w2_k x``."""
        return self.w1[step] + self.w2[step] @ np.asarray(x, float)

    def expected_trajectory(self, x0: np.ndarray) -> np.ndarray:
        """Mean state trajectory (T+1, 3n) from ``x0`` under the policy (noise has zero mean)."""
        x0 = np.asarray(x0, float)
        n, T = self.n, self.steps
        if x0.shape != (3 * n,):
            raise ValueError(f"x0 has shape {x0.shape}, expected ({3 * n},)")
        if self.separable:
            perm = joint_to_state_index(n)
            xj = x0[perm].reshape(n, 3)
            K = np.ascontiguousarray(np.broadcast_to(self.K_joint, (T, n, 3)))
            if self._k_joint is not None:
                kj = self._k_joint
            else:
                kj = np.ascontiguousarray(self.k[:, perm].reshape(T, n, 3))
            out = rollout_separable(self.dt, xj, K, self.w1, kj, self.gate, fast=not self._numpy)
            X = np.empty((T + 1, 3 * n))
            X[:, perm] = out.reshape(T + 1, 3 * n)
            return X
        return _rollout_coupled(self.dt, x0, self.w1, self.w2, self.k, self.gate)


def _stacked(arr_joint: np.ndarray, n: int) -> np.ndarray:
    """(T, n, 3) per-joint order → (T, 3n) stacked order."""
    return np.ascontiguousarray(np.swapaxes(arr_joint, 1, 2)).reshape(arr_joint.shape[0], 3 * n)


def _rollout_coupled(h, x0, w1, w2, k, gate):
    T, n = w1.shape
    X = np.empty((T + 1, 3 * n))
    X[0] = x0
    cache: dict[float, tuple] = {}
    for t in range(T):
        g = float(gate[t])
        if g not in cache:
            cache[g] = zoh(h, n, g)
        A, B, D = cache[g]
        u = w1[t] + w2[t] @ X[t]
        X[t + 1] = A @ X[t] + B @ u + D @ k[t]
    return X
