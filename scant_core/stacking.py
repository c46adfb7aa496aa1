"""Focus stacking: a stack of slices along Z into one extended-depth-of-field (EDOF) image.

Two streaming passes over the slices, so memory does not grow with their number:

1. **Measure**, from the reference slice outwards. Each slice is decoded
   once; a sharpness score (variance of the 3x3 Laplacian per block at
   reduced scale) goes to the pre-filter; its transform to its neighbour
   towards the reference is estimated by inverse-compositional Gauss-Newton
   (affine: the magnification change along Z, shifts, small rotation), or set
   exactly from the scan geometry when it is known, along with an exposure
   gain; its focus energy (the squared Laplacian averaged over a Gaussian
   window) is resampled into the reference frame and folded into a running
   maximum and its slice index. Only the alignment is sequential: pool
   threads decode and measure the next slices meanwhile.
2. **Blend.** The index map is cleaned (dropped slices reassigned, low-energy
   pixels, where noise would pick, filled from confident neighbours, a median
   against single-pixel picks). Each kept slice is decoded again,
   exposure-corrected and resampled into the reference frame: at full
   resolution only in the tiles its mask touches, for the hard composite C,
   and at half resolution on the box round its mask, where its Laplacian
   pyramid is added to the output's through the Gaussian pyramid of its mask.
   The EDOF is C - U(P(C)) + U(that blend): the Laplacian-pyramid blend of
   the hard masks, whose finest level is each pixel's own slice's detail.
   Away from transitions every pixel is its source's value, and transitions
   are blended per scale, which keeps seams and halos small.

Pixels a slice does not cover (after resampling) are never taken from it; the
record says which rectangle every slice covers. See docs/stacking.md.
"""

from __future__ import annotations

import ctypes
import threading
import time
from contextlib import contextmanager
from functools import lru_cache
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
from threadpoolctl import threadpool_limits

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
    # Alignment runs on the images minus their Gaussian blur at this sigma (alignment-scale px): the
    # in-focus detail then drives each step, not the defocused content at other depths, whose
    # scale differs (2 MP x 30: mean per-step scale error 5.6 % -> 2.2 %, worst 37 % -> 8 %). 0: raw.
    align_highpass_sigma: float = 3.0
    # Scale of the focus-energy and index maps; None: 0.5 for frames 3000 px wide or more, else 1.
    energy_scale: float | None = None

    def __post_init__(self):
        if self.energy_scale is not None and not 0.1 <= self.energy_scale <= 1.0:
            raise StackingError(f"stacking energy_scale {self.energy_scale}: use a value from 0.1 to 1 (or none)")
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


# --------------------------------------------------------------------------- memory

_GLIBC_LOCK = threading.Lock()
_GLIBC_USERS = [0]


@lru_cache(maxsize=1)
def _glibc():
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return None
    return libc if hasattr(libc, "mallopt") and hasattr(libc, "malloc_trim") else None


@contextmanager
def _freed_pages_reused():
    """While stacking, glibc serves every allocation from its heap and keeps what is freed.

    By default each frame-sized array (a decoded slice, a warped box) is a fresh mmap that is
    unmapped when freed, so every pass over it faults its pages in again: 1.2 million faults,
    a quarter of the CPU time, at 20 MP x 30. Afterwards the defaults come back and the kept
    memory is returned. Elsewhere than glibc this does nothing.
    """
    libc = _glibc()
    if libc is None:
        yield
        return
    M_TRIM_THRESHOLD, M_MMAP_MAX = -1, -4
    with _GLIBC_LOCK:
        _GLIBC_USERS[0] += 1
        if _GLIBC_USERS[0] == 1:
            libc.mallopt(M_MMAP_MAX, 0)
            libc.mallopt(M_TRIM_THRESHOLD, 1 << 30)
    try:
        yield
    finally:
        with _GLIBC_LOCK:
            _GLIBC_USERS[0] -= 1
            if _GLIBC_USERS[0] == 0:
                libc.mallopt(M_MMAP_MAX, 65536)  # glibc's defaults
                libc.mallopt(M_TRIM_THRESHOLD, 128 * 1024)
                libc.malloc_trim(0)


# --------------------------------------------------------------------------- small pieces


def _grey(img: np.ndarray, bgr: bool = False) -> np.ndarray:
    """Luma, in the image's own dtype (8 or 16 bit: a quarter or half of float's memory traffic)."""
    if img.ndim == 2:
        return img
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if bgr else cv2.COLOR_RGBA2GRAY)
    return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if bgr else cv2.COLOR_RGB2GRAY)


