r"""Compiled per-tick kernels of the 1 kHz path (the controller's law, one call each).

Each replaces a dozen small numpy operations (≈ 0.5–1 µs apiece, more with cold caches
between ticks) by one numba call on preallocated buffers; the arithmetic is the same,
written out in the same order as the numpy reference it replaced, so results agree to the
last bits (``test/test_policy.py`` and ``test/test_model.py`` check them against that
reference and against independent computations). Nothing here allocates.

* :func:`track_step` — ``u = w1_k + w2_k x`` with ``x = [θ, θ̄, θ̇]``, then the exact ZOH update
  of the integral state ``θ̄ ← θ̄ + σ_k (h(θ − ξ_k) + h²/2 θ̇ + h³/6 u)``.
* :func:`hold_step` — ``u = −K0 (θ − ξ) − K1 θ̄_hold − K2 θ̇``, the same ZOH update of the hold
  integral, clamped to ``±limit``.
* :func:`midstep_state` — ``(θ + h/2 θ̇ + h²/8 u, θ̇ + h/2 u)``.
* :func:`clip_count` — ``τ = clip(raw, lo, hi)`` and the number of clipped joints (−1 and
  ``τ = 0`` if any entry of ``raw`` is NaN or ±inf).
* :func:`state_check` — is a joint state finite and inside its plausibility window.
* :func:`decode_joint_state` — stamp, θ, θ̇ from a ``JointState``'s CDR bytes (the layout
  learnt by :class:`aac_ros.cdr.JointStateDecoder`).
"""
from __future__ import annotations

import numpy as np

try:  # numba is a hard dependency; keep the module importable (and correct) without it
    import numba

    _njit = numba.njit(cache=True, nogil=True, fastmath=False)
except ImportError:  # pragma: no cover
    def _njit(f):
        return f


@_njit
def track_step(w1k: np.ndarray, w2k: np.ndarray, xik: np.ndarray, sigma: float, h: float,
               q: np.ndarray, v: np.ndarray, x: np.ndarray, u: np.ndarray) -> None:
    """One tracking tick: fills ``x`` (θ and θ̇ parts) and ``u``; advances θ̄ (``x[n:2n]``)."""
    n = q.shape[0]
    m = 3 * n
    for j in range(n):
        x[j] = q[j]
        x[2 * n + j] = v[j]
    for j in range(n):
        acc = 0.0
        for c in range(m):
            acc += w2k[j, c] * x[c]
        u[j] = acc + w1k[j]
    if sigma != 0.0:
        h2 = 0.5 * h * h
        h3 = h * h * h / 6.0
        for j in range(n):
            e = (q[j] - xik[j]) * h + v[j] * h2 + u[j] * h3
            x[n + j] += e * sigma


@_njit
def hold_step(K0: float, K1: float, K2: float, h: float, limit: float, q: np.ndarray,
              v: np.ndarray, target: np.ndarray, integral: np.ndarray, u: np.ndarray) -> None:
    """One holding tick: ``u`` from the steady-state gains; advances and clamps ``integral``."""
    n = q.shape[0]
    h2 = 0.5 * h * h
    h3 = h * h * h / 6.0
    for j in range(n):
        e = q[j] - target[j]
        uj = e * -K0 - integral[j] * K1 - v[j] * K2
        u[j] = uj
        ib = integral[j] + (e * h + v[j] * h2 + uj * h3)
        integral[j] = min(max(ib, -limit), limit)


@_njit
def midstep_state(h: float, q: np.ndarray, v: np.ndarray, u: np.ndarray, qm: np.ndarray,
                  vm: np.ndarray) -> None:
    """``qm = θ + h/2 θ̇ + h²/8 u``, ``vm = θ̇ + h/2 u`` (the ZOH model's mid-step state)."""
    for j in range(q.shape[0]):
        qm[j] = (u[j] * (h / 4) + v[j]) * (h / 2) + q[j]
        vm[j] = u[j] * (h / 2) + v[j]


@_njit
def clip_count(raw: np.ndarray, lo: np.ndarray, hi: np.ndarray, out: np.ndarray) -> int:
    """``out = clip(raw, lo, hi)``; returns how many entries were outside ``[lo, hi]``.

    If any entry of ``raw`` is not finite, ``out`` is set to 0 everywhere and −1 is returned:
    a NaN compares false with both bounds and would otherwise pass through the clip.
    """
    k = 0
    for j in range(raw.shape[0]):
        r = raw[j]
        if not np.isfinite(r):
            for i in range(raw.shape[0]):
                out[i] = 0.0
            return -1
        if r > hi[j]:
            out[j] = hi[j]
            k += 1
        elif r < lo[j]:
            out[j] = lo[j]
            k += 1
        else:
            out[j] = r
    return k


