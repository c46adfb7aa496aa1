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


def value_noise(points: np.ndarray, frequency: float, seed: int) -> np.ndarray:
    """Smooth value noise in [0, 1) at world points (N, 3), feature size 1/frequency."""
    p = np.asarray(points, dtype=np.float64) * frequency
    i0 = np.floor(p)
    f = (p - i0).astype(np.float32)
    f = f * f * (3.0 - 2.0 * f)  # smoothstep: no visible lattice creases
    i0 = i0.astype(np.int64)
    x0, y0, z0 = i0[:, 0], i0[:, 1], i0[:, 2]
    fx, fy, fz = f[:, 0], f[:, 1], f[:, 2]
    out = np.zeros(len(p), dtype=np.float32)
    for dx in (0, 1):
        wx = fx if dx else 1.0 - fx
        for dy in (0, 1):
            wy = fy if dy else 1.0 - fy
            for dz in (0, 1):
                wz = fz if dz else 1.0 - fz
                out += wx * wy * wz * _hash(x0 + dx, y0 + dy, z0 + dz, seed)
    return out


def fractal_noise(points: np.ndarray, base_frequency: float, octaves: int, seed: int, gain: float = 0.6) -> np.ndarray:
    """Sum of octaves of value noise, normalised to [0, 1]."""
    total = np.zeros(len(points), dtype=np.float32)
    amp, norm, freq = 1.0, 0.0, base_frequency
    for k in range(octaves):
        total += amp * value_noise(points, freq, seed + 101 * k)
        norm += amp
        amp *= gain
        freq *= 2.0
    return total / norm