def _unit(img: np.ndarray) -> np.ndarray:
    """float32 in 0..1."""
    return np.multiply(img, 1.0 / (255.0 if img.dtype == np.uint8 else 65535.0), dtype=np.float32)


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


def _squared_laplacian(grey: np.ndarray) -> np.ndarray:
    """The squared 3x3 Laplacian as float32, in units of the image's range squared (8-bit input
    through 16-bit integers: a quarter of float's memory traffic)."""
    if grey.dtype == np.uint8:
        lap = cv2.Laplacian(grey, cv2.CV_16S, ksize=3)
        return cv2.multiply(lap, lap, dtype=cv2.CV_32F, scale=1.0 / 255**2)
    sq = cv2.Laplacian(grey, cv2.CV_32F, ksize=3)
    cv2.multiply(sq, sq, dst=sq, scale=1.0 / 65535**2 if grey.dtype == np.uint16 else 1.0)
    return sq


def focus_energy(grey: np.ndarray, sigma: float, scale: float = 1.0) -> np.ndarray:
    """Noise-robust focus measure: the squared 3x3 Laplacian, averaged over a Gaussian window.

    Averaging the energy (rather than denoising the image first) keeps the
    finest detail, which is what separates the sharpest slice from its
    neighbours, while noise averages out over the window. With ``scale`` < 1
    the energy is area-averaged down before the window (``sigma`` stays in
    full-resolution pixels): the Laplacian still sees the finest detail.
    """
    return _energy_map(grey, sigma, scale)


