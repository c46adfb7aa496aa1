"""Stacking and masking outputs, byte for byte, on a small stack and image made here.

Restructuring code (issue 16 split `stacking.py` into a package) must not change what it writes.
The inputs are drawn with NumPy and OpenCV alone, so they do not move when the synthetic scanner
changes; the digests were recorded with the locked versions (requirements.lock) before the split.
When an output changes on purpose, record the new digest in the same commit and say why there.
"""

import hashlib

import cv2
import numpy as np

from scant_core.masking import MaskOptions, mask_image
from scant_core.stacking import StackOptions, focus_stack

STACK_DIGEST = "d681c0ce48fa6c19"  # 2026-12-18: per-slice finest level, bicubic tiles, full-res refinement (issue 19)
# MASK_DIGEST held when edge_fraction's default moved 0.3 -> 0.5 (2026-12-22): on this image's sharp edges
# the eroded working outline already reaches the edge, so the share decides nothing (docs/masking.md).
MASK_DIGEST = "9cb6a6102c6783fb"  # 2026-12-18: the outline from the distance threshold by default, not the forest (issue 19)


def _digest(*arrays: np.ndarray) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def _small_stack(n: int = 6, h: int = 240, w: int = 320) -> list[np.ndarray]:
    """A textured scene over a sloped depth, each slice sharp in its own band, magnified a little
    more per slice (a camera moving along its axis) and shifted by a sub-pixel amount."""
    rng = np.random.default_rng(11)
    texture = cv2.GaussianBlur(rng.random((h, w, 3)).astype(np.float32), (0, 0), 1.2)
    texture[::17] *= 0.4  # thin lines: fine detail that a smoothing blend would lose
    depth = np.linspace(0, n - 1, w, dtype=np.float32)[None, :].repeat(h, 0)
    slices = []
    for k in range(n):
        blur = np.abs(depth - k)
        out = np.zeros_like(texture)
        for level in range(n):
            sigma = 0.3 + 1.5 * level
            weight = np.clip(1 - np.abs(blur - level), 0, 1)[..., None]
            out += weight * cv2.GaussianBlur(texture, (0, 0), sigma)
        s = 1 + 0.004 * k
        A = np.array([[s, 0, (1 - s) * w / 2 + 0.3 * k], [0, s, (1 - s) * h / 2 - 0.2 * k]])
        out = cv2.warpAffine(out, A, (w, h), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
        slices.append(np.clip(out * 255, 0, 255).astype(np.uint8))
    return slices


def _dome_image(h: int = 300, w: int = 400) -> np.ndarray:
    """A pale dome with a vignette, a dark textured body, legs a few pixels wide and a pin."""
    rng = np.random.default_rng(12)
    yy, xx = np.mgrid[:h, :w].astype(np.float32)
    dome = 225 - 40 * (((xx - w / 2) / w) ** 2 + ((yy - h / 2) / h) ** 2)
    img = np.repeat(dome[..., None], 3, axis=2) * np.array([1.0, 0.97, 0.93], np.float32)
    body = np.zeros((h, w), np.uint8)
    cv2.ellipse(body, (w // 2, h // 2), (90, 45), 10, 0, 360, 255, -1)
    for a in (-50, -20, 20, 50):
        for side in (-1, 1):
            p0 = (w // 2 + a, h // 2)
            p1 = (w // 2 + a + 25 * np.sign(a), h // 2 + side * 110)
            cv2.line(body, p0, p1, 255, 4)
    cv2.line(body, (w // 2, 0), (w // 2, h // 2), 255, 2)
    tex = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), 1.5) * 60 + 50
    sel = body > 0
    img[sel] = np.stack([tex[sel], tex[sel] * 0.8, tex[sel] * 0.6], axis=1)
    img += rng.normal(0, 2.0, img.shape).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


def test_stacking_output_is_unchanged():
    res = focus_stack(_small_stack(), StackOptions())
    assert _digest(res.edof, res.depth) == STACK_DIGEST


def test_masking_output_is_unchanged():
    res = mask_image(_dome_image(), MaskOptions())
    assert _digest(res.mask) == MASK_DIGEST
