"""Transparent membranes (wings): kept whole in the mask and offered as their own label.

Through a membrane the dome shows: the pixel is a mix of the dome and the membrane's own
colour, darker than the dome but far lighter than an opaque body, and as smooth as the dome
(its grain is the sensor's noise, not the body's texture), split into cells by thin dark veins.
A faint membrane is partly under the masking threshold, so its cells lose chunks; a body as pale
as the dome (pale-on-pale) is as close to the dome in brightness, but textured.

At the working resolution, on the specimen's box (cheap at 20 MP):

* *membrane-like* pixels stand out from the dome by at least ``distance_share`` of the masking
  threshold (distance smoothed), are darker than it, pass at least ``min_transmission`` of its light
  in every channel (an opaque part stops at least one), and are locally as smooth as the dome (the
  5 x 5 spread of brightness relative to the dome, over the pixels that pass light, under
  ``smooth_factor`` times the dome's own 99th percentile);
* an opening removes the partial pixels along every outline; the remaining regions are cells when
  large enough, wide somewhere (not a strip along a body's rim), hanging on the specimen's largest
  part, and either mostly in the mask already (``min_inside``) or on average above the threshold
  (which the dome, smoothed, never is); too little membrane in all (``min_total_fraction``) is none;
* the cells are closed across the veins and grown to the blurred rim, and back at full resolution
  every such pixel that passes ``min_transmission`` (the veins do not) and stands out by half the
  cells' median distance (the rim's half-coverage point) is membrane.

The membrane joins the main mask (so the wing is whole) and is returned apart, as the label
``masks/<view>.membrane.png`` for the wing-plane tool. See docs/masking.md for the measurements.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class MembraneOptions:
    distance_share: float = 0.6  # of the masking threshold, on the smoothed distance
    min_transmission: float = 0.5  # brightness relative to the dome: opaque bodies are darker
    smooth_factor: float = 1.5  # times the dome's 99th-percentile local spread
    min_inside: float = 0.3  # share of a cell the mask already holds
    min_cell_fraction: float = 0.002  # of the specimen's area (working resolution), and at least 30 px
    # A wing is a large part of what is seen: less membrane than this share of the specimen is taken
    # for pale patches along an outline (a body's rim, partial pixels) and none is reported.
    min_total_fraction: float = 0.02
    window_px: int = 5  # the local spread's window (working pixels): cells between veins are a few wide
    open_px: int = 3  # the opening that removes the partial pixels along outlines


def _transmission(rgb: np.ndarray, bg: np.ndarray) -> np.ndarray:
    """The least of each pixel's three channels as a share of the dome's (float32): a membrane lets
    the dome through in every channel, an opaque part stops at least one (brown on a white dome,
    anything but green on a green screen)."""
    ratio = rgb.astype(np.float32) / np.maximum(bg.astype(np.float32), 1.0)
    return np.minimum(np.minimum(ratio[:, :, 0], ratio[:, :, 1]), ratio[:, :, 2])


def membrane_cells(rgb_w: np.ndarray, bg_w: np.ndarray, dist_w: np.ndarray, specimen_w: np.ndarray,
                   threshold: float, options: MembraneOptions | None = None) -> tuple[np.ndarray, float]:
    """The membrane's region at the working resolution (uint8 0/1, closed across veins; all zeros
    where none) and the cells' median distance from the dome (relative).

    ``dist_w`` is the relative distance from the dome (uint8, 255 = 1), ``specimen_w`` the mask so far
    (0/1) and ``threshold`` the masking threshold (relative)."""
    opt = options or MembraneOptions()
    out = np.zeros(specimen_w.shape, np.uint8)
    if not specimen_w.any():
        return out, 0.0
    # Only the specimen's box and a margin of dome round it (for the dome's own spread) are worked on.
    rows = np.flatnonzero(cv2.reduce(specimen_w, 1, cv2.REDUCE_MAX).ravel())
    cols = np.flatnonzero(cv2.reduce(specimen_w, 0, cv2.REDUCE_MAX).ravel())
    pad = 24
    box = (slice(max(rows[0] - pad, 0), rows[-1] + pad + 1), slice(max(cols[0] - pad, 0), cols[-1] + pad + 1))
    cells, level = _cells(*(np.ascontiguousarray(a[box]) for a in (rgb_w, bg_w, dist_w, specimen_w)), threshold, opt)
    out[box] = cells
    return out, level


def _cells(rgb_w, bg_w, dist_w, specimen_w, threshold: float, opt: MembraneOptions) -> tuple[np.ndarray, float]:
    """membrane_cells on the specimen's box."""
    out = np.zeros(specimen_w.shape, np.uint8)
    lum = cv2.cvtColor(rgb_w, cv2.COLOR_RGB2GRAY).astype(np.float32)
    ratio = lum / np.maximum(cv2.cvtColor(bg_w, cv2.COLOR_RGB2GRAY).astype(np.float32), 1.0)
    trans = _transmission(cv2.GaussianBlur(rgb_w, (0, 0), 1.5), bg_w)
    # The local spread over the pixels that let the dome through only: the veins between narrow cells
    # (and a leg across the wing) do not count as texture.
    passes = (_transmission(rgb_w, bg_w) >= opt.min_transmission).astype(np.float32)
    win = (opt.window_px, opt.window_px)
    weight = np.maximum(cv2.blur(passes, win), 1e-3)
    mean = cv2.blur(ratio * passes, win) / weight
    spread = np.sqrt(np.maximum(cv2.blur(ratio * ratio * passes, win) / weight - mean * mean, 0.0))
    # The dome's own spread: pixels under the threshold well away from the specimen.
    near = cv2.dilate(specimen_w, np.ones((15, 15), np.uint8))
    dome = (near == 0) & (dist_w < threshold * 255)
    sample = spread[::3, ::3][dome[::3, ::3]]
    if sample.size < 100:
        return out, 0.0
    smooth_max = opt.smooth_factor * float(np.percentile(sample, 99))
    ds = cv2.GaussianBlur(dist_w, (0, 0), 1.5).astype(np.float32) / 255.0
    # A median, not a blur, for a cell's mean distance: a blur carries the body's distance onto the
    # dome pixels beside its outline, which would pass as a cell of faint membrane.
    dm = cv2.medianBlur(dist_w, 5).astype(np.float32) / 255.0
    like = (ds >= opt.distance_share * threshold) & (mean < 1.0) & (trans >= opt.min_transmission)
    like &= (spread <= smooth_max) & (cv2.dilate(specimen_w, np.ones((7, 7), np.uint8)) > 0)
    like = cv2.morphologyEx(like.astype(np.uint8), cv2.MORPH_OPEN,
                            cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (opt.open_px, opt.open_px)))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(like, connectivity=8, ltype=cv2.CV_32S)
    if n <= 1:
        return out, 0.0
    # Only what hangs on the specimen itself (its largest part), not a dark corner of the frame.
    _, parts, pstats, _ = cv2.connectedComponentsWithStats(specimen_w, connectivity=8, ltype=cv2.CV_32S)
    body = parts == 1 + int(np.argmax(pstats[1:, cv2.CC_STAT_AREA]))
    on_body = np.bincount(labels[body], minlength=n)
    area = stats[:, cv2.CC_STAT_AREA].astype(np.float64)
    min_px = max(opt.min_cell_fraction * float(np.count_nonzero(specimen_w)), 30.0)
    # Mostly in the mask already, or on average above the threshold (which the smoothed dome never is).
    dm_sum = np.bincount(labels.ravel(), weights=dm.ravel().astype(np.float64), minlength=n)
    # And wide somewhere (a cell, not a strip of partial pixels along a body's outline).
    core = cv2.erode(like, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (7, 7)))
    wide = np.bincount(labels[core > 0], minlength=n) > 0
    keep = (area >= min_px) & wide & (on_body > 0) & ((on_body >= opt.min_inside * area) | (dm_sum >= threshold * area))
    keep[0] = False
    if not keep.any():
        return out, 0.0
    if area[keep].sum() < opt.min_total_fraction * float(np.count_nonzero(specimen_w)):
        return out, 0.0
    cells = keep.astype(np.uint8)[labels]
    level = float(np.median(ds[cells > 0]))
    # Across the veins (a pixel or two wide here) and the opening's trim.
    return cv2.morphologyEx(cells, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (7, 7))), level


