"""Alignment: the affine transform between neighbouring slices (inverse-compositional
Gauss-Newton, coarse to fine), its composition towards the reference for a camera on a rail or
from the scan geometry's known magnifications, the exposure gain between slices, and the
rectangle every aligned slice covers."""

from __future__ import annotations

from typing import Callable, Sequence

import cv2
import numpy as np


def affine3(m: np.ndarray) -> np.ndarray:
    return np.vstack([m, [0.0, 0.0, 1.0]])


def scale_affine(m: np.ndarray, s: float) -> np.ndarray:
    """A transform estimated on images scaled by s, expressed in full-resolution pixels."""
    S = np.diag([s, s, 1.0])
    return (np.linalg.inv(S) @ affine3(m) @ S)[:2]


def _steepest_descent(gx: np.ndarray, gy: np.ndarray, X: np.ndarray, Y: np.ndarray, model: str) -> np.ndarray:
    """d moving(W(x; p)) / dp at p = 0, one row per parameter: affine (6) or similarity (4:
    isotropic scale, rotation, shift; what a camera or lens moving along its axis does)."""
    if model == "similarity":
        return np.stack([gx * X + gy * Y, gy * X - gx * Y, gx, gy])
    return np.stack([gx * X, gx * Y, gx, gy * X, gy * Y, gy])


def _update(dp: np.ndarray, model: str) -> np.ndarray:
    if model == "similarity":
        return np.array([[1.0 + dp[0], -dp[1], dp[2]], [dp[1], 1.0 + dp[0], dp[3]], [0.0, 0.0, 1.0]])
    return np.array([[1.0 + dp[0], dp[1], dp[2]], [dp[3], 1.0 + dp[4], dp[5]], [0.0, 0.0, 1.0]])


