"""Solid (3D) procedural texture: hashed value noise, seeded and non-repeating.

A solid texture needs no UV layout and looks the same from every view, which
is what photogrammetry needs: a surface point has one colour.
"""

from __future__ import annotations

import numpy as np

_M1, _M2, _M3 = np.uint32(0x8DA6B343), np.uint32(0xD8163841), np.uint32(0xCB1AB31F)


def _hash(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray, seed: int) -> np.ndarray:
    """Integer lattice -> uniform [0, 1); no period within any practical range."""
    h = (ix.astype(np.uint32) * _M1) ^ (iy.astype(np.uint32) * _M2) ^ (iz.astype(np.uint32) * _M3)
    h ^= np.uint32(seed * 0x9E3779B1 & 0xFFFFFFFF)
    h ^= h >> np.uint32(15)
    h *= np.uint32(0x2C1B3C6D)
    h ^= h >> np.uint32(12)
    h *= np.uint32(0x297A2D39)
    h ^= h >> np.uint32(15)
    return h.astype(np.float32) * np.float32(1.0 / 4294967296.0)


def seed_word(seed) -> np.ndarray:
    """The seed's word that :func:`_hash` XORs in, for one seed or an array of them (one per point)."""
    return np.asarray(np.asarray(seed, np.int64).astype(np.uint64) * np.uint64(0x9E3779B1)
                      & np.uint64(0xFFFFFFFF), np.uint32)


def value_noise(points: np.ndarray, frequency, seed) -> np.ndarray:
    """Smooth value noise in [0, 1) at world points (N, 3), feature size 1/frequency.

    ``frequency`` and ``seed`` may also be arrays with one entry per point (several materials'
    noise in one call: the same bits as a call per material, with far fewer array operations)."""
    freq = np.asarray(frequency, np.float64)
    p = np.asarray(points, dtype=np.float64) * (freq[:, None] if freq.ndim else freq)
    i0 = np.floor(p)
    f = (p - i0).astype(np.float32)
    f = f * f * (3.0 - 2.0 * f)  # smoothstep: no visible lattice creases
    i0 = i0.astype(np.int64)
    fx, fy, fz = f[:, 0], f[:, 1], f[:, 2]
    # :func:`_hash` of the eight corners, its lattice products shared between them: (i + 1) * M is
    # i * M + M modulo 2^32, and the seed's XOR folds into the z term. Same bits, a third of the work.
    hx0 = i0[:, 0].astype(np.uint32) * _M1
    hy0 = i0[:, 1].astype(np.uint32) * _M2
    hz0 = i0[:, 2].astype(np.uint32) * _M3
    s = seed_word(seed)
    hx, hy = (hx0, hx0 + _M1), (hy0, hy0 + _M2)
    hz = (hz0 ^ s, (hz0 + _M3) ^ s)
    wx, wy, wz = (1.0 - fx, fx), (1.0 - fy, fy), (1.0 - fz, fz)
    n = len(p)
    out = np.zeros(n, dtype=np.float32)
    h, tmp = np.empty(n, np.uint32), np.empty(n, np.uint32)
    val, w = np.empty(n, np.float32), np.empty(n, np.float32)
    for dx in (0, 1):
        for dy in (0, 1):
            hxy = hx[dx] ^ hy[dy]
            wxy = wx[dx] * wy[dy]
            for dz in (0, 1):
                np.bitwise_xor(hxy, hz[dz], out=h)
                _mix(h, tmp, val)
                np.multiply(wxy, wz[dz], out=w)  # the order of the original wx * wy * wz * hash
                w *= val
                out += w
    return out


def _mix(h: np.ndarray, tmp: np.ndarray, out: np.ndarray) -> np.ndarray:
    """:func:`_hash`'s avalanche steps on ``h`` in place, then its [0, 1) float into ``out``."""
    for shift, mul in ((15, 0x2C1B3C6D), (12, 0x297A2D39)):
        np.right_shift(h, np.uint32(shift), out=tmp)
        h ^= tmp
        h *= np.uint32(mul)
    np.right_shift(h, np.uint32(15), out=tmp)
    h ^= tmp
    out[...] = h
    out *= np.float32(1.0 / 4294967296.0)
    return out


def fractal_noise(points: np.ndarray, base_frequency, octaves: int, seed, gain: float = 0.6) -> np.ndarray:
    """Sum of octaves of value noise, normalised to [0, 1] (``base_frequency`` and ``seed``: as in
    :func:`value_noise`, one value or one per point)."""
    total = np.zeros(len(points), dtype=np.float32)
    amp, norm, freq = 1.0, 0.0, base_frequency
    for k in range(octaves):
        total += amp * value_noise(points, freq, np.asarray(seed, np.int64) + 101 * k)
        norm += amp
        amp *= gain
        freq = freq * 2.0  # not in place: ``base_frequency`` may be the caller's array
    return total / norm
