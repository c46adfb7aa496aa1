"""The dome behind the specimen: a smooth surface fitted to the image, and distance from it.

The dome is lit evenly but not uniformly (vignetting, a brighter top), so a
fixed colour range (the reference scanner's 175..215) cuts into dark corners
or keeps bright ones. A low-order surface per channel, fitted robustly to the
pixels that agree with it, follows the dome wherever the specimen is not;
distance from that surface is what "background-like" means everywhere below.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

FIT_SIDE = 192  # the surface is smooth: a small copy holds all of it


@dataclass
class Background:
    image: np.ndarray  # (H, W, 3) uint8, the fitted dome at full resolution
    luminance: np.ndarray  # (H, W) uint8, its mean over channels
    noise: float  # 99.9th percentile of the relative distance on the dome (0..1)
    fraction: float  # share of the image the fit took as dome
    inliers_small: np.ndarray  # (h, w) bool, those pixels on the fitting copy
    small: np.ndarray | None = None  # (h, w, 3) uint8, the fitted dome at the fitting copy's size


def _design(h: int, w: int) -> np.ndarray:
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    x = (x + 0.5) / w * 2 - 1
    y = (y + 0.5) / h * 2 - 1
    r2 = x * x + y * y
    # Quadratic plus radial fall-off: vignetting and a lit-from-above gradient.
    return np.stack([np.ones_like(x), x, y, x * x, x * y, y * y, r2 * r2], axis=-1).reshape(-1, 7)


def fit_background(rgb8: np.ndarray, iterations: int = 6) -> Background:
    """Fit the dome to an 8-bit RGB image; the specimen is excluded as the outliers it is."""
    H, W = rgb8.shape[:2]
    scale = FIT_SIDE / max(H, W)
    h, w = max(int(round(H * scale)), 8), max(int(round(W * scale)), 8)
    small = cv2.resize(rgb8, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32).reshape(-1, 3)
    A = _design(h, w)
    lum = small.mean(axis=1)
    med = np.median(lum)
    # Start from pixels near the median brightness: the dome is most of the frame.
    inl = np.abs(lum - med) < 0.12 * med
    if inl.mean() < 0.2:
        border = np.zeros((h, w), bool)
        border[:3], border[-3:], border[:, :3], border[:, -3:] = True, True, True, True
        inl = border.ravel()
    coef = None
    for _ in range(iterations):
        coef, *_ = np.linalg.lstsq(A[inl], small[inl], rcond=None)
        model = A @ coef
        rel = np.abs(small - model).max(axis=1) / np.maximum(model.mean(axis=1), 1.0)
        spread = 1.4826 * np.median(rel[inl])
        inl = rel < max(4.0 * spread, 0.015)
    surface = np.clip(A @ coef, 0, 255).reshape(h, w, 3)
    inliers_small = inl.reshape(h, w)
    # The dome's noise is measured against the surface its inliers were chosen by; the rim's
    # correction (coarser than the dome's grain) only moves what the dome is taken to be.
    noise = _dome_noise(rgb8, surface, inliers_small)
    model = _vignette(small.reshape(h, w, 3), surface, inliers_small, spread)
    image, luminance = _full_size(model, W, H)
    return Background(image, luminance, noise, float(inl.mean()), inliers_small, np.rint(model).astype(np.uint8))


def _full_size(model: np.ndarray, W: int, H: int) -> tuple[np.ndarray, np.ndarray]:
    """The fitted dome and its luminance at full resolution, upsampled in 8 bits (the surface is
    smooth, and 8-bit resizing is several times faster)."""
    image = cv2.resize(np.rint(model).astype(np.uint8), (W, H), interpolation=cv2.INTER_LINEAR)
    lum_small = np.clip(np.rint(model.mean(axis=2)), 1, 255).astype(np.uint8)
    return image, cv2.resize(lum_small, (W, H), interpolation=cv2.INTER_LINEAR)


VIGNETTE_BINS = 24


def _vignette(small: np.ndarray, model: np.ndarray, inl: np.ndarray, spread: float) -> np.ndarray:
    """The dome's rim: a fall-off towards the frame's corners steeper than the surface can follow.

    A lens's or the dome's opening darkens the corners, often sharply beyond some radius, and a
    low-order surface fitted to the middle leaves them far darker than the dome it expects, so
    they would become specimen. In rings about the frame's centre, the dome's share of each ring's
    brightness is its median ratio to the surface, where most of the ring agrees on it: a specimen
    fills the middle of the frame, seldom most of an outer ring. Only darkening is taken, only in the
    outer rings, and only where it grows outwards.
    """
    h, w = inl.shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    r = np.hypot((xx + 0.5) / w * 2 - 1, (yy + 0.5) / h * 2 - 1) / np.sqrt(2.0)  # 1 at the corners
    ratio = small.mean(axis=2) / np.maximum(model.mean(axis=2), 1.0)
    edges = np.linspace(0.5, 1.0, VIGNETTE_BINS + 1)
    centres, gains = [0.5], [1.0]
    for lo, hi in zip(edges[:-1], edges[1:]):
        ring = (r >= lo) & (r < hi)
        if ring.sum() < 20:
            continue
        med = float(np.median(ratio[ring]))
        agree = np.mean(np.abs(ratio[ring] - med) < max(4 * spread, 0.015) * 1.5)
        # Within the dome's own grain of the surface: no rim here (the uneven light the surface
        # already follows, or a specimen darkening part of the ring).
        dark = agree > 0.8 and med < 1 - max(3 * spread, 0.02)
        g = min(med, gains[-1]) if dark else gains[-1]  # never brighter further out
        centres.append(0.5 * (lo + hi))
        gains.append(g)
    gains = np.array(gains)
    if gains.min() > 1 - max(6 * spread, 0.03):  # no rim to speak of
        return model
    return model * np.interp(r, centres, gains).astype(np.float32)[:, :, None]


def relative_distance(rgb8: np.ndarray, bg: Background) -> np.ndarray:
    """Largest per-channel difference from the dome, relative to the dome's brightness (uint8, 255 = 1.0)."""
    return cv2.divide(_channel_max(cv2.absdiff(rgb8, bg.image)), bg.luminance, scale=255.0)