def _gauss_newton(px: np.ndarray, py: np.ndarray, tm: np.ndarray, sd: np.ndarray, centre, warp: np.ndarray,
                  sample: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]], iterations: int,
                  tol: float, model: str, extent, robust: float = 0.0, uncertainty: dict | None = None) -> np.ndarray:
    """Inverse-compositional Gauss-Newton on template points (pixel coordinates ``px``, ``py``,
    values ``tm``, steepest-descent rows ``sd``), the fixed image read through ``sample`` (points
    -> values, inside). Coordinates are centred on ``centre``, which keeps the matrix well
    conditioned; ``extent`` (half width, half height) sets the corners the tolerance is
    checked at. The fixed image's gain and offset towards the template are refit every
    iteration (ECC's invariance to exposure, as a least-squares fit).

    ``robust`` > 0: iteratively reweighted, each point by Tukey's biweight of its residual at
    ``robust`` times the residuals' robust spread (1.4826 x their median absolute value), so
    that points whose appearance changes between the slices (an occlusion edge whose blur
    grows, a line coming into focus) stop pulling the warp; 0: plain least squares.

    ``uncertainty``: a dict that gets ``corner_sd``, the estimate's standard deviation at the
    corners (pixels of these images) predicted from the residuals' variance and the Gauss-Newton
    matrix (``_corner_sd``): what noise and texture allow, not the model's or the resampling's
    error, so a lower bound."""
    H = (sd @ sd.T).astype(np.float64)  # only sets the step size: the fixed point is sd @ err = 0
    if np.linalg.cond(H) > 1e10:
        return warp
    Hi = np.linalg.inv(H)
    every = max(1, len(px) // 20000)  # the residuals' spread from a subsample: a median of 20k is plenty
    var = None  # the residuals' variance, for ``uncertainty``
    cx, cy = centre
    C = np.array([[1.0, 0.0, cx], [0.0, 1.0, cy], [0.0, 0.0, 1.0]])  # centred -> pixel indices
    Ci = np.linalg.inv(C)
    Wc = Ci @ affine3(warp) @ C  # the warp in centred coordinates
    ex, ey = extent
    corners = np.array([[-ex, -ey, 1.0], [ex, -ey, 1.0], [-ex, ey, 1.0], [ex, ey, 1.0]]).T
    ux = np.empty(len(px), np.float32)
    uy = np.empty(len(px), np.float32)
    for _ in range(iterations):
        M = (C @ Wc @ Ci)[:2]
        np.multiply(px, np.float32(M[0, 0]), out=ux)
        ux += np.float32(M[0, 1]) * py + np.float32(M[0, 2])
        np.multiply(px, np.float32(M[1, 0]), out=uy)
        uy += np.float32(M[1, 1]) * py + np.float32(M[1, 2])
        iw, v = sample(ux, uy)
        n = float(v.sum())
        if n < 0.2 * len(v):
            break
        iw *= v
        mv = tm * v
        s_i, s_m = float(iw.sum()), float(mv.sum())
        s_ii, s_im = float(iw @ iw), float(iw @ mv)
        den = n * s_ii - s_i * s_i
        a = (n * s_im - s_i * s_m) / den if den > 1e-12 else 1.0
        b = (s_m - a * s_i) / n
        err = iw
        err *= a
        err += b * v
        err -= mv
        if uncertainty is not None:  # in the fixed image's units (over its gain to the template)
            var = float(err @ err) / max(n - sd.shape[0] - 2, 1.0) / max(a * a, 1e-12)
        if robust > 0:
            spread = 1.4826 * float(np.median(np.abs(err[::every][v[::every] > 0]))) + 1e-12
            u = np.minimum(np.abs(err) / np.float32(robust * spread), 1.0)
            wt = (1.0 - u * u) ** 2  # Tukey's biweight: 0 beyond robust x spread
            wt *= v
            wsd = sd * wt
            Hw = (wsd @ sd.T).astype(np.float64)
            if np.linalg.cond(Hw) > 1e10:
                break
            D = _update(np.linalg.solve(Hw, (wsd @ err).astype(np.float64)), model)
        else:
            D = _update(Hi @ (sd @ err).astype(np.float64), model)
        Wc = Wc @ np.linalg.inv(D)
        if np.abs((D - np.eye(3)) @ corners).max() < tol:
            break
    if uncertainty is not None and var is not None:
        # The residuals of the last iteration, whose update was below the tolerance: the result's.
        uncertainty["corner_sd"] = _corner_sd(var, H, model, extent)
    return (C @ Wc @ Ci)[:2]


def _corner_sd(var: float, H: np.ndarray, model: str, extent) -> float:
    """The worst corner's predicted standard deviation (px) of a warp fitted by Gauss-Newton: the
    residual variance ``var`` times the inverse of the Gauss-Newton matrix ``H``, carried to the
    corners (``extent``: half width and height, centred coordinates) through the warp's
    parameters."""
    cov = var * np.linalg.inv(H)
    ex, ey = extent
    worst = 0.0
    for X, Y in ((ex, ey), (-ex, ey), (ex, -ey), (-ex, -ey)):
        J = np.array([[X, -Y, 1, 0], [Y, X, 0, 1]], float) if model == "similarity" else \
            np.array([[X, Y, 1, 0, 0, 0], [0, 0, 0, X, Y, 1]], float)
        worst = max(worst, float(np.sqrt(np.trace(J @ cov @ J.T))))
    return worst


def _remap_points(img: np.ndarray, ux: np.ndarray, uy: np.ndarray,
                  interpolation: int = cv2.INTER_LINEAR) -> tuple[np.ndarray, np.ndarray]:
    """``img`` at the points (bilinear unless told), and whether each lies inside it."""
    fh, fw = img.shape
    n = len(ux)
    rows = -(-n // 1024)  # remap takes maps under 32767 wide: the points as rows of 1024
    mx = np.zeros(rows * 1024, np.float32)
    my = np.zeros(rows * 1024, np.float32)
    mx[:n], my[:n] = ux, uy
    v = ((ux >= 0) & (ux <= fw - 1) & (uy >= 0) & (uy <= fh - 1)).astype(np.float32)
    iw = cv2.remap(img, mx.reshape(rows, 1024), my.reshape(rows, 1024), interpolation,
                   borderMode=cv2.BORDER_REPLICATE).reshape(-1)[:n]
    return iw, v


def _strongest(mag: np.ndarray, keep: float) -> np.ndarray:
    """Flat indices of the ``keep`` fraction of ``mag``'s pixels with the largest values (> 0)."""
    flat = mag.reshape(-1)
    sample = flat[:: max(1, flat.size // 100_000)]
    q = int((1.0 - keep) * (len(sample) - 1))
    thr = np.partition(sample, q)[q]
    return np.flatnonzero(flat > max(thr, 0.0))


def _align_level(moving: np.ndarray, fixed: np.ndarray, warp: np.ndarray, iterations: int,
                 tol: float, keep: float = 0.2, model: str = "affine", uncertainty: dict | None = None) -> np.ndarray:
    """One level of ``estimate_transform``: inverse-compositional Gauss-Newton on the warp.

    The template is ``moving``: its gradients, steepest-descent rows and Gauss-Newton matrix are
    computed once, on the ``keep`` fraction of its pixels with the strongest gradient (the
    others carry almost no information about the warp), so an iteration is one resampling of
    ``fixed`` at those pixels, an exposure fit and one 6 x N (4 x N) product.
    """
    h, w = moving.shape
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    gx = cv2.Sobel(moving, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
    gy = cv2.Sobel(moving, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
    mag = cv2.magnitude(gx, gy)
    mag[:2], mag[-2:], mag[:, :2], mag[:, -2:] = -1, -1, -1, -1  # Sobel's borders
    sel = _strongest(mag, keep)
    if len(sel) < 64:
        return warp  # no texture to align on
    ys, xs = np.divmod(sel, w)
    X = (xs - cx).astype(np.float32)
    Y = (ys - cy).astype(np.float32)
    sd = _steepest_descent(gx.reshape(-1)[sel], gy.reshape(-1)[sel], X, Y, model)
    return _gauss_newton(xs.astype(np.float32), ys.astype(np.float32), moving.reshape(-1)[sel], sd, (cx, cy),
                         warp, lambda ux, uy: _remap_points(fixed, ux, uy), iterations, tol, model, (cx, cy),
                         uncertainty=uncertainty)


def estimate_transform(moving: np.ndarray, fixed: np.ndarray, levels: int = 3,
                       init: np.ndarray | None = None, model: str = "affine",
                       uncertainty: dict | None = None) -> np.ndarray:
    """Affine 2x3 mapping ``moving`` pixel coordinates onto ``fixed`` (grey float32), coarse to fine.

    Gauss-Newton in inverse-compositional form (Baker and Matthews), with the fixed image's
    gain and offset fitted as it goes, so exposure differences do not matter; each level starts
    from the coarser one (or, with ``init``, from that). It converges to the same transform as
    OpenCV's ECC (within 0.02 px at the corners of a 1400 px pair), which rebuilds its Jacobian
    every iteration: 50 ms an iteration at 1400 px, against about 4 here. ``uncertainty``: see
    ``_gauss_newton`` (the finest level's, in ``moving``'s pixels).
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
        warp = _align_level(pyr_m[lvl], pyr_f[lvl], warp, 15, 0.01 if lvl == 0 else 0.03, model=model,
                            uncertainty=uncertainty if lvl == 0 else None)
        if lvl:
            warp = scale_affine(warp, 0.5)  # into the next finer level's pixels
    return warp


def refinement_windows(detail: np.ndarray, scale: float, shape, grid=(10, 7), window: int = 128,
                       margin: int = 48, pick: bool = True) -> list[tuple[int, int]]:
    """Top-left corners (x, y, full-resolution pixels) of ``window``-px windows for a
    full-resolution refinement: in each cell of a ``grid`` over the frame, where the slice's
    alignment-scale ``detail`` (its high-passed grey) has the most energy, so the windows hold
    what the slice has in focus and spread over the frame (the corners decide scale and
    rotation). Windows with no detail at all are left out."""
    h, w = shape[:2]
    wa = max(3, int(round(window * scale)))
    energy = cv2.boxFilter(detail * detail, -1, (wa, wa), normalize=True)
    ah, aw = energy.shape
    gx, gy = grid
    out, vals = [], []
    m = margin + window // 2
    for j in range(gy):
        for i in range(gx):
            x0 = max(int(i * w / gx), m)
            x1 = min(int((i + 1) * w / gx), w - m)
            y0 = max(int(j * h / gy), m)
            y1 = min(int((j + 1) * h / gy), h - m)
            if x1 <= x0 or y1 <= y0:
                continue
            a0, a1 = int(x0 * scale), max(int(x1 * scale), int(x0 * scale) + 1)
            b0, b1 = int(y0 * scale), max(int(y1 * scale), int(y0 * scale) + 1)
            cell = energy[b0:min(b1, ah), a0:min(a1, aw)]
            if not cell.size:
                continue
            r, c = np.unravel_index(int(np.argmax(cell)), cell.shape) if pick else \
                (cell.shape[0] // 2, cell.shape[1] // 2)
            vals.append(float(cell[r, c]))
            cx, cy = (a0 + c + 0.5) / scale, (b0 + r + 0.5) / scale
            out.append((int(np.clip(cx - window / 2, margin, w - margin - window)),
                        int(np.clip(cy - window / 2, margin, h - margin - window))))
    if not vals:
        return []
    top = max(vals)
    return [o for o, v in zip(out, vals) if v > 1e-3 * top]


def refine_full_resolution(moving: np.ndarray, fixed: np.ndarray, warp: np.ndarray, windows, window: int,
                           sigma: float, model: str = "similarity", keep: float = 0.3,
                           iterations: int = 8, prefilter: float = 1.0, robust: float = 0.0,
                           uncertainty: dict | None = None) -> np.ndarray:
    """``warp`` (2 x 3, ``moving`` -> ``fixed`` full-resolution pixels) refined at full resolution.

    The alignment images are at most ``align_width`` px wide, so at 20 MP one of their pixels is
    four of the frame's, and a transform good to a tenth of their pixel is still off by half a
    pixel at full resolution, which a chain of 30 steps adds up. Here the same Gauss-Newton runs
    on the full-resolution greys, in the ``windows`` (top-left corners, ``window`` px square)
    only: both images smoothed by ``prefilter`` and minus their Gaussian blur at ``sigma``
    (full-resolution px), the template's strongest ``keep`` of gradients. The fixed image is
    read in the box each window maps to; the boxes are stacked into one image, so an iteration
    is one resampling.

    Bilinear sampling, on images smoothed by ``prefilter`` first: unsmoothed, bilinear
    interpolation pulls sub-pixel shifts towards whole pixels, and bicubic on sharp detail rings
    (24-slice stack, alignment images at half size: worst corner 0.33 px unsmoothed, 0.66 px
    bicubic, 0.14 px smoothed by 1 px).

    ``robust``: Tukey weights (see ``_gauss_newton``); off by default, since on the 20 MP x 30
    independent stack (c = 3) they made the kept slices' steps noisier (0.34 against 0.18 px at
    the corners, 1.1 dB lower). ``uncertainty``: the fit's predicted corner deviation (px).
    """
    h, w = moving.shape[:2]
    if not len(windows):
        return warp
    pad = int(np.ceil(3 * max(sigma, prefilter))) + 2
    M = affine3(warp)
    unit = 1.0 / 255.0 if moving.dtype == np.uint8 else 1.0 / 65535.0 if moving.dtype == np.uint16 else 1.0

    def highpassed(img, x0, y0, x1, y1):
        a = img[y0:y1, x0:x1].astype(np.float32) * np.float32(unit)
        low = cv2.GaussianBlur(a, (0, 0), sigma) if sigma > 0 else 0.0
        return (cv2.GaussianBlur(a, (0, 0), prefilter) if prefilter > 0 else a) - low

    n = len(windows)
    tms = np.empty((n, window, window), np.float32)
    gxs = np.empty((n, window, window), np.float32)
    gys = np.empty((n, window, window), np.float32)
    boxes = []  # (x0, y0, image) of the fixed image's box for each window
    for k, (x0, y0) in enumerate(windows):
        X0, Y0 = max(x0 - pad, 0), max(y0 - pad, 0)
        t = highpassed(moving, X0, Y0, min(x0 + window + pad, w), min(y0 + window + pad, h))
        sl = (slice(y0 - Y0, y0 - Y0 + window), slice(x0 - X0, x0 - X0 + window))
        tms[k] = t[sl]
        gxs[k] = cv2.Sobel(t, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)[sl]
        gys[k] = cv2.Sobel(t, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)[sl]
        # Where the window lands in the fixed image, with room for the refinement to move.
        c = M @ np.array([[x0, x0 + window, x0, x0 + window], [y0, y0, y0 + window, y0 + window], [1, 1, 1, 1]])
        fx0, fy0 = max(int(np.floor(c[0].min())) - 8 - pad, 0), max(int(np.floor(c[1].min())) - 8 - pad, 0)
        fx1, fy1 = min(int(np.ceil(c[0].max())) + 9 + pad, w), min(int(np.ceil(c[1].max())) + 9 + pad, h)
        boxes.append((fx0, fy0, highpassed(fixed, fx0, fy0, fx1, fy1))
                     if fx1 - fx0 >= 2 * pad + 4 and fy1 - fy0 >= 2 * pad + 4 else None)
    # The boxes one under the other (a row of padding between), and each box's place and bounds.
    aw = max((b[2].shape[1] for b in boxes if b is not None), default=0)
    rows, place = 0, np.zeros((n, 6), np.float32)  # dx, dy into the atlas; x and y bounds in the frame
    for k, b in enumerate(boxes):
        if b is None:
            place[k] = (0, 0, 1, 0, 1, 0)  # empty bounds: nothing inside
            continue
        fx0, fy0, img = b
        rh, rw = img.shape
        # Within a box's filter margin its high-pass is not the frame's: counted as outside.
        place[k] = (-fx0, rows - fy0, fx0 + pad, fx0 + rw - 1 - pad, fy0 + pad, fy0 + rh - 1 - pad)
        rows += rh + 2
    if not rows:
        return warp
    atlas = np.zeros((rows, aw), np.float32)
    for k, b in enumerate(boxes):
        if b is not None:
            y = int(place[k, 1] + b[1])
            atlas[y:y + b[2].shape[0], :b[2].shape[1]] = b[2]
    del boxes
    ys, xs = np.mgrid[:window, :window]
    org = np.array(windows, np.float32)
    own = np.repeat(np.arange(n), window * window)
    sel = _strongest(cv2.magnitude(gxs, gys).reshape(-1), keep)
    if len(sel) < 256:
        return warp
    o = own[sel]
    local = sel - o * (window * window)
    px = org[o, 0] + xs.reshape(-1)[local].astype(np.float32)
    py = org[o, 1] + ys.reshape(-1)[local].astype(np.float32)
    tm, gx, gy = tms.reshape(-1)[sel], gxs.reshape(-1)[sel], gys.reshape(-1)[sel]
    del tms, gxs, gys
    dx, dy, lox, hix, loy, hiy = (place[o, j] for j in range(6))
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    sd = _steepest_descent(gx, gy, px - np.float32(cx), py - np.float32(cy), model)

    def sample(ux, uy):
        iw, v = _remap_points(atlas, ux + dx, uy + dy)
        v *= (ux >= lox) & (ux <= hix) & (uy >= loy) & (uy <= hiy)
        return iw, v

    return _gauss_newton(px, py, tm, sd, (cx, cy), np.asarray(warp, np.float64), sample, iterations, 0.002, model,
                         (cx, cy), robust, uncertainty)


# What the predicted standard deviations miss, measured on the 20 MP x 30 independent stack
# (benchmarks/independent_stack.py; true steps known): the refinement's errors at the corners run
# about 2.5 times its predicted deviation, and the reduced images' estimate keeps an error of
# about 0.025 of their pixels (0.1 px at 20 MP) however well it fits.
REFINED_SD_FACTOR = 2.5
COARSE_FLOOR = 0.025  # alignment-image pixels


def weigh_refinement(coarse: np.ndarray, coarse_sd: float | None, refined: np.ndarray, refined_sd: float | None,
                     scale: float) -> np.ndarray:
    """A step (3 x 3, full-resolution pixels) from its two estimates: ``coarse`` from the alignment
    images (reduced by ``scale``) and ``refined`` at full resolution, averaged with weights from
    their variances at the corners (``*_sd``: the predicted deviations, full-resolution px, see
    ``_gauss_newton``; widened by REFINED_SD_FACTOR and COARSE_FLOOR). Where a slice has its
    detail in focus the refinement mostly takes over (on the 20 MP stack a weight of 0.65-1, 0.9
    in the median); where it has little (the ends of a stack: 0.3-0.4), its windows hold mostly
    blur and fit worse than the whole reduced frame. Without both deviations: the refinement."""
    if coarse_sd is None or refined_sd is None:
        return refined
    var_c = coarse_sd ** 2 + (COARSE_FLOOR / scale) ** 2
    var_r = (REFINED_SD_FACTOR * refined_sd) ** 2
    w = var_c / (var_c + var_r)
    return w * refined + (1.0 - w) * coarse  # similarity (or affine) matrices: their mean is one too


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


def _curvature_px(to_ref: dict, ref: int, shape) -> float:
    """How far a chain's scales towards the reference are from changing by equal steps: u = 1/s - 1
    fitted as a k + b k^2 over the slices' index offsets k from the reference; b k_max^2, in
    pixels at the frame's corner."""
    ks = np.array([k - ref for k in to_ref if k != ref], float)
    us = np.array([1.0 / np.sqrt(abs(np.linalg.det(to_ref[k][:2, :2]))) - 1.0 for k in to_ref if k != ref])
    coef = np.linalg.lstsq(np.stack([ks, ks * ks], 1), us, rcond=None)[0]
    return float(coef[1] * np.abs(ks).max() ** 2 * np.hypot(shape[1] / 2.0, shape[0] / 2.0))


def choose_motion(rail: dict, lens: dict, ref: int, shape, agree_px: float = 0.3) -> tuple[str, dict]:
    """``motion="auto"``: the composition that fits the stack, from the two chains of the same steps
    (slice index -> 3x3 transform to the reference, composed as ``rail_compose`` and as products).

    Both models make the scale towards the reference change by equal steps for equally spaced
    slices (a rail moved by equal steps: 1/s - 1 grows by the same amount each slice; a lens
    whose magnification changes linearly with the slice: the same for the product's 1/s), and the
    wrong one bends that line by about the models' difference. So the chain that stays straighter
    is the stack's motion. Where the two chains agree within ``agree_px`` at the corners, either
    fits: rail. Returns the model and a record of why."""
    c = np.array([[0, shape[1] - 1, 0, shape[1] - 1], [0, 0, shape[0] - 1, shape[0] - 1], [1, 1, 1, 1]], float)
    apart = max((float(np.linalg.norm((rail[k] - lens[k])[:2] @ c, axis=0).max()) for k in rail), default=0.0)
    why = {"chains_apart_px": round(apart, 3)}
    if len(rail) < 4 or apart < agree_px:
        why["reason"] = (f"the rail and lens chains agree within {agree_px} px at the corners "
                         f"({apart:.2f}): either fits, rail kept")
        return "rail", why
    bend = {"rail": _curvature_px(rail, ref, shape), "lens": _curvature_px(lens, ref, shape)}
    model = min(bend, key=lambda m: abs(bend[m]))
    other = "lens" if model == "rail" else "rail"
    why["bend_px"] = {m: round(v, 3) for m, v in bend.items()}
    # The right chain bends by its steps' errors only (measured on the scanner's rail stack: 1.4 px
    # against 2.8 for lens, whose true bend there is 3.9); a winner bending more than half as much
    # as the other is not a clear verdict (unequally spaced slices, or neither motion): said so.
    why["clear"] = bool(abs(bend[model]) < 0.5 * abs(bend[other]))
    why["reason"] = (f"{model}: its chain is the straighter (bend {abs(bend[model]):.2f} px at the corners against "
                     f"{abs(bend[other]):.2f} for {other}; the chains are {apart:.2f} px apart)")
    if not why["clear"]:
        why["reason"] += "; not clearly (unequally spaced slices?): --motion rail|lens to be sure"
    return model, why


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
