"""Focus stacking: a stack of slices along Z into one extended-depth-of-field (EDOF) image.

Two streaming passes over the slices, so memory does not grow with their number:

1. **Measure**, from the reference slice outwards. Each slice is decoded
   once; a sharpness score (variance of the 3x3 Laplacian per block at
   reduced scale) goes to the pre-filter; its transform to its neighbour
   towards the reference is estimated coarse to fine with ECC (affine: the
   magnification change along Z, shifts, small rotation), or set exactly from
   the scan geometry when it is known, along with an exposure gain and
   offset; its focus energy (the squared Laplacian averaged over a Gaussian
   window), measured on the slice resampled into the reference frame, is
   folded into a running maximum and its slice index.
2. **Blend.** The index map is cleaned (dropped slices reassigned, low-energy
   pixels, where noise would pick, filled from confident neighbours, a median
   against single-pixel picks). Each kept slice is decoded again,
   exposure-corrected, resampled into the reference frame, and its Laplacian
   pyramid is added to the output pyramid through the Gaussian pyramid of its
   hard mask. Collapsing gives the EDOF: away from transitions every pixel is
   its source's value, and transitions are blended per scale, which keeps
   seams and halos small.

Pixels a slice does not cover (after resampling) are never taken from it; the
record says which rectangle every slice covers. See docs/stacking.md.
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from .project import ProjectError, read_image


class StackingError(ValueError):
    """A stack that cannot be fused; the message says why."""


@dataclass
class StackOptions:
    drop_blurred: bool = True
    sharpness_threshold: float | None = None  # None: derived from the stack's own scores
    align: bool = True
    correct_exposure: bool = True
    reference: int | None = None  # index of the slice whose frame the output is in; None: the middle kept slice
    focus_sigma: float = 2.0  # px; smoothing of the focus energy
    align_width: int = 1400  # px; the finest alignment level is at most this wide
    pyramid_levels: int | None = None  # None: down to about 32 px
    workers: int = 2
    # Known scale from each slice's in-focus plane to the reference slice's image, about the image
    # centre (from the scanner geometry; see magnifications_for_stack). With a camera moving along
    # its axis, a global fit between slices compromises between depths; the focus plane's own
    # scale is exact. Requires ``reference``.
    magnifications: Sequence[float] | None = None
    # How the focus moved between slices, which decides how per-step scales compose (generic path):
    # "rail": the camera (or specimen) moved along the optical axis with the focus distance fixed,
    #   as on this scanner's Z slider and on macro rails. A slice's in-focus plane is then u_f in
    #   front of its own camera, and its scale into the reference image is u_f / (u_f + D_ref - D_k):
    #   neighbour steps add up in 1/s - 1, not in s. Multiplying them (what a plain chain does)
    #   is off by (n * step / u_f)^2, which at a 10 % magnification change is several pixels.
    # "lens": the focus ring moved (focus breathing): a plain chain of products.
    motion: str = "rail"
    # ECC runs on the images minus their Gaussian blur at this sigma (alignment-scale px): the
    # in-focus detail then drives each step, not the defocused content at other depths, whose
    # scale differs (2 MP x 30: mean per-step scale error 5.6 % -> 2.2 %, worst 37 % -> 8 %). 0: raw.
    align_highpass_sigma: float = 3.0

    def __post_init__(self):
        if self.motion not in ("rail", "lens"):
            raise StackingError(f"stacking motion {self.motion!r}: use 'rail' (camera or specimen moved along the "
                                "axis) or 'lens' (the focus ring turned)")


@dataclass
class SliceRecord:
    index: int
    source: str
    score: float | None = None
    noise_floor: float | None = None
    kept: bool = False
    reason: str | None = None
    transform: list | None = None  # 2x3, this slice -> reference frame (full-resolution pixels)
    gain: float = 1.0
    offset: float = 0.0


@dataclass
class StackResult:
    edof: np.ndarray
    depth: np.ndarray  # uint8/uint16 index of the source slice per pixel (into the input list)
    slices: list[SliceRecord]
    reference: int
    common_rect: tuple[int, int, int, int] | None  # x, y, w, h covered by every kept slice
    timings: dict = field(default_factory=dict)
    threshold: float | None = None
    passed_through: bool = False

    @property
    def kept(self) -> list[int]:
        return [s.index for s in self.slices if s.kept]

    def record(self) -> dict:
        return {
            "reference": self.reference, "threshold": self.threshold, "passed_through": self.passed_through,
            "common_rect": self.common_rect, "timings_s": {k: round(v, 4) for k, v in self.timings.items()},
            "slices": [asdict(s) for s in self.slices],
        }


# --------------------------------------------------------------------------- small pieces


def _grey(img: np.ndarray) -> np.ndarray:
    g = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    return np.multiply(g, 1.0 / (255.0 if img.dtype == np.uint8 else 65535.0), dtype=np.float32)  # one pass


def sharpness_score(grey: np.ndarray, block: int = 8) -> tuple[float, float]:
    """Variance of the 3x3 Laplacian (median-filtered grey, 0..255) where the slice is sharpest.

    Returned as (the 99.5th percentile of the per-block variances, the 10th
    percentile: the noise floor). A percentile, not the whole-image variance,
    so that a slice with only a leg tip in focus still scores high, while a
    slice with nothing in focus scores low even when its blurred silhouette
    fills the frame.
    """
    g = cv2.medianBlur(np.clip(grey * 255, 0, 255).astype(np.uint8), 3).astype(np.float32)
    lap = cv2.Laplacian(g, cv2.CV_32F, ksize=3)
    h, w = (lap.shape[0] // block) * block, (lap.shape[1] // block) * block
    if not (h and w):
        v = float(lap.var())
        return v, v
    blocks = lap[:h, :w].reshape(h // block, block, w // block, block).var(axis=(1, 3))
    return float(np.percentile(blocks, 99.5)), float(np.percentile(blocks, 10))


def focus_energy(grey: np.ndarray, sigma: float) -> np.ndarray:
    """Noise-robust focus measure: the squared 3x3 Laplacian, averaged over a Gaussian window.

    Averaging the energy (rather than denoising the image first) keeps the
    finest detail, which is what separates the sharpest slice from its
    neighbours, while noise averages out over the window.
    """
    lap = cv2.Laplacian(grey, cv2.CV_32F, ksize=3)
    cv2.multiply(lap, lap, dst=lap)  # in place, threaded
    return cv2.GaussianBlur(lap, (0, 0), sigma)


def auto_threshold(scores: Sequence[float], fraction: float = 0.15) -> float:
    """``fraction`` of the stack's best score.

    Measured on synthetic stacks: slices with nothing in focus score about 5 %
    of the best, slices with a small part in focus (the ends of the stack) 20 %
    or more.
    """
    return fraction * float(np.max(np.asarray(scores, float)))


def _affine3(m: np.ndarray) -> np.ndarray:
    return np.vstack([m, [0.0, 0.0, 1.0]])


def _scale_affine(m: np.ndarray, s: float) -> np.ndarray:
    """A transform estimated on images scaled by s, expressed in full-resolution pixels."""
    S = np.diag([s, s, 1.0])
    return (np.linalg.inv(S) @ _affine3(m) @ S)[:2]


def estimate_transform(moving: np.ndarray, fixed: np.ndarray, levels: int = 3,
                       init: np.ndarray | None = None) -> np.ndarray:
    """Affine 2x3 mapping ``moving`` pixel coordinates onto ``fixed`` (grey float32), coarse to fine.

    ECC maximises the correlation coefficient, so exposure differences do not
    matter; each level starts from the coarser one.
    """
    warp = np.eye(2, 3, dtype=np.float32) if init is None else init.astype(np.float32)
    pyr_m, pyr_f = [moving], [fixed]
    for _ in range(levels - 1):
        if min(pyr_m[-1].shape) < 64:
            break
        pyr_m.append(cv2.pyrDown(pyr_m[-1]))
        pyr_f.append(cv2.pyrDown(pyr_f[-1]))
    n = len(pyr_m)
    warp = _scale_affine(warp, 2.0 ** (n - 1)).astype(np.float32)  # into the coarsest level's pixels
    for lvl in range(n - 1, -1, -1):
        m, f = pyr_m[lvl], pyr_f[lvl]
        criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 60 if lvl else 40, 1e-5)
        try:
            # ECC's warp maps template pixels to input pixels: template = moving, input = fixed.
            _, warp = cv2.findTransformECC(m, f, warp.astype(np.float32), cv2.MOTION_AFFINE, criteria, None, 5)
        except cv2.error:
            pass  # keep the coarser estimate at this level
        if lvl:
            warp = _scale_affine(warp, 0.5).astype(np.float32)  # into the next finer level's pixels
    return warp.astype(np.float64)


def _centre_scaling(scale: float, shape) -> np.ndarray:
    """3x3 scaling about the image centre, in OpenCV pixel-index coordinates."""
    h, w = shape[:2]
    cx, cy = w / 2.0 - 0.5, h / 2.0 - 0.5  # the centre, with pixel centres at integer indices
    return np.array([[scale, 0.0, cx * (1 - scale)], [0.0, scale, cy * (1 - scale)], [0.0, 0.0, 1.0]])


def _rail_compose(to_parent: np.ndarray, step: np.ndarray, parent_sum: float, shape) -> tuple[np.ndarray, float]:
    """Chain ``step`` onto ``to_parent`` for a camera on a rail: the scale about the image centre
    becomes 1 / (1 + the sum of 1/s - 1 over the steps), rotation and shift chain as usual.

    Returns the slice's transform to the reference and its running sum.
    """
    # Centred coordinates -> pixel indices.
    C = np.array([[1.0, 0.0, shape[1] / 2.0 - 0.5], [0.0, 1.0, shape[0] / 2.0 - 0.5], [0.0, 0.0, 1.0]])
    Ci = np.linalg.inv(C)
    A = Ci @ step @ C
    s = float(np.sqrt(abs(np.linalg.det(A[:2, :2]))))
    total = parent_sum + (1.0 / s - 1.0)
    T = Ci @ to_parent @ C @ A
    T[:2, :2] *= (1.0 / (1.0 + total)) / np.sqrt(abs(np.linalg.det(T[:2, :2])))
    return C @ T @ Ci, total


def magnifications_for_stack(focus_distance_mm: float, pupil_distances_mm: Sequence[float], reference: int) -> list[float]:
    """Scale from each slice's in-focus plane to the reference slice's image.

    The plane in focus in slice k lies ``u_f`` in front of camera k, so
    ``u_f + D_ref - D_k`` in front of the reference camera: its image there is
    ``u_f / (u_f + D_ref - D_k)`` times as large.
    """
    d_ref = pupil_distances_mm[reference]
    return [focus_distance_mm / (focus_distance_mm + d_ref - d) for d in pupil_distances_mm]


def _gain_offset(moving: np.ndarray, fixed: np.ndarray, warp: np.ndarray) -> tuple[float, float]:
    """Exposure correction for moving -> fixed: match robust percentiles on the overlap."""
    h, w = fixed.shape
    warped = cv2.warpAffine(moving, warp.astype(np.float32), (w, h), flags=cv2.INTER_LINEAR, borderValue=-1.0)
    valid = warped >= 0
    if valid.mean() < 0.2:
        return 1.0, 0.0
    a, b = warped[valid], fixed[valid]
    pa, pb = np.percentile(a, [5, 95]), np.percentile(b, [5, 95])
    if pa[1] - pa[0] < 1e-3:
        return 1.0, 0.0
    g = (pb[1] - pb[0]) / (pa[1] - pa[0])
    o = pb[0] - g * pa[0]
    # Defocus changes percentiles a little; only a clear exposure change is corrected.
    if abs(g - 1.0) < 0.02 and abs(o) < 0.01:
        return 1.0, 0.0
    return float(g), float(o)


def _largest_common_rect(valid: np.ndarray) -> tuple[int, int, int, int] | None:
    """An axis-aligned rectangle (x, y, w, h) inside the valid area (convex: an intersection of slices).

    Starts from the bounding box and shaves off whichever border line has the
    most invalid pixels until none is left.
    """
    rows, cols = np.flatnonzero(valid.any(axis=1)), np.flatnonzero(valid.any(axis=0))
    if not len(rows) or not len(cols):
        return None
    r0, r1, c0, c1 = rows[0], rows[-1], cols[0], cols[-1]
    while r0 <= r1 and c0 <= c1:
        bad = {
            "top": int((~valid[r0, c0:c1 + 1]).sum()), "bottom": int((~valid[r1, c0:c1 + 1]).sum()),
            "left": int((~valid[r0:r1 + 1, c0]).sum()), "right": int((~valid[r0:r1 + 1, c1]).sum()),
        }
        side = max(bad, key=bad.get)
        if bad[side] == 0:
            return int(c0), int(r0), int(c1 - c0 + 1), int(r1 - r0 + 1)
        if side == "top":
            r0 += 1
        elif side == "bottom":
            r1 -= 1
        elif side == "left":
            c0 += 1
        else:
            c1 -= 1
    return None


def _snap(values: np.ndarray, allowed: np.ndarray) -> np.ndarray:
    """Each value replaced by the nearest of the sorted ``allowed`` values (no H x W x K temporary)."""
    pos = np.clip(np.searchsorted(allowed, values), 1, len(allowed) - 1) if len(allowed) > 1 else \
        np.zeros(values.shape, np.int64)
    if len(allowed) == 1:
        return np.full(values.shape, allowed[0])
    lo, hi = allowed[pos - 1], allowed[pos]
    return np.where(values - lo <= hi - values, lo, hi)


def _levels(shape, requested: int | None) -> int:
    if requested:
        return requested
    return int(max(1, min(8, np.floor(np.log2(min(shape[:2]) / 32.0)))))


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


# --------------------------------------------------------------------------- the stacker


class FocusStacker:
    def __init__(self, options: StackOptions | None = None):
        self.options = options or StackOptions()

    # ------------------------------------------------------------------ inputs

    @staticmethod
    def _name(src) -> str:
        return str(src) if not isinstance(src, np.ndarray) else "<array>"

    @staticmethod
    def _load(src) -> np.ndarray:
        if isinstance(src, np.ndarray):
            return src
        return read_image(Path(src))

    # ------------------------------------------------------------------ pass 1

    def _measure(self, sources: list) -> dict:
        """Pass 1, from the reference slice outwards: scores, transforms, gains, the focus argmax.

        Working outwards, each slice's neighbour towards the reference is
        already done, so every transform and every energy map lands directly in
        the reference frame (no resampling of the index map afterwards), and
        ECC's template is always the slice farther out, whose own in-focus
        detail then drives its transform.
        """
        opt = self.options
        n = len(sources)
        recs = [SliceRecord(i, self._name(src)) for i, src in enumerate(sources)]
        want = opt.reference if opt.reference is not None else n // 2
        order = [want] + list(range(want + 1, n)) + list(range(want - 1, -1, -1))
        to_ref: dict[int, np.ndarray] = {}
        gains: dict[int, tuple[float, float]] = {}
        smalls: dict[int, np.ndarray] = {}
        details: dict[int, np.ndarray] = {}  # the high-passed smalls ECC aligns
        rail_sum: dict[int, float] = {}  # rail motion: the running sum of 1/s - 1 towards the reference
        shape = dtype = scale = None
        ref = None
        best_e = best_i = common = None
        for i in order:
            rec = recs[i]
            try:
                img = self._load(sources[i])
            except ProjectError as exc:
                rec.reason = str(exc)
                continue
            if shape is None:
                shape, dtype = img.shape, img.dtype
                scale = min(1.0, opt.align_width / img.shape[1])
            elif img.shape != shape or img.dtype != dtype:
                rec.reason = (f"{rec.source}: {img.shape[1]}x{img.shape[0]} {img.dtype} differs from the stack's "
                              f"{shape[1]}x{shape[0]} {dtype}; skipped")
                continue
            grey = _grey(img)
            del img
            small = grey if scale == 1.0 else cv2.resize(grey, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
            detail = small - cv2.GaussianBlur(small, (0, 0), opt.align_highpass_sigma) \
                if opt.align_highpass_sigma > 0 and opt.align and opt.magnifications is None else small
            rec.score, rec.noise_floor = sharpness_score(
                cv2.resize(grey, None, fx=0.25, fy=0.25, interpolation=cv2.INTER_AREA))
            # The neighbour towards the reference that was read successfully.
            step = -1 if i > want else 1
            p = next((j for j in range(i + step, want + step, step) if j in to_ref), None) if ref is not None else None
            if ref is None:  # the first readable slice defines the frame
                ref = i
                T, (g, o) = np.eye(3), (1.0, 0.0)
                rail_sum[i] = 0.0
                if opt.magnifications is not None:
                    T = _centre_scaling(opt.magnifications[i], grey.shape)
            else:
                if p is None:
                    p = ref
                if opt.magnifications is not None:
                    T = _centre_scaling(opt.magnifications[i], grey.shape)
                    T_step = np.linalg.inv(to_ref[p]) @ T
                    w_small = _scale_affine(T_step[:2], 1.0 / scale) if scale != 1.0 else T_step[:2]
                else:
                    if opt.align:
                        w_small = estimate_transform(detail, details[p])
                        T_step = _affine3(_scale_affine(w_small, scale))
                    else:
                        w_small, T_step = np.eye(2, 3), np.eye(3)
                    if opt.motion == "rail" and opt.align:
                        T, rail_sum[i] = _rail_compose(to_ref[p], T_step, rail_sum[p], grey.shape)
                    else:
                        T = to_ref[p] @ T_step
                if opt.correct_exposure:
                    gs, os_ = _gain_offset(small, smalls[p], w_small)
                    pg, po = gains[p]
                    g, o = pg * gs, pg * os_ + po
                else:
                    g, o = 1.0, 0.0
            to_ref[i], gains[i] = T, (g, o)
            # Keep only what a later neighbour can still need: the reference and the newest.
            smalls = {k: v for k, v in smalls.items() if k == ref}
            smalls[i] = small
            details = {k: v for k, v in details.items() if k == ref}
            details[i] = detail
            h, w = grey.shape
            if not np.allclose(T, np.eye(3)):
                # Measured on the slice as it will be fused: resampled into the reference frame.
                grey = cv2.warpAffine(grey, T[:2].astype(np.float32), (w, h), flags=cv2.INTER_LINEAR,
                                      borderMode=cv2.BORDER_REFLECT)
                cover = cv2.warpAffine(np.ones((h, w), np.uint8), T[:2].astype(np.float32), (w, h),
                                       flags=cv2.INTER_NEAREST, borderValue=0)
                energy = focus_energy(grey, opt.focus_sigma)
                if g != 1.0:
                    energy *= g * g  # exposure-corrected energy
                outside = cover == 0
                energy[outside] = -1.0
                common = ~outside if common is None else (common & ~outside)
            else:
                energy = focus_energy(grey, opt.focus_sigma) * (g * g)  # exposure-corrected energy
            if best_e is None:
                best_e = energy
                best_i = np.full(energy.shape, i, np.int32)
            else:
                # In place with OpenCV (threaded, no temporaries): at 20 MP NumPy's where() was
                # most of the per-slice bookkeeping.
                better = cv2.compare(energy, best_e, cv2.CMP_GT)
                cv2.max(energy, best_e, dst=best_e)
                np.putmask(best_i, better, i)
            rec.kept = True  # provisionally; the pre-filter decides after all scores are in
        return {"records": recs, "to_ref": to_ref, "gains": gains, "best_e": best_e, "best_i": best_i,
                "shape": shape, "dtype": dtype, "reference": ref,
                "common": common if common is not None or best_e is None else np.ones(best_e.shape, bool)}

    # ------------------------------------------------------------------ index map

    def _clean_index(self, best_i: np.ndarray, best_e: np.ndarray, kept: list[int]) -> np.ndarray:
        kept_arr = np.array(sorted(kept))
        # Dropped slices hand their pixels to the nearest kept slice (in Z order).
        lut = _snap(np.arange(int(best_i.max()) + 1), kept_arr)
        idx = lut[best_i].astype(np.float32)
        # Where the best focus energy is near the noise floor (flat areas), noise picks the
        # slice: take the index from confident neighbours instead.
        floor = float(np.median(best_e[best_e >= 0])) if (best_e >= 0).any() else 0.0
        conf = (best_e > 3.0 * floor).astype(np.float32)
        if conf.mean() > 0.001:
            f = 0.25
            small_conf = cv2.resize(conf, None, fx=f, fy=f, interpolation=cv2.INTER_AREA)
            small_idx = cv2.resize(idx * conf, None, fx=f, fy=f, interpolation=cv2.INTER_AREA)
            num = cv2.GaussianBlur(small_idx, (0, 0), 6)
            den = cv2.GaussianBlur(small_conf, (0, 0), 6)
            fill = np.where(den > 1e-4, num / np.maximum(den, 1e-6), np.median(kept_arr))
            # Snapped to kept slices at the small scale, then enlarged: the same picks in these flat
            # areas, without a search per full-resolution pixel (2 s at 20 MP).
            fill = cv2.resize(_snap(fill, kept_arr).astype(np.float32), (idx.shape[1], idx.shape[0]),
                              interpolation=cv2.INTER_NEAREST)
            idx = np.where(conf > 0, idx, fill)
        idx = cv2.medianBlur(idx.astype(np.uint8) if idx.max() < 256 else idx.astype(np.float32), 5)
        return idx.astype(np.int32)

    # ------------------------------------------------------------------ pass 2

    def _blend(self, sources, kept, to_ref, gains, idx_ref, shape, dtype) -> np.ndarray:
        """Pass 2: each kept slice's Laplacian pyramid, weighted by its mask's, added into one pyramid.

        A slice contributes only near its own pixels, so its pyramid is built on the box around
        its mask grown by the pyramid's reach (4 * 2**levels px), warped straight into that box;
        boxes start on multiples of 2**levels, so their levels line up with the output's. Slices
        run two at a time while their boxes together fit one frame, one at a time otherwise:
        the peak memory is that of about one full-frame pyramid plus the output, whatever the
        number of slices (the issue's 1.5 GB at 20 MP).
        """
        opt = self.options
        h, w = shape[:2]
        levels = _levels(shape, opt.pyramid_levels)
        unit = 2 ** levels
        reach = 4 * unit
        top = 255.0 if dtype == np.uint8 else 65535.0
        sizes = [(h, w)]
        for _ in range(levels - 1):
            sizes.append(((sizes[-1][0] + 1) // 2, (sizes[-1][1] + 1) // 2))
        ch = shape[2:] if len(shape) == 3 else ()
        acc = [np.zeros(sz + ch, np.float32) for sz in sizes]
        lock = threading.Lock()
        budget = threading.Condition()
        in_use = [0]

        def box_of(k):
            rows = np.flatnonzero(cv2.reduce(((idx_ref == k).view(np.uint8)), 1, cv2.REDUCE_MAX).ravel())
            if not len(rows):
                return None
            cols = np.flatnonzero(cv2.reduce(((idx_ref == k).view(np.uint8)), 0, cv2.REDUCE_MAX).ravel())
            r0 = max((rows[0] - reach) // unit * unit, 0)
            c0 = max((cols[0] - reach) // unit * unit, 0)
            return r0, min(rows[-1] + reach + 1, h), c0, min(cols[-1] + reach + 1, w)

        def one(k):
            box = box_of(k)
            if box is None:
                return
            r0, r1, c0, c1 = box
            need = (r1 - r0) * (c1 - c0)
            with budget:
                while in_use[0] and in_use[0] + need > h * w:
                    budget.wait()
                in_use[0] += need
            try:
                src = self._load(sources[k])
                if np.allclose(to_ref[k], np.eye(3)):
                    img = src[r0:r1, c0:c1]
                else:
                    # Warp straight into the box: the transform shifted by the box origin.
                    T = to_ref[k].copy()
                    T[0, 2] -= c0
                    T[1, 2] -= r0
                    img = cv2.warpAffine(src, T[:2].astype(np.float32), (c1 - c0, r1 - r0), flags=cv2.INTER_LINEAR,
                                         borderMode=cv2.BORDER_REFLECT)
                del src
                img = img.astype(np.float32)
                g, o = gains[k]
                if (g, o) != (1.0, 0.0):
                    img *= g
                    img += o * top
                mask = (idx_ref[r0:r1, c0:c1] == k).astype(np.float32)
                lap = laplacian_pyramid(img, levels)
                del img
                gm = gaussian_pyramid(mask, levels)
                del mask
                for lp, m in zip(lap, gm):
                    lp *= m[..., None] if lp.ndim == 3 else m
                with lock:
                    for l, lp in enumerate(lap):
                        y, x = r0 >> l, c0 >> l
                        acc[l][y:y + lp.shape[0], x:x + lp.shape[1]] += lp
            finally:
                with budget:
                    in_use[0] -= need
                    budget.notify_all()

        with ThreadPoolExecutor(max_workers=max(1, opt.workers)) as pool:
            list(pool.map(one, kept))
        out = collapse(acc)
        del acc
        return np.clip(np.rint(out), 0, top).astype(dtype)

    # ------------------------------------------------------------------ entry

    def stack(self, sources: Sequence) -> StackResult:
        sources = list(sources)
        if not sources:
            raise StackingError("empty stack: give at least one image")
        opt = self.options
        t0 = time.perf_counter()
        m = self._measure(sources)
        t1 = time.perf_counter()
        recs: list[SliceRecord] = m["records"]
        good = [r for r in recs if r.score is not None]
        if not good:
            raise StackingError("no readable image in the stack: " + "; ".join(r.reason or r.source for r in recs))
        thr = None
        if opt.drop_blurred:
            thr = opt.sharpness_threshold if opt.sharpness_threshold is not None else \
                auto_threshold([r.score for r in good])
            for r in good:
                if r.score < thr:
                    r.kept, r.reason = False, f"sharpness {r.score:.3g} below threshold {thr:.3g}"
        kept = [r.index for r in good if r.kept]
        if len(kept) < 2:
            best = max(good, key=lambda r: r.score)
            img = self._load(sources[best.index])
            for r in good:
                r.kept = r is best
            best.reason = "passed through: fewer than two usable slices"
            best.transform = np.eye(3)[:2].tolist()
            depth = np.full(img.shape[:2], best.index, np.uint8 if best.index < 256 else np.uint16)
            return StackResult(img, depth, recs, best.index, (0, 0, img.shape[1], img.shape[0]),
                               {"measure": t1 - t0, "total": time.perf_counter() - t0}, thr, True)
        ref = m["reference"]
        if opt.magnifications is not None and ref != opt.reference:
            bad = recs[opt.reference]
            raise StackingError(f"{bad.source}: the reference slice is unreadable ({bad.reason or 'no image'}); "
                                "the known magnifications are relative to it: delete it and resume the scan to retake it")
        to_ref = {k: m["to_ref"][k] for k in kept}
        gains = {k: m["gains"][k] for k in kept}
        for k in kept:
            recs[k].transform = np.round(to_ref[k][:2], 8).tolist()
            recs[k].gain, recs[k].offset = round(gains[k][0], 6), round(gains[k][1], 6)
        idx_ref = self._clean_index(m["best_i"], m["best_e"], kept)
        h, w = m["shape"][:2]
        t2 = time.perf_counter()
        edof = self._blend(sources, kept, to_ref, gains, idx_ref, m["shape"], m["dtype"])
        t3 = time.perf_counter()
        depth = idx_ref.astype(np.uint8 if max(kept) < 256 else np.uint16)
        return StackResult(edof, depth, recs, ref, _largest_common_rect(m["common"]),
                           {"measure": t1 - t0, "index": t2 - t1, "blend": t3 - t2, "total": t3 - t0}, thr)


def focus_stack(sources: Sequence, options: StackOptions | None = None) -> StackResult:
    """Fuse a focus stack (paths or arrays, in Z order) into an EDOF image."""
    return FocusStacker(options).stack(sources)