def membrane_full(cells_w: np.ndarray, level: float, rgb: np.ndarray, bg: np.ndarray, dist: np.ndarray,
                  options: MembraneOptions | None = None) -> np.ndarray:
    """The membrane at full resolution (uint8 0/1): round the cells (grown by two working pixels to
    the membrane's blurred rim), the pixels that let the dome through (``min_transmission``: not the
    veins, not a leg across the wing) and stand out from it by at least half the cells' median
    distance ``level`` (the rim's half-coverage point)."""
    opt = options or MembraneOptions()
    H, W = rgb.shape[:2]
    out = np.zeros((H, W), np.uint8)
    if not cells_w.any():
        return out
    grown = cv2.dilate(cells_w, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5)))
    h_w, w_w = grown.shape
    x, y, w, h = cv2.boundingRect(grown)
    # The box at full resolution, and the cells enlarged (nearest) into it only, not to the whole frame.
    r0, r1 = -(-y * H // h_w), -(-(y + h) * H // h_w)
    c0, c1 = -(-x * W // w_w), -(-(x + w) * W // w_w)
    box = (slice(r0, r1), slice(c0, c1))
    up = np.zeros((H, W), np.uint8)
    up[box] = grown[(np.arange(r0, r1) * h_w // H)[:, None], (np.arange(c0, c1) * w_w // W)[None, :]]
    rgb_b = cv2.blur(np.ascontiguousarray(rgb[box]), (3, 3))
    trans = _transmission(rgb_b, np.ascontiguousarray(bg[box]))
    d = cv2.blur(np.ascontiguousarray(dist[box]), (3, 3))
    keep = (trans >= opt.min_transmission) & (d >= max(0.5 * level, 0.0) * 255)
    out[box] = up[box] & keep.astype(np.uint8)
    return out
