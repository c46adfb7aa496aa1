"""The focus measure: each slice's focus energy (the squared 3x3 Laplacian averaged over a
Gaussian window), at the energy map's scale and resampled into the reference frame, where pass 1
folds it into the running arg-max."""

from __future__ import annotations

import cv2
import numpy as np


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
        if k == 1:
            out[r0:r1] = _squared_laplacian(rows)[r0 - a0:r0 - a0 + (r1 - r0)]
        elif rows.dtype == np.uint8:
            # Squared in NumPy and scaled once the map is reduced: half the time of OpenCV's
            # scaled 16-bit product (20 MP: 18 against 38 ms a slice).
            lap = cv2.Laplacian(rows, cv2.CV_16S, ksize=3)[r0 - a0:r0 - a0 + (r1 - r0), :w // k * k]
            cv2.resize(np.square(lap, dtype=np.float32), (w // k, (r1 - r0) // k), dst=out[r0 // k:r1 // k],
                       interpolation=cv2.INTER_AREA)
        else:
            sq = _squared_laplacian(rows)[r0 - a0:r0 - a0 + (r1 - r0)]
            cv2.resize(sq[:, :w // k * k], (w // k, (r1 - r0) // k), dst=out[r0 // k:r1 // k],
                       interpolation=cv2.INTER_AREA)
    if k != 1 and grey.dtype == np.uint8:
        out *= np.float32(1.0 / 255**2)
    return cv2.GaussianBlur(out, (0, 0), sigma * e)


def energy_scale(shape, requested: float | None) -> float:
    """Scale of the focus-energy and index maps: half size from 3000 px wide (20 MP: a 2-px
    step in the index is finer than the depth of field resolves, and pass 1's per-pixel work
    drops fourfold)."""
    if requested is not None:
        return float(requested)
    return 0.5 if shape[1] >= 3000 else 1.0


def _frame_scaling(e: float) -> np.ndarray:
    """Full-resolution pixel indices -> those of an INTER_AREA resize by ``e`` (pixel centres kept)."""
    return np.array([[e, 0.0, 0.5 * e - 0.5], [0.0, e, 0.5 * e - 0.5], [0.0, 0.0, 1.0]])


def energy_in_reference(grey: np.ndarray, T: np.ndarray, g: float, e: float, sigma: float):
    """The focus energy of a slice (its grey in its own dtype, window ``sigma``) resampled into the
    reference frame (at scale ``e``), where the slice covers it (None: everywhere), and the 2nd
    percentile of its energy (its quietest parts: noise, where the slice has something out of
    focus)."""
    if np.allclose(T, np.eye(3)):
        energy = _energy_map(grey, sigma, e) * (g * g)
        return energy, None, float(np.percentile(energy[::7, ::7], 2))
    S = _frame_scaling(e)
    Te = S @ T @ np.linalg.inv(S)  # in the energy map's pixels
    if e == 1.0:
        # Measured on the slice as it will be fused: resampled into the reference frame.
        # (Measured in the slice's own frame and the energy resampled, 2 MP x 30 lost 0.3 dB,
        # with or without correcting the Laplacian for the slice's magnification: the
        # interpolation's softening of the finest detail is part of what is fused.)
        energy = _energy_map(grey, sigma, e, T)
    else:
        # At half scale (or below) that softening is below the map's resolution (20 MP x 30: 0.007 dB),
        # and resampling the energy map instead of the full-resolution grey saves most of
        # the per-slice cost of the measure (bilinear warpAffine: 120 ms of CPU at 20 MP).
        own = _energy_map(grey, sigma, e)
        energy = cv2.warpAffine(own, Te[:2].astype(np.float32), (own.shape[1], own.shape[0]),
                                flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    if g != 1.0:
        energy *= g * g  # exposure-corrected energy
    eh, ew = energy.shape
    # The slice's quietest energies: where nothing is in focus, the noise's (see clean_index).
    quiet = float(np.percentile(energy[::7, ::7], 2))
    if e == 1.0:
        cover = cv2.warpAffine(np.ones((eh, ew), np.uint8), Te[:2].astype(np.float32), (ew, eh),
                               flags=cv2.INTER_NEAREST, borderValue=0)
    else:
        # The slice's outline drawn instead of a frame of ones resampled (20 MP: 19 of the 90 ms a
        # slice this step took); the two differ by a pixel along the outline at most.
        corners = Te[:2] @ np.array([[0, ew - 1, ew - 1, 0], [0, 0, eh - 1, eh - 1], [1, 1, 1, 1]], float)
        cover = np.zeros((eh, ew), np.uint8)
        cv2.fillConvexPoly(cover, np.round(corners.T * 16).astype(np.int32), 1, cv2.LINE_8, 4)
    np.putmask(energy, cover == 0, -1.0)  # never taken from where the slice has no pixels
    return energy, cover.view(bool), quiet
