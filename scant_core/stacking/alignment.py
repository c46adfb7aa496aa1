"""Alignment: the affine transform between neighbouring slices (inverse-compositional
Gauss-Newton, coarse to fine), its composition towards the reference for a camera on a rail or
from the scan geometry's known magnifications, the exposure gain between slices, and the
rectangle every aligned slice covers."""

from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np


def affine3(m: np.ndarray) -> np.ndarray:
    return np.vstack([m, [0.0, 0.0, 1.0]])


def scale_affine(m: np.ndarray, s: float) -> np.ndarray:
    """A transform estimated on images scaled by s, expressed in full-resolution pixels."""
    S = np.diag([s, s, 1.0])
    return (np.linalg.inv(S) @ affine3(m) @ S)[:2]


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
    Wc = Ci @ affine3(warp) @ C  # the warp in centred coordinates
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
    warp = scale_affine(warp, 2.0 ** (n - 1))  # into the coarsest level's pixels
    for lvl in range(n - 1, -1, -1):
        warp = _align_level(pyr_m[lvl], pyr_f[lvl], warp, 15, 0.01 if lvl == 0 else 0.03)
        if lvl:
            warp = scale_affine(warp, 0.5)  # into the next finer level's pixels
    return warp


def centre_scaling(scale: float, shape) -> np.ndarray:
    """3x3 scaling about the image centre, in OpenCV pixel-index coordinates."""
    h, w = shape[:2]
    cx, cy = w / 2.0 - 0.5, h / 2.0 - 0.5  # the centre, with pixel centres at integer indices
    return np.array([[scale, 0.0, cx * (1 - scale)], [0.0, scale, cy * (1 - scale)], [0.0, 0.0, 1.0]])


def rail_compose(to_parent: np.ndarray, step: np.ndarray, parent_sum: float, shape) -> tuple[np.ndarray, float]:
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


def exposure_gain(moving: np.ndarray, fixed: np.ndarray, warp: np.ndarray) -> float:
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
        warp = (S @ affine3(warp) @ np.linalg.inv(S))[:2]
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


def largest_common_rect(valid: np.ndarray) -> tuple[int, int, int, int] | None:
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


def align_scale(width: int, align_width: int) -> float:
    """Scale of the alignment images: the finest level at most ``align_width`` px wide, by a
    whole factor from twice that width (an integer INTER_AREA reduction is a plain box mean,
    a quarter of the CPU of a fractional one)."""
    if width <= align_width:
        return 1.0
    if width < 2 * align_width:
        return align_width / width
    return 1.0 / int(np.ceil(width / align_width))


def full_rect(rect, e: float):
    """A rectangle (x, y, w, h) of the energy map in full-resolution pixels, one pixel inside."""
    if rect is None or e == 1.0:
        return rect
    x, y, w, h = rect
    x0, y0 = int(np.ceil(x / e)) + 1, int(np.ceil(y / e)) + 1
    x1, y1 = int(np.floor((x + w) / e)) - 2, int(np.floor((y + h) / e)) - 2
    return (x0, y0, x1 - x0 + 1, y1 - y0 + 1) if x1 >= x0 and y1 >= y0 else None
