"""An independent focus stack for the stacking benchmark, made without scant_core.synthetic.

Written from a description of the kind of stack a third party would test with, not from the
project's renderer, so that the stacker is not scored on the very images it was tuned on:

* a texture: 1/f colour noise (equal power per octave, channels mixed by a random colour
  matrix), thin lines (1 px, antialiased) and printed text (``cv2.putText``, several sizes);
* a depth map with steps: terraces (rectangles and discs at constant depths) over a tilted
  plane, depth 0..1 across the stack's focus range;
* per slice, defocus from the depth map: a Gaussian blur whose sigma grows linearly with the
  distance between a pixel's depth and the slice's focus (thin lens, small-angle), rendered in
  layers from far to near (each depth layer's colour and coverage blurred and composited
  "over" the farther ones, so near terraces blur over far ones and not the reverse);
* per slice, a pure 2-D motion: an isotropic magnification change about the image centre
  (linear in the slice index) and a sub-pixel random walk of translation; slice 0 is the
  reference (its transform is the identity); sensor noise, 8-bit quantisation.

``make_stack`` returns the slices (uint8 RGB), the all-in-focus truth in slice 0's frame and
the true transforms (2 x 3, slice k pixel -> slice 0 pixel, OpenCV pixel-centre convention: the
same as ``SliceRecord.transform``), plus the depth map in slice 0's frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

WORDS = ("scant", "focus", "stack", "Coleoptera", "0.25 mm", "PCB R17", "tibia", "elytron", "LOT 4471",
         "ISO 100", "f/8", "x5.0", "holotype", "det. 2026", "C12 10uF", "#73-B")


PSF = 0.5  # px; the lens's own blur (sigma) where a pixel is in focus


@dataclass
class IndependentStack:
    slices: list  # uint8 H x W x 3, RGB, slice 0 first (focus nearest first)
    truth: np.ndarray  # uint8 H x W x 3: every pixel in focus, slice 0's frame
    transforms: list  # 2 x 3 float64 each: slice k pixel -> slice 0 pixel
    depth: np.ndarray  # float32 H x W, 0..1, slice 0's frame
    focus: np.ndarray  # each slice's focus depth (0..1)


def pink_noise(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """Colour 1/f noise, float32 H x W x 3 with each channel scaled to about 0..1."""
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.rfftfreq(w)[None, :]
    f = np.sqrt(fx * fx + fy * fy)
    amp = 1.0 / np.maximum(f, 1.0 / max(h, w))  # 1/f amplitude: equal power per octave in 2-D
    amp[0, 0] = 0.0
    chans = []
    for _ in range(3):
        spec = (rng.standard_normal(amp.shape) + 1j * rng.standard_normal(amp.shape)) * amp
        c = np.fft.irfft2(spec, s=(h, w)).astype(np.float32)
        c /= c.std() + 1e-12
        chans.append(c)
        del spec
    noise = np.stack(chans, axis=2)
    mix = np.eye(3) * 0.6 + rng.uniform(0.1, 0.4, (3, 3))  # correlated channels: colour, not three greys
    noise = (noise.reshape(-1, 3) @ mix.T.astype(np.float32)).reshape(h, w, 3)
    noise /= noise.std(axis=(0, 1), keepdims=True) + 1e-12
    return np.clip(0.5 + 0.16 * noise, 0.02, 0.98).astype(np.float32)


def texture(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """1/f colour noise, thin lines and printed text, float32 0..1."""
    tex = pink_noise(h, w, rng)
    area = h * w / 1e6
    for _ in range(int(60 * area) + 10):  # thin lines, 1 px
        p0 = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        ang, length = rng.uniform(0, np.pi), rng.uniform(0.03, 0.25) * max(h, w)
        p1 = (int(p0[0] + length * np.cos(ang)), int(p0[1] + length * np.sin(ang)))
        col = tuple(float(v) for v in (rng.uniform(0.0, 0.15, 3) if rng.random() < 0.6 else rng.uniform(0.85, 1.0, 3)))
        cv2.line(tex, p0, p1, col, 1, cv2.LINE_AA)
    fonts = (cv2.FONT_HERSHEY_SIMPLEX, cv2.FONT_HERSHEY_PLAIN, cv2.FONT_HERSHEY_DUPLEX, cv2.FONT_HERSHEY_COMPLEX_SMALL)
    unit = max(h, w) / 1728.0  # text sizes scale with the frame
    for _ in range(int(40 * area) + 8):  # printed text, mostly small
        word = WORDS[int(rng.integers(len(WORDS)))]
        scale = float(rng.choice([0.4, 0.5, 0.7, 1.0, 1.6])) * unit
        org = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        col = tuple(float(v) for v in (rng.uniform(0.0, 0.12, 3) if rng.random() < 0.7 else rng.uniform(0.9, 1.0, 3)))
        cv2.putText(tex, word, org, fonts[int(rng.integers(len(fonts)))], scale, col,
                    max(1, int(round(unit * (1 if scale < 1.2 * unit else 2)))), cv2.LINE_AA)
    return np.clip(tex, 0.0, 1.0)


def depth_map(h: int, w: int, rng: np.random.Generator, levels: int) -> np.ndarray:
    """Terraces over a tilted plane, quantised to ``levels`` depths in 0..1 (the layers)."""
    yy, xx = np.mgrid[:h, :w].astype(np.float32)
    a = rng.uniform(0, 2 * np.pi)
    d = 0.5 + 0.5 * (np.cos(a) * (xx / w - 0.5) + np.sin(a) * (yy / h - 0.5)) / 0.71
    for _ in range(9):  # terraces: steps in depth with sharp edges
        val = float(rng.uniform(0, 1))
        if rng.random() < 0.5:
            x0, y0 = int(rng.integers(0, w * 0.8)), int(rng.integers(0, h * 0.8))
            x1, y1 = x0 + int(rng.uniform(0.1, 0.35) * w), y0 + int(rng.uniform(0.1, 0.35) * h)
            d[y0:y1, x0:x1] = val
        else:
            c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
            r = int(rng.uniform(0.05, 0.15) * min(h, w))
            m = np.zeros((h, w), np.uint8)
            cv2.circle(m, c, r, 1, -1)
            d[m > 0] = val
    d = np.clip(d, 0.0, 1.0)
    return (np.round(d * (levels - 1)) / (levels - 1)).astype(np.float32)


def blur(img: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur; wide ones on a reduced copy (the result is smooth at that scale anyway)."""
    if sigma < 0.3:
        return img.copy()
    if sigma < 3.0:
        return cv2.GaussianBlur(img, (0, 0), sigma)
    f = 1
    while sigma / f > 3.0:
        f *= 2
    if f == 1:
        return cv2.GaussianBlur(img, (0, 0), sigma)
    h, w = img.shape[:2]
    small = cv2.resize(img, (max(1, w // f), max(1, h // f)), interpolation=cv2.INTER_AREA)
    # The reduction already averaged f x f pixels (sigma about f / sqrt(12) each way).
    rest = np.sqrt(max(sigma * sigma - (f * f) / 12.0, 0.25)) / f
    small = cv2.GaussianBlur(small, (0, 0), rest)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)


def true_transforms(n: int, w: int, h: int, rng: np.random.Generator, magnification: float,
                    walk_px: float) -> list[np.ndarray]:
    """Slice k pixel -> slice 0 pixel: slice k is magnified by 1 + magnification * k / (n - 1)
    about the image centre, and shifted by a random walk (``walk_px`` per step, each axis)."""
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    t = np.zeros(2)
    out = []
    for k in range(n):
        if k:
            t = t + rng.normal(0.0, walk_px, 2)
        s = 1.0 + magnification * k / max(n - 1, 1)
        # x0 = c + (xk - c) / s + t
        out.append(np.array([[1 / s, 0.0, cx - cx / s + t[0]], [0.0, 1 / s, cy - cy / s + t[1]]]))
    return out


def _world(width: int, height: int, n: int, rng: np.random.Generator, magnification: float, walk_px: float,
           levels: int):
    """The true transforms, the world's margin round slice 0's frame, its texture and depth map,
    drawn from ``rng`` in this order (``make_stack`` and ``stack_depth`` share it)."""
    T = true_transforms(n, width, height, rng, magnification, walk_px)
    corners = np.array([[0, 0, 1], [width - 1, 0, 1], [0, height - 1, 1], [width - 1, height - 1, 1]], float).T
    reach = max(float(np.abs(t @ corners - corners[:2]).max()) for t in T)
    m = int(np.ceil(reach)) + 8  # the world is slice 0's frame with this margin all round
    H, W = height + 2 * m, width + 2 * m
    tex = texture(H, W, rng)
    return T, m, tex, depth_map(H, W, rng, levels)


def stack_depth(width: int, height: int, n: int, seed: int = 0, *, magnification: float = 0.05,
                walk_px: float = 0.35, levels: int = 14) -> np.ndarray:
    """``make_stack(...).depth`` without rendering the slices (for stacks saved before the depth
    was): the same draws, so the same map."""
    _, m, _, depth = _world(width, height, n, np.random.default_rng(seed), magnification, walk_px, levels)
    return depth[m:m + height, m:m + width].copy()


def make_stack(width: int, height: int, n: int, seed: int = 0, *, magnification: float = 0.05,
               walk_px: float = 0.35, max_blur: float | None = None, levels: int = 14,
               noise: float = 1.5, occlusion: bool = True) -> IndependentStack:
    """The stack (see the module's docstring). ``max_blur``: the blur sigma (px) between depth 0
    and 1 (default 0.8 % of the width); ``noise``: sensor noise sigma in 8-bit levels."""
    rng = np.random.default_rng(seed)
    T, m, tex, depth = _world(width, height, n, rng, magnification, walk_px, levels)
    H, W = depth.shape
    B = 0.008 * width if max_blur is None else max_blur
    focus = np.linspace(0.0, 1.0, n)
    layers = np.unique(depth)[::-1]  # far (1) to near (0): near layers are composited last
    masks = [(depth == v).astype(np.float32) for v in layers]
    slices = []
    for k in range(n):
        out = np.zeros((H, W, 4), np.float32)  # premultiplied colour and coverage
        for v, a in zip(layers, masks):
            sig = np.hypot(PSF, B * abs(float(v) - focus[k]))  # the lens's own PSF plus defocus
            rgba = blur(np.dstack([tex * a[..., None], a]), sig)
            if occlusion:
                out *= (1.0 - rgba[..., 3:4])
            out += rgba
        # Where a blurred near layer's edge uncovers a far layer that was occluded there, the
        # layers' coverage sums to less than one: normalised, not darkened.
        out = out[..., :3] / np.maximum(out[..., 3:4], 1e-6)
        A = T[k].copy()
        A[:, 2] += m  # slice k pixel -> world pixel
        img = cv2.warpAffine(out, A, (width, height), flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP,
                             borderMode=cv2.BORDER_REFLECT)
        img = img * 255.0 + rng.normal(0.0, noise, img.shape).astype(np.float32)
        slices.append(np.clip(np.rint(img), 0, 255).astype(np.uint8))
        del out, img
    # In focus is as sharp as the lens draws: the texture through its own PSF.
    truth = np.clip(np.rint(blur(tex, PSF)[m:m + height, m:m + width] * 255.0), 0, 255).astype(np.uint8)
    return IndependentStack(slices, truth, T, depth[m:m + height, m:m + width].copy(), focus)


def corner_error(found, true, width: int, height: int) -> float:
    """The largest distance (px) between two slice -> reference transforms at the frame's corners."""
    c = np.array([[0, 0, 1], [width - 1, 0, 1], [0, height - 1, 1], [width - 1, height - 1, 1]], float).T
    return float(np.linalg.norm(np.asarray(found)[:2] @ c - np.asarray(true)[:2] @ c, axis=0).max())


if __name__ == "__main__":  # a quick look: python benchmarks/independent_stack.py OUTDIR
    import sys
    from pathlib import Path

    out = Path(sys.argv[1] if len(sys.argv) > 1 else "/tmp/indep")
    out.mkdir(parents=True, exist_ok=True)
    st = make_stack(864, 576, 10)
    for k, s in enumerate(st.slices):
        cv2.imwrite(str(out / f"s{k:02d}.png"), s[:, :, ::-1])
    cv2.imwrite(str(out / "truth.png"), st.truth[:, :, ::-1])
