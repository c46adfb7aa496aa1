"""Pass 2, the blend: each kept slice resampled into the reference frame, its finest pyramid level
copied into the output's where its mask is, and its Laplacian pyramid added at half resolution
through the Gaussian pyramid of its mask; the pyramids and the per-block bookkeeping it runs on."""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Callable

import cv2
import numpy as np

from .options import StackingError, StackOptions


def _levels(shape, requested: int | None) -> int:
    if requested:
        return requested
    return int(max(1, min(8, np.floor(np.log2(min(shape[:2]) / 32.0)))))


# The finest level's resampling: bicubic. Bilinear softens the finest texture by up to half a
# pixel's width (at half-pixel offsets), which every pixel of a resampled slice pays: on the
# independent stack (2 MP x 10) an oracle composite (true depth, true transforms) scores 29.8 dB
# bilinear and 31.3 dB bicubic.
RESAMPLE = cv2.INTER_CUBIC
_MARGIN = 8  # px; round a tile, for the pyramid's filters
_PAIRED = np.array([5.0, 10.0, 1.0], np.float32) / 16  # pyrDown's taps on an image enlarged twice by repetition
_BLOCK = 64  # px; where each slice's pixels are is noted per block of the index map
_TILE = 2  # blocks; a slice is resampled at full resolution only in the tiles (128 px) its mask touches
# From 3000 px wide (half-size index map) one block: tiles hug the masks closer (20 MP x 30 independent
# stack: 2.0 frames resampled instead of 2.65, margins included). Not below, where the tiles' other
# offsets would move the resampling's fixed-point rounding and so the stacking digest.
_TILE_LARGE = 1


