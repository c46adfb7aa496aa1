"""Live-view tools: overexposure overlay, histogram, focus score, auto exposure.

Auto exposure meters on the specimen, not the bright dome: the dome fills
most of the frame and would drive a mean-based meter to underexpose the
specimen. The specimen is found as the pixels darker than the dome by a
margin (the dome is the brightest large region in this scanner), grown a
little; when it is too small to trust, the whole frame is metered.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np


def _top(image: np.ndarray) -> int:
    return 255 if image.dtype == np.uint8 else 65535


def overexposure_mask(image: np.ndarray, level: float = 0.98) -> np.ndarray:
    """Pixels where any channel is at or above ``level`` of full scale."""
    img = image if image.ndim == 3 else image[:, :, None]
    return np.any(img >= level * _top(image), axis=2)


def overexposure_overlay(image: np.ndarray, level: float = 0.98, color=(255, 0, 255)) -> np.ndarray:
    """The image with clipped pixels painted (magenta by default) for the live view."""
    out = image.copy() if image.ndim == 3 else np.repeat(image[:, :, None], 3, axis=2)
    out[overexposure_mask(image, level)] = np.array(color, dtype=np.float64) * (_top(image) / 255.0)
    return out


def histogram(image: np.ndarray, bins: int = 256) -> np.ndarray:
    """Per-channel histogram, shape (channels, bins), over the full scale."""
    img = image if image.ndim == 3 else image[:, :, None]
    top = _top(image) + 1
    return np.stack([np.histogram(img[:, :, c], bins=bins, range=(0, top))[0] for c in range(img.shape[2])])


def focus_score(image: np.ndarray, roi: tuple[int, int, int, int] | None = None) -> float:
    """Variance of the 3x3 Laplacian of the grey image (optionally inside roi = x, y, w, h)."""
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    grey = grey.astype(np.float32) / (_top(image) / 255.0)
    if roi is not None:
        x, y, w, h = roi
        grey = grey[y:y + h, x:x + w]
    return float(cv2.Laplacian(grey, cv2.CV_32F, ksize=3).var())


def specimen_region(image: np.ndarray, margin: float = 0.12, min_fraction: float = 0.005) -> np.ndarray | None:
    """Pixels darker than the dome by ``margin`` of full scale; None if too few to meter on."""
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    g = grey.astype(np.float32) / _top(image)
    dome = float(np.percentile(g, 90))
    region = g < dome - margin
    region = cv2.dilate(region.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    if region.mean() < min_fraction or region.mean() > 0.9:
        return None
    return region


@dataclass
class AutoExposureResult:
    exposure_us: float
    gain_db: float
    converged: bool
    iterations: int
    level: float  # metered percentile level, fraction of full scale
    history: list[tuple[float, float, float]] = field(default_factory=list)  # (exposure, gain, level)


def auto_expose(camera, start_exposure_us: float, start_gain_db: float = 0.0, gamma: float = 1.0,
                target: float = 0.75, percentile: float = 99.0, tolerance: float = 0.04,
                max_iterations: int = 12, max_clipped: float = 0.002, max_exposure_us: float = 200_000.0,
                max_gain_db: float = 12.0, preview: bool = True) -> AutoExposureResult:
    """Bring the ``percentile`` of the specimen's brightness to ``target`` (fraction of full scale).

    Raises exposure before gain (gain adds noise), never lets more than
    ``max_clipped`` of the specimen clip, and stops within ``tolerance`` or
    after ``max_iterations``. Assumes a linear sensor response after the
    camera's output ``gamma`` (output = input^gamma) is undone. A camera without gain
    (a DSLR with no ISO setting) is metered on exposure alone, one without live
    view on captures.
    """
    caps = camera.capabilities() if hasattr(camera, "capabilities") else None
    use_gain = caps is None or caps.gain
    preview = preview and (caps is None or caps.preview)
    exposure = camera.set_exposure(start_exposure_us)
    gain = camera.set_gain(start_gain_db) if use_gain else start_gain_db
    if not use_gain:
        max_gain_db = gain  # exposure alone: what the camera's gain is stays as it is
    history = []
    level = 0.0
    for it in range(1, max_iterations + 1):
        frame = camera.preview() if preview else camera.capture()
        img = frame.image
        region = specimen_region(img)
        top = _top(img)
        sel = img[region] if region is not None else img.reshape(-1, img.shape[-1] if img.ndim == 3 else 1)
        grey = sel.max(axis=-1) if sel.ndim == 2 else sel
        level = float(np.percentile(grey, percentile)) / top
        clipped = float(np.mean(grey >= 0.98 * top))
        history.append((exposure, gain, level))
        if abs(level - target) <= tolerance and clipped <= max_clipped:
            return AutoExposureResult(exposure, gain, True, it, level, history)
        if level < target - tolerance and exposure >= max_exposure_us and gain >= max_gain_db:
            return AutoExposureResult(exposure, gain, False, it, level, history)  # out of range: say so
        # Undo the output gamma to get the linear factor the sensor needs.
        if clipped > max_clipped or level >= 0.98:
            factor = 0.5  # clipped: the percentile says nothing about how far over it is
        else:
            factor = (target / max(level, 1e-3)) ** (1.0 / (gamma or 1.0))
        factor = float(np.clip(factor, 0.125, 8.0))
        want_linear = factor
        new_exposure = min(exposure * want_linear, max_exposure_us)
        remaining = want_linear * exposure / new_exposure  # what exposure could not deliver
        new_gain = gain
        if remaining > 1.0 + 1e-6:
            new_gain = min(gain + 20 * np.log10(remaining), max_gain_db)
        elif use_gain and gain > 0 and want_linear < 1.0:
            # Too bright with gain on: take gain off first, then exposure.
            drop_db = min(gain, -20 * np.log10(want_linear))
            new_gain = gain - drop_db
            new_exposure = exposure * want_linear / 10 ** (-drop_db / 20)
        exposure = camera.set_exposure(new_exposure)
        gain = camera.set_gain(new_gain) if use_gain else gain
    return AutoExposureResult(exposure, gain, False, max_iterations, level, history)
