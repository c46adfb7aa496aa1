"""Soft alpha for cut-outs: each outline pixel's coverage, from its colour between the specimen's and the dome's.

A binary mask's outline is a staircase of whole pixels: a pixel the specimen covers by a third
is either fully in (a dome-coloured fringe, the "halo" of a fat edge) or fully out. On a known
background, a pixel's colour is a mix ``I = a F + (1 - a) B`` of the foreground's colour F and
the background's B, so with local estimates of both, the coverage is the projection

    a = (I - B) . (F - B) / |F - B|^2

(difference matting, as for a blue screen). F is the mean colour of the mask's interior nearby
and B that of the exterior nearby (normalised convolutions), so shading and a dome brighter on
one side are followed. Only a band of a few pixels round the outline is soft; deeper inside
alpha is 1, outside 0. Where specimen and dome are too alike to separate (a pale leg on the
pale dome) or no interior lies near (a hair thinner than the band), the hard mask stays. The
cut-out's colour in the band is F: un-mixed, so no dome colour rims the specimen on a new
background. The binary masks in ``masks/`` stay as they are: reconstruction needs a decision.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class MattingOptions:
    # Soft within this many pixels either side of the mask's outline. Measured on the independent
    # mask world against its true opacity (outline pixels, wing excluded): alpha error 0.177 hard,
    # 0.074 at 1 px, 0.13 at 2 px and 0.15 at 3 px: wider, the band reaches texture and highlights
    # that the two-colour model mistakes for coverage, and legs too thin to hold an interior.
    band_px: int = 1
    sigma_px: float = 3.0  # reach of the local colour estimates
    min_contrast: float = 0.06  # |F - B| below this share of full scale: the hard mask stays


def _blurred(image: np.ndarray, weight: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """The weighted colour sum and the weight, both blurred: a normalised convolution's two halves
    (divided only where they are needed)."""
    return cv2.GaussianBlur(image * weight[..., None], (0, 0), sigma), cv2.GaussianBlur(weight, (0, 0), sigma)


def soft_alpha(image: np.ndarray, mask: np.ndarray, options: MattingOptions | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
    """(alpha float32 0..1, foreground colour in the image's dtype) for an RGB image and its binary mask.

    The foreground colour equals the image away from the outline band."""
    opt = options or MattingOptions()
    rgb = image[:, :, :3] if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
    top = 65535.0 if rgb.dtype == np.uint16 else 255.0
    m = (mask > 0).astype(np.uint8)
    alpha = m.astype(np.float32)
    fg = rgb.copy()
    if not m.any() or m.all():
        return alpha, fg
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * opt.band_px + 1, 2 * opt.band_px + 1))
    inner = cv2.erode(m, k, borderType=cv2.BORDER_REPLICATE)
    outer = cv2.dilate(m, k, borderType=cv2.BORDER_REPLICATE)
    band = (outer > 0) & (inner == 0)
    ys, xs = np.nonzero(band)
    # Only the band's bounding box (plus the estimates' reach) is worked on: at 20 MP the
    # specimen's outline is a small part of the frame.
    pad = int(np.ceil(3 * opt.sigma_px)) + opt.band_px + 1
    y0, y1 = max(ys.min() - pad, 0), min(ys.max() + pad + 1, m.shape[0])
    x0, x1 = max(xs.min() - pad, 0), min(xs.max() + pad + 1, m.shape[1])
    crop = rgb[y0:y1, x0:x1].astype(np.float32) / top
    nf, wf = _blurred(crop, inner[y0:y1, x0:x1].astype(np.float32), opt.sigma_px)
    nb, wb = _blurred(crop, (outer[y0:y1, x0:x1] == 0).astype(np.float32), opt.sigma_px)
    # The rest only at the band's pixels: at 20 MP a few hundred thousand of the crop's millions.
    by, bx = ys - y0, xs - x0
    wf, wb = wf[by, bx], wb[by, bx]
    F = nf[by, bx] / np.maximum(wf, 1e-6)[:, None]
    B = nb[by, bx] / np.maximum(wb, 1e-6)[:, None]
    d = F - B
    dd = np.einsum("ij,ij->i", d, d)
    a = np.einsum("ij,ij->i", crop[by, bx] - B, d) / np.maximum(dd, 1e-12)
    # Both estimates need support nearby (a few percent of the kernel's weight), and a contrast.
    ok = (wf > 0.02) & (wb > 0.02) & (dd > opt.min_contrast ** 2)
    alpha[ys[ok], xs[ok]] = np.clip(a[ok], 0.0, 1.0)
    fg[ys[ok], xs[ok]] = np.clip(F[ok] * top + 0.5, 0, top).astype(rgb.dtype)
    return alpha, fg