def _presence(idx: np.ndarray, top: int, block: int) -> np.ndarray:
    """Which slices have pixels in each ``block`` x ``block`` block: bool, blocks down x across x slices."""
    h, w = idx.shape
    nbx = -(-w // block)
    key = (np.arange(w, dtype=np.int32) // block * top)[None, :]
    rows = []
    for r0 in range(0, h, block):  # one band of blocks at a time: no frame-sized temporaries
        counts = np.bincount((key + idx[r0:r0 + block]).ravel(), minlength=nbx * top)
        rows.append(counts.reshape(nbx, top) > 0)
    return np.stack(rows)


def _tiles(present: np.ndarray, block: int, tile: int, shape) -> list[tuple[int, int, int, int]]:
    """Rectangles (r0, r1, c0, c1) covering the blocks marked in ``present`` (blocks down x
    across), in tiles of ``tile`` blocks, neighbouring tiles of a tile row merged into one."""
    h, w = shape
    nby, nbx = present.shape
    ty, tx = -(-nby // tile), -(-nbx // tile)
    padded = np.zeros((ty * tile, tx * tile), bool)
    padded[:nby, :nbx] = present
    marked = padded.reshape(ty, tile, tx, tile).any(axis=(1, 3))
    step = tile * block
    out = []
    for r in range(ty):
        cols = np.flatnonzero(marked[r])
        if not len(cols):
            continue
        breaks = np.flatnonzero(np.diff(cols) > 1)
        for a, b in zip(np.r_[0, breaks + 1], np.r_[breaks, len(cols) - 1]):
            out.append((r * step, min((r + 1) * step, h), int(cols[a]) * step, min((int(cols[b]) + 1) * step, w)))
    return out


def _warp_tile_float(src: np.ndarray, T: np.ndarray, tile) -> np.ndarray:
    """``src`` resampled (bicubic, in float) through ``T`` (its pixels -> the frame's) into the frame's
    ``tile`` (r0, r1, c0, c1): only the source pixels the tile reads are converted to float
    (OpenCV's float bicubic takes two thirds of the time of its 8-bit one, and keeps the
    fractions the 8-bit result rounds away)."""
    r0, r1, c0, c1 = tile
    h, w = src.shape[:2]
    back = np.linalg.inv(T)[:2] @ np.array([[c0, c1, c0, c1], [r0, r0, r1, r1], [1, 1, 1, 1]], float)

    def span(lo, hi, n):
        # The source range [lo, hi) the tile reads (with cubic's reach), and where the border's
        # reflection (BORDER_REFLECT) puts what lies beyond it: the crop must then reach the border.
        a, b = max(lo, 0), min(hi, n)
        if lo < 0:
            b = max(b, min(1 - lo, n))
        if hi > n:
            a = min(a, max(2 * n - hi - 1, 0))
        return a, b

    x0, x1 = span(int(np.floor(back[0].min())) - 3, int(np.ceil(back[0].max())) + 4, w)
    y0, y1 = span(int(np.floor(back[1].min())) - 3, int(np.ceil(back[1].max())) + 4, h)
    Tt = T @ np.array([[1.0, 0.0, x0], [0.0, 1.0, y0], [0.0, 0.0, 1.0]])
    Tt[0, 2] -= c0
    Tt[1, 2] -= r0
    return cv2.warpAffine(src[y0:y1, x0:x1].astype(np.float32), Tt[:2].astype(np.float32), (c1 - c0, r1 - r0),
                          flags=RESAMPLE, borderMode=cv2.BORDER_REFLECT)


def _warp_near(half: np.ndarray, Th: np.ndarray, mine: np.ndarray, box, reach: int) -> np.ndarray:
    """A slice's half-resolution image resampled (bicubic) into ``box`` (R0, R1, C0, C1, half-resolution
    pixels; ``Th`` maps the slice's half-resolution pixels into it), but only within ``reach`` of
    the blocks its mask touches (``mine``: blocks of _BLOCK full-resolution pixels); zero elsewhere.

    The pyramid weighs the box's pixels by the Gaussian pyramid of the mask, which is zero
    farther than that from it, so what lies there never reaches the output: on the independent
    20 MP x 30 stack the boxes add up to 17.6 frames, the pixels within reach of a mask to 7.4.
    In float (OpenCV's float bicubic takes two thirds of the time of its 8-bit one, and keeps
    the fractions the 8-bit result rounded away)."""
    R0, R1, C0, C1 = box
    b = _BLOCK // 2  # a block in half-resolution pixels
    grow = -(-reach // b)
    near = cv2.dilate(mine.view(np.uint8), np.ones((2 * grow + 1, 2 * grow + 1), np.uint8)).view(bool)
    src = half.astype(np.float32)
    out = np.zeros((R1 - R0, C1 - C0) + half.shape[2:], np.float32)
    for r0, r1, c0, c1 in _tiles(near, b, 1, (near.shape[0] * b, near.shape[1] * b)):
        r0, r1, c0, c1 = max(r0, R0), min(r1, R1), max(c0, C0), min(c1, C1)
        if r1 <= r0 or c1 <= c0:
            continue
        Tt = Th.copy()  # into this run's pixels
        Tt[0, 2] -= c0 - C0
        Tt[1, 2] -= r0 - R0
        out[r0 - R0:r1 - R0, c0 - C0:c1 - C0] = cv2.warpAffine(src, Tt[:2].astype(np.float32), (c1 - c0, r1 - r0),
                                                               flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    return out


def laplacian_pyramid(img: np.ndarray, levels: int) -> list[np.ndarray]:
    """Laplacian pyramid, built in place over the Gaussian one (``img`` itself becomes level 0)."""
    g = [img]
    for _ in range(levels - 1):
        g.append(cv2.pyrDown(g[-1]))
    for i in range(levels - 1):
        g[i] -= cv2.pyrUp(g[i + 1], dstsize=(g[i].shape[1], g[i].shape[0]))
    return g


def gaussian_pyramid(img: np.ndarray, levels: int) -> list[np.ndarray]:
    g = [img]
    for _ in range(levels - 1):
        g.append(cv2.pyrDown(g[-1]))
    return g


def collapse(pyr: list[np.ndarray]) -> np.ndarray:
    img = pyr[-1]
    for lap in reversed(pyr[:-1]):
        img = cv2.pyrUp(img, dstsize=(lap.shape[1], lap.shape[0])) + lap
    return img


def blend(sources, kept, to_ref, gains, idx, shape, dtype, idx_half=None, *, options: StackOptions,
          load: Callable[[object], tuple[np.ndarray, bool]], detail: np.ndarray | None = None) -> np.ndarray:
    """Pass 2: the Laplacian-pyramid blend of the kept slices through their hard masks.

    The finest level of that blend takes, at every pixel, its own slice's finest detail,
    L0(S) = S - U(P(S)) of the slice S resampled into the reference frame, computed in the
    tiles its mask touches (with a margin for the filters); all coarser levels are the same
    blend run at half resolution on the half-resolution slices, with the masks' Gaussian
    pyramids from P(mask) down:

        EDOF = U(blend at half resolution) + sum over slices of mask * L0(slice)

    (until 2026-12-18 the finest level was the hard composite C's, C - U(P(C)), which holds C's
    step at every seam: contour lines where the index switches often). ``detail`` (0..1 at the
    energy map's scale) fades the finest level where it is noise alone, and tiles where it is 0
    are not resampled at full resolution at all. A slice's half-
    resolution pyramid is built on the box around its mask grown by the pyramid's reach
    (4 * 2**levels px), warped straight into that box; boxes start on multiples of
    2**levels, so their levels line up with the output's. Slices run two at a time.

    ``load`` reads a source: the image, and whether its channels are in BGR order.
    """
    opt = options
    h, w = shape[:2]
    levels = max(1, _levels(shape, opt.pyramid_levels) - 1)  # of the half-resolution blend
    unit = 2 ** levels
    reach = 4 * unit
    top = 255.0 if dtype == np.uint8 else 65535.0
    hh, hw = (h + 1) // 2, (w + 1) // 2
    sizes = [(hh, hw)]
    for _ in range(levels - 1):
        sizes.append(((sizes[-1][0] + 1) // 2, (sizes[-1][1] + 1) // 2))
    ch = shape[2:] if len(shape) == 3 else ()
    acc = [np.zeros(sz + ch, np.float32) for sz in sizes]
    # The output's finest pyramid level: each pixel's own slice's (8-bit: in 16 bit with six
    # fractional bits, half the memory traffic of float).
    _L0_TYPE = cv2.CV_16S if dtype == np.uint8 else cv2.CV_32F
    _FIX = 64.0 if dtype == np.uint8 else 1.0
    finest = np.zeros(shape, np.int16 if dtype == np.uint8 else np.float32)
    present = _presence(idx, int(max(kept)) + 1, _BLOCK)
    # Blocks where the finest level is faded out entirely (``detail`` 0: no slice has detail
    # above the noise, the dome round a specimen): no slice is resampled there at full resolution.
    textured = None
    if detail is not None:
        nby, nbx = present.shape[:2]
        d = cv2.dilate(detail, np.ones((3, 3), np.uint8))  # a block's own pixels and its filters' reach
        k = int(round(w / d.shape[1]))  # the energy map's reduction (1 or 2)
        b = _BLOCK // k if d.shape == (h // k, w // k) and _BLOCK % k == 0 else 0
        if not b:
            d, b = cv2.resize(d, (w, h), interpolation=cv2.INTER_NEAREST), _BLOCK
        d = cv2.copyMakeBorder(d, 0, max(nby * b - d.shape[0], 0), 0, max(nbx * b - d.shape[1], 0),
                               cv2.BORDER_REPLICATE)[:nby * b, :nbx * b]
        textured = d.reshape(nby, b, nbx, b).max(axis=(1, 3)) > 1e-3
    lock = threading.Lock()
    turn = threading.Condition()
    order = {k: n for n, k in enumerate(kept)}
    added = [0]  # slices added to the pyramid so far: they are added in order, so that the
    # float sums, and so the output, do not depend on the threads' timing
    stack_bgr = [None]  # the channel order of the output so far (that of the first slice read)
    D = np.diag([0.5, 0.5, 1.0])  # full-resolution pixels -> pyrDown's

    def corrected(img, g):
        if g == 1.0:
            return img
        return np.clip(np.rint(img.astype(np.float32) * g), 0, top).astype(dtype)

    def one(k):
        try:
            contribute(k)
        finally:
            with turn:
                while added[0] != order[k]:
                    turn.wait()
                added[0] += 1
                turn.notify_all()

    def contribute(k):
        src, bgr = load(sources[k])
        if src.shape != tuple(shape):  # pass 1 read large frames' files as grey: their channels show here
            raise StackingError(f"{sources[k]}: {src.shape[1]}x{src.shape[0]} with "
                                f"{src.shape[2] if src.ndim == 3 else 1} channels differs from the stack's {w}x{h} "
                                f"with {shape[2] if len(shape) == 3 else 1}: convert or remove it")
        with lock:
            if stack_bgr[0] is None:
                stack_bgr[0] = bgr
        if src.ndim == 3 and bgr != stack_bgr[0]:  # a list mixing files and arrays
            src = src[..., [2, 1, 0, 3][:src.shape[2]]]
        T = to_ref[k]
        identity = np.allclose(T, np.eye(3))
        g = gains[k]
        # The finest level, tile by tile: only where this slice's mask is.
        mine = present[:, :, k]
        for r0, r1, c0, c1 in _tiles(mine if textured is None else mine & textured, _BLOCK,
                                     _TILE if idx_half is None else _TILE_LARGE, (h, w)):
            # Resampled with a margin for the pyramid's filters (even, so that the tile's
            # pyrDown samples the frame's own even pixels).
            a0, a1, b0, b1 = max(r0 - _MARGIN, 0), min(r1 + _MARGIN, h), max(c0 - _MARGIN, 0), min(c1 + _MARGIN, w)
            if identity:
                img = corrected(src[a0:a1, b0:b1], g)
            elif idx_half is not None:
                img = _warp_tile_float(src, T, (a0, a1, b0, b1))
                if g != 1.0:
                    img *= g
            else:
                Tt = T.copy()
                Tt[0, 2] -= b0
                Tt[1, 2] -= a0
                img = corrected(cv2.warpAffine(src, Tt[:2].astype(np.float32), (b1 - b0, a1 - a0), flags=RESAMPLE,
                                               borderMode=cv2.BORDER_REFLECT), g)
            fixed = cv2.multiply(img, _FIX, dtype=_L0_TYPE)
            lap = cv2.subtract(fixed, cv2.pyrUp(cv2.pyrDown(fixed), dstsize=(b1 - b0, a1 - a0)))
            lap = lap[r0 - a0:r0 - a0 + (r1 - r0), c0 - b0:c0 - b0 + (c1 - c0)]
            m = (idx[r0:r1, c0:c1] == k).view(np.uint8)
            # In place, only where the mask is; under the lock all the same: a masked copy
            # loads, blends and stores whole vectors, so neighbouring pixels of another
            # slice, written meanwhile, would be lost.
            with lock:
                cv2.copyTo(lap, m, finest[r0:r1, c0:c1])
        # The half-resolution blend, on the box round the mask.
        rows, cols = np.flatnonzero(mine.any(axis=1)), np.flatnonzero(mine.any(axis=0))
        if not len(rows):
            return
        # The box, at half resolution: the blocks holding the mask, grown by the reach.
        R0 = max((rows[0] * _BLOCK // 2 - reach) // unit * unit, 0)
        C0 = max((cols[0] * _BLOCK // 2 - reach) // unit * unit, 0)
        R1 = min((rows[-1] + 1) * _BLOCK // 2 + reach, hh)
        C1 = min((cols[-1] + 1) * _BLOCK // 2 + reach, hw)
        half = cv2.pyrDown(src)
        del src
        Th = D @ T @ np.linalg.inv(D)
        Th[0, 2] -= C0
        Th[1, 2] -= R0
        # Cubic: a linear resampling at this scale would soften the next level's detail.
        if idx_half is None:
            img = cv2.warpAffine(half, Th[:2].astype(np.float32), (C1 - C0, R1 - R0), flags=cv2.INTER_CUBIC,
                                 borderMode=cv2.BORDER_REFLECT).astype(np.float32)
        else:
            img = _warp_near(half, Th, mine, (R0, R1, C0, C1), reach)
        del half
        if g != 1.0:
            img *= g
        if idx_half is not None:
            # The index is the half-resolution one enlarged twice, so pyrDown of its mask
            # is that mask filtered by [5, 10, 1] / 16 (pyrDown's taps, summed in pairs):
            # no full-resolution mask (80 MB a slice at 20 MP) to build.
            mask = cv2.sepFilter2D((idx_half[R0:R1, C0:C1] == k).astype(np.float32), -1, _PAIRED, _PAIRED)
            if mask.shape != (R1 - R0, C1 - C0):  # an odd frame: its last row or column
                mask = cv2.copyMakeBorder(mask, 0, R1 - R0 - mask.shape[0], 0, C1 - C0 - mask.shape[1],
                                          cv2.BORDER_REPLICATE)
        else:
            full_mask = (idx[2 * R0:min(2 * R1, h), 2 * C0:min(2 * C1, w)] == k).astype(np.float32)
            mask = cv2.pyrDown(full_mask, dstsize=(C1 - C0, R1 - R0))
            del full_mask
        lap = laplacian_pyramid(img, levels)
        del img
        gm = gaussian_pyramid(mask, levels)
        del mask
        for lp, m in zip(lap, gm):
            lp *= m[..., None] if lp.ndim == 3 else m
        with turn:
            while added[0] != order[k]:
                turn.wait()
        for lvl, lp in enumerate(lap):
            y, x = R0 >> lvl, C0 >> lvl
            acc[lvl][y:y + lp.shape[0], x:x + lp.shape[1]] += lp

    with ThreadPoolExecutor(max_workers=max(1, opt.workers)) as pool:
        list(pool.map(one, kept))
    coarse = collapse(acc)
    del acc
    up = cv2.pyrUp(coarse, dstsize=(w, h))
    del coarse
    odt = cv2.CV_8U if dtype == np.uint8 else cv2.CV_16U
    if detail is None or not (detail < 0.999).any():
        out = cv2.addWeighted(up, 1.0, finest, 1.0 / _FIX, 0.0, dtype=odt)
    else:
        # Where no slice had detail above the noise, the finest level is one slice's noise and no
        # signal: faded out there (``detail``: 0..1, at the energy map's scale).
        keep = cv2.resize(detail, (w, h), interpolation=cv2.INTER_LINEAR) if detail.shape != (h, w) else detail
        out = np.empty(shape, dtype)

        def band(r0, up=up, finest=finest):  # in bands: no more frame-sized float images
            r1 = min(r0 + 256, h)
            k = keep[r0:r1]
            f = finest[r0:r1].astype(np.float32)
            f *= (k[..., None] if f.ndim == 3 else k) * (1.0 / _FIX)
            out[r0:r1] = cv2.add(up[r0:r1], f, dtype=odt)

        # The bands are independent: two at a time (this tail ran on one core).
        with ThreadPoolExecutor(max_workers=max(1, opt.workers)) as pool:
            list(pool.map(band, range(0, h, 256)))
    del up, finest
    if stack_bgr[0] and out.ndim == 3:
        out = cv2.cvtColor(out, cv2.COLOR_BGR2RGB if out.shape[2] == 3 else cv2.COLOR_BGRA2RGBA)
    return out