def _channel_max(image: np.ndarray) -> np.ndarray:
    """The largest of three channels (uint8). Split first: a channel's strided view is copied on its way
    into OpenCV, three times slower at 20 MP."""
    a, b, c = cv2.split(image)
    return cv2.max(cv2.max(a, b), c)


def _dome_noise(rgb8, surface, inliers_small) -> float:
    """How far pure dome pixels stray from the fit, measured at full resolution on a sample.

    The surface is enlarged to the sample's grid only (at 20 MP, two full-size enlargements saved);
    where the sample is every pixel (images up to 0.8 MP), that is the full-size surface exactly."""
    H, W = rgb8.shape[:2]
    h, w = inliers_small.shape
    keep = cv2.erode(inliers_small.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    step = max(1, int(np.sqrt(H * W / 2e5)))  # about 200 000 pixels
    rows, cols = np.arange(0, H, step), np.arange(0, W, step)
    sel = keep[(rows * h // H)[:, None], (cols * w // W)[None, :]]
    if sel.sum() < 100:
        return 0.02
    image, luminance = _full_size(surface, len(cols), len(rows))
    diff = np.abs(rgb8[np.ix_(rows, cols)].astype(np.int16) - image.astype(np.int16)).max(axis=2)
    rel = diff[sel] / luminance[sel].astype(np.float32)
    return float(np.percentile(rel, 99.9))


# Chroma backgrounds (a green or blue screen): a shadow the specimen casts darkens the screen without
# changing its colour, so the distance there is the colour's departure from the screen's, whatever the
# brightness; only what is brighter than the screen, or darker than its deepest shadow, counts by
# brightness (a black specimen on green looks like shadow otherwise).
CHROMA_SATURATION = 0.35  # a fitted background this saturated ((max - min) / max) is a chroma screen
CHROMA_SHADOW = 0.45  # the deepest shadow expected on the screen, as a share of its brightness


def background_saturation(bg: Background) -> float:
    """The fitted background's mean colour's saturation: 0.05 for a white dome, 0.6 for a green screen."""
    return _saturation(bg.image)


def _saturation(image: np.ndarray) -> float:
    c = cv2.resize(image, (64, 64), interpolation=cv2.INTER_AREA).reshape(-1, 3).astype(np.float32).mean(axis=0)
    return float((c.max() - c.min()) / max(c.max(), 1.0))


def is_chroma_screen(bg: Background, margin: float = 0.05) -> bool:
    """Whether ``background_saturation(bg)`` exceeds CHROMA_SATURATION. Judged on the fitted copy
    (``bg.small``, which the full-size dome enlarges) unless that is within ``margin`` of the limit:
    the two differ by rounding only (under 0.01), and reducing a 20 MP dome costs 0.1 s."""
    if bg.small is not None:
        quick = _saturation(bg.small)
        if abs(quick - CHROMA_SATURATION) > margin:
            return quick > CHROMA_SATURATION
    return background_saturation(bg) > CHROMA_SATURATION


def chroma_distance(rgb8: np.ndarray, bg: Background, shadow: float = CHROMA_SHADOW) -> np.ndarray:
    """The departure from the screen's colour at any brightness, relative to the screen's (uint8, 255 = 1.0)."""
    img = rgb8.astype(np.float32)
    b = bg.image.astype(np.float32)
    bb = np.maximum(np.einsum("ijk,ijk->ij", b, b), 1.0)
    k = np.einsum("ijk,ijk->ij", img, b) / bb  # brightness as a share of the screen's, along its colour
    off = img - k[:, :, None] * b
    # The departure as the sine of the angle between the pixel's colour and the screen's: as strong for a
    # dark leg as for a pale one (measured against the screen's brightness, a dark leg in shadow scored a
    # third of its distance on the dome, too weak to ring an enclosed gap). Floored at a quarter of the
    # screen's brightness, below which the shadow term decides and noise would dominate the angle.
    norm = np.maximum(np.sqrt(np.einsum("ijk,ijk->ij", img, img)), 0.25 * np.sqrt(bb))
    colour = np.sqrt(np.einsum("ijk,ijk->ij", off, off)) / norm
    lum = np.maximum(k - 1.0, 0.0) + np.maximum(shadow - k, 0.0)
    return np.clip(np.maximum(colour, lum) * 255.0 + 0.5, 0, 255).astype(np.uint8)


def chroma_linear_distance(rgb8: np.ndarray, bg: Background, screen: np.ndarray, gamma: float = 1.0,
                           sigma: float = 3.0) -> np.ndarray:
    """The distance from the screen as it is here, shadow and all, relative to the fitted screen's
    brightness (float32, 1.0 = |screen|): linear in a pixel's coverage, as the outline's share wants.

    A pixel is a mix ``I = a F + (1 - a) s B`` of the specimen's colour F and the fitted screen B in a
    shadow s (1 in full light); over a few pixels a soft shadow is constant, so ``|I - s B|`` is
    ``a |F - s B|``. :func:`chroma_distance` (the angle's sine) is not: a half-covered pixel of a brown
    leg on green shows a third of the leg's. s is the screen's brightness along its colour, averaged
    (``sigma`` px) over the ``screen`` pixels (uint8, nonzero = screen) nearby; 1 where none is near.
    ``gamma``: the camera's tone curve, undone first (coverage mixes light)."""
    if gamma != 1.0:
        lut = linear_lut(gamma)
        rgb8, dome = cv2.LUT(rgb8, lut), cv2.LUT(bg.image, lut)
    else:
        dome = bg.image
    img = rgb8.astype(np.float32)
    b = dome.astype(np.float32)
    bb = np.maximum(np.einsum("ijk,ijk->ij", b, b), 1.0)
    k = np.einsum("ijk,ijk->ij", img, b) / bb  # brightness as a share of the screen's, along its colour
    weight = (screen > 0).astype(np.float32)
    near = cv2.GaussianBlur(weight, (0, 0), sigma)
    shadow = np.where(near > 1e-3, cv2.GaussianBlur(k * weight, (0, 0), sigma) / np.maximum(near, 1e-3), 1.0)
    diff = img - shadow[:, :, None].astype(np.float32) * b
    return np.sqrt(np.einsum("ijk,ijk->ij", diff, diff) / bb).astype(np.float32)


def chroma_noise(rgb8: np.ndarray, bg: Background) -> float:
    """The chroma distance's spread on pure screen pixels (99.9th percentile), as ``_dome_noise``'s."""
    H, W = rgb8.shape[:2]
    h, w = bg.inliers_small.shape
    keep = cv2.erode(bg.inliers_small.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    step = max(1, int(np.sqrt(H * W / 2e5)))
    rows, cols = np.arange(0, H, step), np.arange(0, W, step)
    sel = keep[(rows * h // H)[:, None], (cols * w // W)[None, :]]
    if sel.sum() < 100:
        return 0.02
    sub = np.ix_(rows, cols)
    sample = Background(bg.image[sub], bg.luminance[sub], bg.noise, bg.fraction, bg.inliers_small)
    d = chroma_distance(np.ascontiguousarray(rgb8[sub]), sample)
    return float(np.percentile(d[sel], 99.9)) / 255.0


def linear_lut(gamma: float) -> np.ndarray:
    """8-bit lookup from a camera's encoded values (``linear ** gamma``, ScanConfig.camera.gamma) back
    to linear light, 8 bits: coverage mixes light, not encoded values."""
    return np.clip(np.rint(255.0 * (np.arange(256) / 255.0) ** (1.0 / gamma)), 0, 255).astype(np.uint8)


def linear_distance(rgb8: np.ndarray, dome8: np.ndarray, gamma: float) -> np.ndarray:
    """:func:`relative_distance` in linear light (uint8, 255 = 1.0): linear in a pixel's coverage,
    ``I = a F + (1 - a) B``, whatever the camera's tone curve. ``gamma`` 1: the encoded distance."""
    lut = linear_lut(gamma)
    img, dome = cv2.LUT(rgb8, lut), cv2.LUT(dome8, lut)
    d = _channel_max(cv2.absdiff(img, dome))
    lum = cv2.max(cv2.cvtColor(dome, cv2.COLOR_RGB2GRAY), 1)
    return cv2.divide(d, lum, scale=255.0)
