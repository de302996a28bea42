"""Deterministic random numbers for compiled code (xoshiro256**, seeded by splitmix64).

numba's ``np.random`` keeps one hidden global state per thread, which makes a job's result
depend on what ran before it in the same worker. The planner instead carries its own state
(a uint64[4] array), so a given seed reproduces the same search wherever it runs.
"""

from __future__ import annotations

import numpy as np
from numba import njit, uint64

_MASK = (1 << 64) - 1


def make_state(seed: int) -> np.ndarray:
    """Fresh generator state from a non-negative integer seed (splitmix64 expansion)."""
    x = seed & _MASK
    out = np.empty(4, dtype=np.uint64)
    for i in range(4):
        x = (x + 0x9E3779B97F4A7C15) & _MASK
        z = x
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK
        out[i] = z ^ (z >> 31)
    return out


@njit(cache=True, nogil=True, inline="always")
def _rotl(x: np.uint64, k: int) -> np.uint64:
    return (x << uint64(k)) | (x >> uint64(64 - k))


@njit(cache=True, nogil=True)
def next_u64(s: np.ndarray) -> np.uint64:
    """Next 64-bit output; advances ``s`` in place."""
    result = _rotl(s[1] * uint64(5), 7) * uint64(9)
    t = s[1] << uint64(17)
    s[2] ^= s[0]
    s[3] ^= s[1]
    s[1] ^= s[2]
    s[0] ^= s[3]
    s[2] ^= t
    s[3] = _rotl(s[3], 45)
    return result


@njit(cache=True, nogil=True)
def uniform(s: np.ndarray) -> float:
    """Uniform float in [0, 1) with 53 random bits."""
    return float(next_u64(s) >> uint64(11)) * (1.0 / 9007199254740992.0)


@njit(cache=True, nogil=True)
def normal(s: np.ndarray) -> float:
    """Standard normal variate (Box-Muller; one of the pair is discarded for simplicity)."""
    u1 = uniform(s)
    u2 = uniform(s)
    if u1 < 1e-300:
        u1 = 1e-300
    return np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * np.pi * u2)