def _energy_map(grey: np.ndarray, sigma: float, e: float, T: np.ndarray | None = None,
                band: int = 128) -> np.ndarray:
    """``focus_energy`` of ``grey`` resampled through ``T`` (bilinear, into the same frame), at
    scale ``e``. For ``e`` of 1 or 0.5 it is computed in bands of rows, a row of margin either
    side: each band's resampling, Laplacian, square and reduction stay in cache, where the
    whole-frame steps each wrote an 80 MB float image at 20 MP (56 against 30 ms a slice).
    """
    h, w = grey.shape
    if e not in (1.0, 0.5) or h < 4:
        if T is not None:
            grey = cv2.warpAffine(grey, T[:2].astype(np.float32), (w, h), flags=cv2.INTER_LINEAR,
                                  borderMode=cv2.BORDER_REFLECT)
        sq = _squared_laplacian(grey)
        if e != 1.0:
            sq = cv2.resize(sq, (round(w * e), round(h * e)), interpolation=cv2.INTER_AREA)
        return cv2.GaussianBlur(sq, (0, 0), sigma * e)
    k = int(round(1 / e))
    band = band // k * k
    out = np.empty((h // k, w // k), np.float32)
    for r0 in range(0, h // k * k, band):
        r1 = min(r0 + band, h // k * k)
        a0, a1 = max(r0 - 1, 0), min(r1 + 1, h)  # a row either side for the Laplacian
        if T is None:
            rows = grey[a0:a1]
        else:
            Tb = T[:2].copy()
            Tb[1, 2] -= a0  # into the band's rows
            rows = cv2.warpAffine(grey, Tb.astype(np.float32), (w, a1 - a0), flags=cv2.INTER_LINEAR,
                                  borderMode=cv2.BORDER_REFLECT)
        sq = _squared_laplacian(rows)[r0 - a0:r0 - a0 + (r1 - r0)]
        if k == 1:
            out[r0:r1] = sq
        else:
            cv2.resize(sq[:, :w // k * k], (w // k, (r1 - r0) // k), dst=out[r0 // k:r1 // k],
                       interpolation=cv2.INTER_AREA)
    return cv2.GaussianBlur(out, (0, 0), sigma * e)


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


def _align_level(moving: np.ndarray, fixed: np.ndarray, warp: np.ndarray, iterations: int,
                 tol: float, keep: float = 0.2) -> np.ndarray:
    """One level of ``estimate_transform``: inverse-compositional Gauss-Newton on the affine warp.

    The template is ``moving``: its gradients, steepest-descent rows and Gauss-Newton matrix are
    computed once, on the ``keep`` fraction of its pixels with the strongest gradient (the
    others carry almost no information about the warp), so an iteration is one resampling of
    ``fixed`` at those pixels, an exposure fit and one 6 x N product. Coordinates are centred on
    the image, which keeps the matrix well conditioned.
    """
    h, w = moving.shape
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    gx = cv2.Sobel(moving, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
    gy = cv2.Sobel(moving, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
    mag = cv2.magnitude(gx, gy)
    mag[:2], mag[-2:], mag[:, :2], mag[:, -2:] = -1, -1, -1, -1  # Sobel's borders
    flat = mag.reshape(-1)
    sample = flat[:: max(1, flat.size // 100_000)]
    thr = np.partition(sample, int((1.0 - keep) * (len(sample) - 1)))[int((1.0 - keep) * (len(sample) - 1))]
    sel = np.flatnonzero(flat > max(thr, 0.0))
    if len(sel) < 64:
        return warp  # no texture to align on
    ys, xs = np.divmod(sel, w)
    X = (xs - cx).astype(np.float32)
    Y = (ys - cy).astype(np.float32)
    px, py = xs.astype(np.float32), ys.astype(np.float32)
    rows = -(-len(sel) // 1024)  # remap takes maps under 32767 wide: the points as rows of 1024
    mx = np.zeros(rows * 1024, np.float32)
    my = np.zeros(rows * 1024, np.float32)
    sgx, sgy = gx.reshape(-1)[sel], gy.reshape(-1)[sel]
    sd = np.stack([sgx * X, sgx * Y, sgx, sgy * X, sgy * Y, sgy])  # d moving(W(x; p)) / dp at p = 0
    H = (sd @ sd.T).astype(np.float64)  # only sets the step size: the fixed point is sd @ err = 0
    if np.linalg.cond(H) > 1e10:
        return warp
    Hi = np.linalg.inv(H)
    C = np.array([[1.0, 0.0, cx], [0.0, 1.0, cy], [0.0, 0.0, 1.0]])  # centred -> pixel indices
    Ci = np.linalg.inv(C)
    Wc = Ci @ _affine3(warp) @ C  # the warp in centred coordinates
    tm = moving.reshape(-1)[sel]
    corners = np.array([[-cx, -cy, 1.0], [cx, -cy, 1.0], [-cx, cy, 1.0], [cx, cy, 1.0]]).T
    fh, fw = fixed.shape
    for _ in range(iterations):
        M = (C @ Wc @ Ci)[:2]
        # fixed(W(x)) at the template's pixels, and whether W(x) lands inside the fixed image.
        ux, uy = mx[:len(sel)], my[:len(sel)]
        np.multiply(px, np.float32(M[0, 0]), out=ux)
        ux += np.float32(M[0, 1]) * py + np.float32(M[0, 2])
        np.multiply(px, np.float32(M[1, 0]), out=uy)
        uy += np.float32(M[1, 1]) * py + np.float32(M[1, 2])
        v = ((ux >= 0) & (ux <= fw - 1) & (uy >= 0) & (uy <= fh - 1)).astype(np.float32)
        n = float(v.sum())
        if n < 0.2 * len(v):
            break
        iw = cv2.remap(fixed, mx.reshape(rows, 1024), my.reshape(rows, 1024), cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_REPLICATE).reshape(-1)[:len(sel)]
        iw *= v
        mv = tm * v
        # The fixed image's gain and offset towards the template, refit every iteration (ECC's
        # invariance to exposure, as a least-squares fit).
        s_i, s_m = float(iw.sum()), float(mv.sum())
        s_ii, s_im = float(iw @ iw), float(iw @ mv)
        den = n * s_ii - s_i * s_i
        a = (n * s_im - s_i * s_m) / den if den > 1e-12 else 1.0
        b = (s_m - a * s_i) / n
        err = iw
        err *= a
        err += b * v
        err -= mv
        dp = Hi @ (sd @ err).astype(np.float64)
        D = np.array([[1.0 + dp[0], dp[1], dp[2]], [dp[3], 1.0 + dp[4], dp[5]], [0.0, 0.0, 1.0]])
        Wc = Wc @ np.linalg.inv(D)
        if np.abs((D - np.eye(3)) @ corners).max() < tol:
            break
    return (C @ Wc @ Ci)[:2]


def estimate_transform(moving: np.ndarray, fixed: np.ndarray, levels: int = 3,
                       init: np.ndarray | None = None) -> np.ndarray:
    """Affine 2x3 mapping ``moving`` pixel coordinates onto ``fixed`` (grey float32), coarse to fine.

    Gauss-Newton in inverse-compositional form (Baker and Matthews), with the fixed image's
    gain and offset fitted as it goes, so exposure differences do not matter; each level starts
    from the coarser one (or, with ``init``, from that). It converges to the same transform as
    OpenCV's ECC (within 0.02 px at the corners of a 1400 px pair), which rebuilds its Jacobian
    every iteration: 50 ms an iteration at 1400 px, against about 4 here.
    """
    warp = np.eye(2, 3) if init is None else np.asarray(init, np.float64)
    pyr_m, pyr_f = [moving], [fixed]
    for _ in range(levels - 1):
        if min(pyr_m[-1].shape) < 64:
            break
        pyr_m.append(cv2.pyrDown(pyr_m[-1]))
        pyr_f.append(cv2.pyrDown(pyr_f[-1]))
    n = len(pyr_m)
    warp = _scale_affine(warp, 2.0 ** (n - 1))  # into the coarsest level's pixels
    for lvl in range(n - 1, -1, -1):
        warp = _align_level(pyr_m[lvl], pyr_f[lvl], warp, 15, 0.01 if lvl == 0 else 0.03)
        if lvl:
            warp = _scale_affine(warp, 0.5)  # into the next finer level's pixels
    return warp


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


def _exposure_gain(moving: np.ndarray, fixed: np.ndarray, warp: np.ndarray) -> float:
    """Exposure correction for moving -> fixed: the median ratio of the two where both are flat.

    Defocus leaves a flat area (the dome behind the specimen, a smooth cuticle) as it is, so
    there the ratio is the exposure change alone, whatever the gamma. Matching percentiles of the
    whole overlap, as this did until 2026-12-14, read a defocused slice's lost contrast as a gain:
    1.4 for the end slice of a 5-slice stack with no exposure change at all, whose darkest
    pixels then went black. Exposure changes are multiplicative: there is no offset.
    """
    f = 1.0 / int(np.ceil(fixed.shape[1] / 400))  # a ratio of flat areas needs no detail: 400 px wide is plenty
    if f < 1.0:
        S = np.diag([f, f, 1.0])
        warp = (S @ _affine3(warp) @ np.linalg.inv(S))[:2]
        moving, fixed = (cv2.resize(a, None, fx=f, fy=f, interpolation=cv2.INTER_AREA) for a in (moving, fixed))
    h, w = fixed.shape
    warped = cv2.warpAffine(moving, warp.astype(np.float32), (w, h), flags=cv2.INTER_LINEAR, borderValue=-1.0)
    valid = cv2.erode((warped >= 0).view(np.uint8), np.ones((9, 9), np.uint8)).view(bool)
    if valid.mean() < 0.2:
        return 1.0

    def local_sd(img):
        m = cv2.boxFilter(img, -1, (7, 7))
        return cv2.sqrt(np.maximum(cv2.boxFilter(img * img, -1, (7, 7)) - m * m, 0))

    sd_m, sd_f = local_sd(np.maximum(warped, 0)), local_sd(fixed)
    ok = valid & (warped > 0.02)
    if ok.sum() < 100:
        return 1.0
    # The flattest third of the overlap in both images.
    flat = ok & (sd_m <= np.percentile(sd_m[ok], 33)) & (sd_f <= np.percentile(sd_f[ok], 33))
    if flat.sum() < 100:
        return 1.0
    g = float(np.median(fixed[flat] / warped[flat]))
    # Noise and the last of the defocus move the ratio a little; only a clear change is corrected.
    return 1.0 if abs(g - 1.0) < 0.01 else g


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


def _align_scale(width: int, align_width: int) -> float:
    """Scale of the alignment images: the finest level at most ``align_width`` px wide, by a
    whole factor from twice that width (an integer INTER_AREA reduction is a plain box mean,
    a quarter of the CPU of a fractional one)."""
    if width <= align_width:
        return 1.0
    if width < 2 * align_width:
        return align_width / width
    return 1.0 / int(np.ceil(width / align_width))


def _energy_scale(shape, requested: float | None) -> float:
    """Scale of the focus-energy and index maps: half size from 3000 px wide (20 MP: a 2-px
    step in the index is finer than the depth of field resolves, and pass 1's per-pixel work
    drops fourfold)."""
    if requested is not None:
        return float(requested)
    return 0.5 if shape[1] >= 3000 else 1.0


def _frame_scaling(e: float) -> np.ndarray:
    """Full-resolution pixel indices -> those of an INTER_AREA resize by ``e`` (pixel centres kept)."""
    return np.array([[e, 0.0, 0.5 * e - 0.5], [0.0, e, 0.5 * e - 0.5], [0.0, 0.0, 1.0]])


def _full_rect(rect, e: float):
    """A rectangle (x, y, w, h) of the energy map in full-resolution pixels, one pixel inside."""
    if rect is None or e == 1.0:
        return rect
    x, y, w, h = rect
    x0, y0 = int(np.ceil(x / e)) + 1, int(np.ceil(y / e)) + 1
    x1, y1 = int(np.floor((x + w) / e)) - 2, int(np.floor((y + h) / e)) - 2
    return (x0, y0, x1 - x0 + 1, y1 - y0 + 1) if x1 >= x0 and y1 >= y0 else None


_PAIRED = np.array([5.0, 10.0, 1.0], np.float32) / 16  # pyrDown's taps on an image enlarged twice by repetition
_BLOCK = 64  # px; where each slice's pixels are is noted per block of the index map
_TILE = 4  # blocks; the hard composite resamples a slice only in the tiles (256 px) its mask touches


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
    def _load(src) -> tuple[np.ndarray, bool]:
        """The image, and whether its channels are in OpenCV's BGR order: files are read as
        stored (swapping them costs 35 ms a 20 MP slice, in each pass), arrays are RGB."""
        if isinstance(src, np.ndarray):
            return src, False
        return read_image(Path(src), bgr=True), True

    # ------------------------------------------------------------------ pass 1

    def _prepare(self, src) -> dict:
        """The part of pass 1 that needs no neighbour: decode, grey, the alignment image, the
        sharpness score."""
        opt = self.options
        img, bgr = self._load(src)
        shape, dtype = img.shape, img.dtype
        grey = _grey(img, bgr)
        del img
        scale = _align_scale(grey.shape[1], opt.align_width)
        quarter = cv2.resize(grey, None, fx=0.25, fy=0.25, interpolation=cv2.INTER_AREA)
        small = _unit(grey if scale == 1.0 else quarter if scale == 0.25 else
                      cv2.resize(grey, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA))
        detail = small - cv2.GaussianBlur(small, (0, 0), opt.align_highpass_sigma) \
            if opt.align_highpass_sigma > 0 and opt.align and opt.magnifications is None else small
        score = sharpness_score(_unit(quarter))
        return {"shape": shape, "dtype": dtype, "scale": scale, "small": small, "detail": detail,
                "score": score, "grey": grey, "escale": _energy_scale(shape, opt.energy_scale)}

    def _energy_in_reference(self, grey: np.ndarray, T: np.ndarray, g: float, e: float):
        """The focus energy of a slice (its grey in its own dtype) resampled into the reference
        frame (at scale ``e``), and where the slice covers it (None: everywhere)."""
        if np.allclose(T, np.eye(3)):
            return _energy_map(grey, self.options.focus_sigma, e) * (g * g), None
        S = _frame_scaling(e)
        Te = S @ T @ np.linalg.inv(S)  # in the energy map's pixels
        if e == 1.0:
            # Measured on the slice as it will be fused: resampled into the reference frame.
            # (Measured in the slice's own frame and the energy resampled, 2 MP x 30 lost 0.3 dB,
            # with or without correcting the Laplacian for the slice's magnification: the
            # interpolation's softening of the finest detail is part of what is fused.)
            energy = _energy_map(grey, self.options.focus_sigma, e, T)
        else:
            # At half scale (or below) that softening is below the map's resolution (20 MP x 30: 0.007 dB),
            # and resampling the energy map instead of the full-resolution grey saves most of
            # the per-slice cost of the measure (bilinear warpAffine: 120 ms of CPU at 20 MP).
            own = _energy_map(grey, self.options.focus_sigma, e)
            energy = cv2.warpAffine(own, Te[:2].astype(np.float32), (own.shape[1], own.shape[0]),
                                    flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        if g != 1.0:
            energy *= g * g  # exposure-corrected energy
        eh, ew = energy.shape
        cover = cv2.warpAffine(np.ones((eh, ew), np.uint8), Te[:2].astype(np.float32), (ew, eh),
                               flags=cv2.INTER_NEAREST, borderValue=0)
        np.putmask(energy, cover == 0, -1.0)  # never taken from where the slice has no pixels
        return energy, cover.view(bool)

    def _measure(self, sources: list) -> dict:
        """Pass 1, from the reference slice outwards: scores, transforms, gains, the focus argmax.

        Working outwards, each slice's neighbour towards the reference is
        already done, so every transform and every energy map lands directly in
        the reference frame, and the alignment's template is always the slice
        farther out, whose own in-focus detail then drives its transform. Only
        the alignment is sequential: the next slices are decoded and measured
        meanwhile. The focus energy is measured on the slice resampled into the
        reference frame (from 3000 px wide, at half scale, in the slice's own
        frame, and the energy map resampled).
        """
        opt = self.options
        n = len(sources)
        recs = [SliceRecord(i, self._name(src)) for i, src in enumerate(sources)]
        want = opt.reference if opt.reference is not None else n // 2
        order = [want] + list(range(want + 1, n)) + list(range(want - 1, -1, -1))
        to_ref: dict[int, np.ndarray] = {}
        gains: dict[int, float] = {}  # exposure gain into the reference's exposure
        smalls: dict[int, np.ndarray] = {}
        details: dict[int, np.ndarray] = {}  # the high-passed smalls the alignment works on
        rail_sum: dict[int, float] = {}  # rail motion: the running sum of 1/s - 1 towards the reference
        shape = dtype = scale = None
        ref = None
        best_e = best_i = common = None
        last_step: dict[int, np.ndarray] = {}  # the latest alignment step on each side of the reference
        e = 1.0
        workers = max(1, opt.workers)
        with ThreadPoolExecutor(max_workers=workers) as pool:
            pending = {}

            def submit(pos):
                if pos < len(order):
                    pending[order[pos]] = pool.submit(self._prepare, sources[order[pos]])

            for pos in range(workers):
                submit(pos)
            energies: list = []

            def fold(i, job, common):
                nonlocal best_e, best_i
                energy, inside = job.result()
                if inside is not None:
                    common = inside if common is None else (common & inside)
                if best_e is None:
                    best_e = energy
                    best_i = np.full(energy.shape, i, np.uint8 if n <= 256 else np.uint16)
                else:
                    # In place with OpenCV (threaded, no temporaries): at 20 MP NumPy's where() was
                    # most of the per-slice bookkeeping.
                    better = cv2.compare(energy, best_e, cv2.CMP_GT)
                    cv2.max(energy, best_e, dst=best_e)
                    np.putmask(best_i, better, i)
                return common

            for pos, i in enumerate(order):
                rec = recs[i]
                job = pending.pop(i)
                submit(pos + workers)  # bounded look-ahead: memory stays that of a few slices
                try:
                    p1 = job.result()
                except ProjectError as exc:
                    rec.reason = str(exc)
                    continue
                if shape is None:
                    shape, dtype, scale, e = p1["shape"], p1["dtype"], p1["scale"], p1["escale"]
                    full = shape[:2]
                elif p1["shape"] != shape or p1["dtype"] != dtype:
                    s2 = p1["shape"]
                    rec.reason = (f"{rec.source}: {s2[1]}x{s2[0]} {p1['dtype']} differs from the stack's "
                                  f"{shape[1]}x{shape[0]} {dtype}; skipped")
                    continue
                small, detail = p1["small"], p1["detail"]
                rec.score, rec.noise_floor = p1["score"]
                # The neighbour towards the reference that was read successfully.
                step = -1 if i > want else 1
                p = next((j for j in range(i + step, want + step, step) if j in to_ref), None) \
                    if ref is not None else None
                if ref is None:  # the first readable slice defines the frame
                    ref = i
                    T, g = np.eye(3), 1.0
                    rail_sum[i] = 0.0
                    if opt.magnifications is not None:
                        T = _centre_scaling(opt.magnifications[i], full)
                else:
                    if p is None:
                        p = ref
                    if opt.magnifications is not None:
                        T = _centre_scaling(opt.magnifications[i], full)
                        T_step = np.linalg.inv(to_ref[p]) @ T
                        w_small = _scale_affine(T_step[:2], 1.0 / scale) if scale != 1.0 else T_step[:2]
                    else:
                        if opt.align:
                            # Steps along a rail are alike: the previous one on this side starts
                            # the next, which then needs no coarse search.
                            prev = last_step.get(step)
                            w_small = estimate_transform(detail, details[p], levels=3 if prev is None else 1,
                                                         init=prev)
                            last_step[step] = w_small
                            T_step = _affine3(_scale_affine(w_small, scale))
                        else:
                            w_small, T_step = np.eye(2, 3), np.eye(3)
                        if opt.motion == "rail" and opt.align:
                            T, rail_sum[i] = _rail_compose(to_ref[p], T_step, rail_sum[p], full)
                        else:
                            T = to_ref[p] @ T_step
                    g = gains[p] * _exposure_gain(small, smalls[p], w_small) if opt.correct_exposure else 1.0
                to_ref[i], gains[i] = T, g
                # Keep only what a later neighbour can still need: the reference and the newest.
                smalls = {k: v for k, v in smalls.items() if k == ref}
                smalls[i] = small
                details = {k: v for k, v in details.items() if k == ref}
                details[i] = detail
                # The energy is measured in the pool; folded in here, in order (the same output
                # whatever the threads' timing), one slice behind.
                energies.append((i, pool.submit(self._energy_in_reference, p1.pop("grey"), T, g, e)))
                del p1
                while len(energies) > 1:
                    common = fold(*energies.pop(0), common)
                rec.kept = True  # provisionally; the pre-filter decides after all scores are in
            while energies:
                common = fold(*energies.pop(0), common)
        return {"records": recs, "to_ref": to_ref, "gains": gains, "best_e": best_e, "best_i": best_i,
                "shape": shape, "dtype": dtype, "reference": ref, "escale": e,
                "common": common if common is not None or best_e is None else np.ones(best_e.shape, bool)}

    # ------------------------------------------------------------------ index map

    def _clean_index(self, best_i: np.ndarray, best_e: np.ndarray, kept: list[int], e: float, shape):
        """The index map at full resolution from the running arg-max at energy scale ``e``, and
        the map at half resolution that it enlarges (None unless ``e`` is 0.5)."""
        kept_arr = np.array(sorted(kept))
        # Dropped slices hand their pixels to the nearest kept slice (in Z order).
        lut = _snap(np.arange(int(best_i.max()) + 1), kept_arr)
        idx = lut[best_i].astype(np.float32)
        # Where the best focus energy is near the noise floor (flat areas), noise picks the
        # slice: take the index from confident neighbours instead.
        floor = float(np.median(best_e[best_e >= 0])) if (best_e >= 0).any() else 0.0
        conf = (best_e > 3.0 * floor).astype(np.float32)
        if conf.mean() > 0.001:
            f = 0.25 / e  # a quarter of full resolution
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
        wide = idx.max() >= 256
        idx = cv2.medianBlur(idx.astype(np.float32) if wide else idx.astype(np.uint8), 5 if e == 1.0 else 3)
        idx = idx.astype(np.uint16 if wide else np.uint8)
        h, w = shape[:2]
        k = int(round(1 / e))
        half = idx if k == 2 and idx.shape == (h // 2, w // 2) else None
        if idx.shape == (h // k, w // k) and k > 1:
            # Each energy pixel covers k x k full-resolution ones (an odd last row or column
            # repeats the one before).
            idx = cv2.resize(idx, (w // k * k, h // k * k), interpolation=cv2.INTER_NEAREST)
            idx = cv2.copyMakeBorder(idx, 0, h - idx.shape[0], 0, w - idx.shape[1], cv2.BORDER_REPLICATE)
        elif idx.shape != (h, w):
            idx = cv2.resize(idx, (w, h), interpolation=cv2.INTER_NEAREST)
        return idx, half

    # ------------------------------------------------------------------ pass 2

    def _blend(self, sources, kept, to_ref, gains, idx, shape, dtype, idx_half=None) -> np.ndarray:
        """Pass 2: the Laplacian-pyramid blend of the kept slices through their hard masks.

        The finest level of that blend takes, at every pixel, its own slice's finest detail, so
        it is computed as the hard composite C (each pixel copied from its slice) minus C's own
        low-pass, U(P(C)); all coarser levels are the same blend run at half resolution on the
        half-resolution slices, with the masks' Gaussian pyramids from P(mask) down:

            EDOF = C - U(P(C)) + U(blend at half resolution)

        It differs from the full-resolution blend only within a few pixels of a seam, where the
        finest level holds C's step instead of each side's own detail, and the full-resolution
        work per slice shrinks to resampling the tiles its mask touches. A slice's half-
        resolution pyramid is built on the box around its mask grown by the pyramid's reach
        (4 * 2**levels px), warped straight into that box; boxes start on multiples of
        2**levels, so their levels line up with the output's. Slices run two at a time.
        """
        opt = self.options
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
        composite = np.zeros(shape, dtype)
        present = _presence(idx, int(max(kept)) + 1, _BLOCK)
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
            src, bgr = self._load(sources[k])
            with lock:
                if stack_bgr[0] is None:
                    stack_bgr[0] = bgr
            if src.ndim == 3 and bgr != stack_bgr[0]:  # a list mixing files and arrays
                src = src[..., [2, 1, 0, 3][:src.shape[2]]]
            T = to_ref[k]
            identity = np.allclose(T, np.eye(3))
            g = gains[k]
            # The hard composite, tile by tile: only where this slice's mask is.
            mine = present[:, :, k]
            for r0, r1, c0, c1 in _tiles(mine, _BLOCK, _TILE, (h, w)):
                if identity:
                    img = src[r0:r1, c0:c1]
                else:
                    Tt = T.copy()
                    Tt[0, 2] -= c0
                    Tt[1, 2] -= r0
                    img = cv2.warpAffine(src, Tt[:2].astype(np.float32), (c1 - c0, r1 - r0), flags=cv2.INTER_LINEAR,
                                         borderMode=cv2.BORDER_REFLECT)
                img = corrected(img, g)
                m = (idx[r0:r1, c0:c1] == k).view(np.uint8)
                # In place, only where the mask is; under the lock all the same: a masked copy
                # loads, blends and stores whole vectors, so neighbouring pixels of another
                # slice, written meanwhile, would be lost.
                with lock:
                    cv2.copyTo(img, m, composite[r0:r1, c0:c1])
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
            img = cv2.warpAffine(half, Th[:2].astype(np.float32), (C1 - C0, R1 - R0), flags=cv2.INTER_CUBIC,
                                 borderMode=cv2.BORDER_REFLECT).astype(np.float32)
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
        # EDOF = C + U(blend - P(C)); the last sum rounds and saturates into the output's dtype.
        if dtype == np.uint8:  # in 16 bit with six fractional bits: half the memory traffic of float
            down = cv2.pyrDown(cv2.multiply(composite, 64, dtype=cv2.CV_16S))
            coarse = cv2.addWeighted(coarse, 1.0, down, -1.0 / 64, 0.0, dtype=cv2.CV_32F)
        else:
            coarse -= cv2.pyrDown(composite.astype(np.float32))
        up = cv2.pyrUp(coarse, dstsize=(w, h))
        del coarse
        out = cv2.add(up, composite, dtype=cv2.CV_8U if dtype == np.uint8 else cv2.CV_16U)
        del up
        if stack_bgr[0] and out.ndim == 3:
            out = cv2.cvtColor(out, cv2.COLOR_BGR2RGB if out.shape[2] == 3 else cv2.COLOR_BGRA2RGBA)
        return out

    # ------------------------------------------------------------------ entry

    def stack(self, sources: Sequence) -> StackResult:
        sources = list(sources)
        if not sources:
            raise StackingError("empty stack: give at least one image")
        # The stacker runs its own threads; OpenBLAS's (the alignment's small products) would
        # only spin on the cores they need.
        with threadpool_limits(limits=1, user_api="blas"), _freed_pages_reused():
            return self._stack(sources)

    def _stack(self, sources: list) -> StackResult:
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
            img, bgr = self._load(sources[best.index])
            if bgr and img.ndim == 3:
                img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB if img.shape[2] == 3 else cv2.COLOR_BGRA2RGBA)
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
            recs[k].gain = round(gains[k], 6)  # the offset stays 0: exposure changes are multiplicative
        idx_ref, idx_half = self._clean_index(m["best_i"], m["best_e"], kept, m["escale"], m["shape"])
        t2 = time.perf_counter()
        edof = self._blend(sources, kept, to_ref, gains, idx_ref, m["shape"], m["dtype"], idx_half)
        t3 = time.perf_counter()
        depth = idx_ref.astype(np.uint8 if max(kept) < 256 else np.uint16)
        return StackResult(edof, depth, recs, ref, _full_rect(_largest_common_rect(m["common"]), m["escale"]),
                           {"measure": t1 - t0, "index": t2 - t1, "blend": t3 - t2, "total": t3 - t0}, thr)


def focus_stack(sources: Sequence, options: StackOptions | None = None) -> StackResult:
    """Fuse a focus stack (paths or arrays, in Z order) into an EDOF image."""
    return FocusStacker(options).stack(sources)