STATE_OK, STATE_NOT_FINITE, STATE_POSITION_OUT_OF_RANGE, STATE_VELOCITY_OUT_OF_RANGE = 0, 1, 2, 3


@_njit
def state_check(q: np.ndarray, v: np.ndarray, q_lo: np.ndarray, q_hi: np.ndarray,
                v_max: np.ndarray) -> int:
    """Classify a joint state: :data:`STATE_OK` if every θ_j, θ̇_j is finite with
    ``q_lo_j ≤ θ_j ≤ q_hi_j`` and ``|θ̇_j| ≤ v_max_j``; else the first problem found
    (:data:`STATE_NOT_FINITE` before any range problem)."""
    n = q.shape[0]
    for j in range(n):
        if not (np.isfinite(q[j]) and np.isfinite(v[j])):
            return STATE_NOT_FINITE
    for j in range(n):
        if q[j] < q_lo[j] or q[j] > q_hi[j]:
            return STATE_POSITION_OUT_OF_RANGE
    for j in range(n):
        if abs(v[j]) > v_max[j]:
            return STATE_VELOCITY_OUT_OF_RANGE
    return STATE_OK


#: :func:`decode_joint_state`'s answer for bytes that do not match the learnt layout
NOT_DECODED = np.iinfo(np.int64).min


@_njit
def _u32(data, o: int) -> int:
    return (np.int64(data[o]) | (np.int64(data[o + 1]) << 8) | (np.int64(data[o + 2]) << 16)
            | (np.int64(data[o + 3]) << 24))


@_njit
def decode_joint_state(data: bytes, prefix: np.ndarray, layout: np.ndarray, index: np.ndarray,
                       scratch: np.ndarray, q: np.ndarray, v: np.ndarray) -> int:
    """Stamp (ns) of a ``sensor_msgs/JointState`` CDR message, θ and θ̇ gathered into ``q``, ``v``.

    ``layout`` = ``[size, m, position offset, velocity offset, velocity count offset]`` and
    ``prefix`` (the bytes from offset 12: frame id, names, position count) were learnt from an
    earlier message (:class:`aac_ros.cdr.JointStateDecoder`); ``q[j] = position[index[j]]``.
    ``scratch`` (uint8, 16 m, 8-byte aligned) takes the two float64 arrays, which CDR places at
    4 (mod 8) in the buffer. Returns :data:`NOT_DECODED` (nothing written) unless ``data`` is
    little-endian CDR of exactly that layout.
    """
    size, m, pos, vel, vel_count = layout[0], layout[1], layout[2], layout[3], layout[4]
    if len(data) != size or data[0] != 0 or data[1] != 1 or _u32(data, vel_count) != m:
        return NOT_DECODED
    for i in range(prefix.shape[0]):
        if data[12 + i] != prefix[i]:
            return NOT_DECODED
    sec = _u32(data, 4)
    if sec >= 2 ** 31:                    # int32
        sec -= 2 ** 32
    for i in range(8 * m):
        scratch[i] = data[pos + i]
        scratch[8 * m + i] = data[vel + i]
    f = scratch.view(np.float64)
    for j in range(index.shape[0]):
        q[j] = f[index[j]]
        v[j] = f[m + index[j]]
    return sec * 1_000_000_000 + _u32(data, 8)


def warm_up() -> None:
    """Compile (or load from the cache) every kernel once, on tiny inputs."""
    z = np.zeros(1)
    decode_joint_state(bytes(16), np.zeros(0, np.uint8), np.zeros(5, np.int64),
                       np.zeros(1, np.intp), np.zeros(16, np.uint8), np.zeros(1), np.zeros(1))
    track_step(z, np.zeros((1, 3)), z, 1.0, 1e-3, z, z, np.zeros(3), np.zeros(1))
    hold_step(1.0, 1.0, 1.0, 1e-3, 1.0, z, z, z, np.zeros(1), np.zeros(1))
    midstep_state(1e-3, z, z, z, np.zeros(1), np.zeros(1))
    clip_count(z, z - 1.0, z + 1.0, np.zeros(1))
    state_check(z, z, z - 1.0, z + 1.0, z + 1.0)
