"""Background removal that keeps legs and antennae.

1. Fit the dome (:mod:`.background`) and measure every pixel's relative
   colour distance from it (full resolution, 8-bit arithmetic).
2. At a working resolution: contrast-enhance (CLAHE), find outline pixels
   (where the smoothed distance passes the threshold near the dome; or the edge
   forest, ``detector="forest"``), join them with the clearly-specimen pixels,
   keep the largest outline (and any other large part) and fill it.
3. Inside the filled outline, regions that match the dome (the gap between
   a leg and the body) are background again: thresholding against the
   fitted dome adapts to its gradient and vignetting.
4. Back at full resolution: the outline's edge band and every thin
   structure attached to it are decided pixel by pixel by the distance
   threshold (hysteresis from the filled outline), so legs a pixel wide
   survive any downscaling. Specks and pinholes smaller than a share of the
   image are cleaned last.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from .background import (Background, chroma_distance, chroma_linear_distance, chroma_noise, fit_background,
                         is_chroma_screen, linear_distance, relative_distance)
from .components import (_bbox, _clear, _close_frame_gaps, _fill_holes, _fill_small_holes, _grow_into,
                         _keep_large_parts, _largest, _nonzero, _pocket_pixels, _pockets)
from .edges import EdgeForest, distance_features, edge_features, structured_edges
from .membrane import MembraneOptions, membrane_cells, membrane_full

_FOREST: dict[str, EdgeForest] = {}
# Downscaled by 2 or more, the working resolution cannot see slits of dome a few pixels wide.
SLIT_SCALE = 0.5


@dataclass
class MaskOptions:
    # "threshold" (no learning: as good as the forest on both benchmark worlds, 0.4 s less per image;
    # docs/masking.md), "forest" (the shipped edge forest) or "structured" (OpenCV's, with a model file).
    detector: str = "threshold"
    structured_model: str | None = None
    forest_path: Path | None = None  # a forest of one's own (setting it selects the forest); None: scant's
    clahe_clip: float = 1.0
    clahe_tiles: int = 7
    threshold: float | None = None  # relative distance; None: from the dome's noise
    min_speck_fraction: float = 2e-5
    min_hole_fraction: float = 2e-5
    work_px: int = 1280
    edge_probability: float = 0.5
    # Share of the neighbouring contrast an outline pixel must reach, in linear light (``gamma``),
    # where the distance is linear in a pixel's coverage (I = a F + (1 - a) B): the share is the
    # coverage the outline keeps. 0.5 is the half-coverage point, the truth of both benchmark worlds
    # and of the scan's ground_truth/masks (IoU 0.982 independent, 0.988 project; docs/masking.md,
    # "One outline share"); before 2026-12-22 it was 0.3, a quarter-covered pixel kept.
    edge_fraction: float = 0.5
    # The same share for the silhouette (MaskResult.silhouette): the mask plus every structure touching
    # it that keeps this share, a superset for the visual hull, which loses any leg a mask leaves out
    # (at 0.5 a leg under half a pixel wide is lost; 0.3 keeps a quarter-covered pixel). 0: none.
    silhouette_fraction: float = 0.3
    # The camera's tone curve: encoded = linear ** gamma (ScanConfig.camera.gamma; 1 = linear). At
    # gamma 0.55 a half-covered pixel of a dark leg shows only a third of the leg's encoded contrast.
    gamma: float = 1.0
    edge_reach_px: int = 2  # the neighbourhood's radius for that contrast
    # Dome seen through the specimen is ringed by its outline, a step of at least the threshold
    # within a pixel or two; a highlight that happens to match the dome's colour (a polished pin)
    # is ringed by smooth shading. The ring's mean slope, in thresholds per pixel, that separates them.
    pocket_slope: float = 1.0
    # ... per pixel of an edge this sharp (the outline's median rise per pixel, as a share of its
    # contrast); softer images (an enlarged or defocused frame) get a proportionally gentler slope:
    # highlights and rims soften alike. 0: per pixel whatever the image (docs/masking.md).
    pocket_sharpness: float = 0.33
    # Dome-matching regions inside the mask with a steep rim are background from this many pixels
    # up (0: only those of min_hole_fraction, as before).
    enclosed_min_px: int = 2
    # A part apart from the specimen, at the frame's edge in its outer half, darker than the dome
    # and of the dome's colour (the sine of the angle between the two under this) is the dome's rim
    # in shadow, not specimen: vignetting steeper than the fitted dome follows, or one corner darker
    # than the others. Measured: 0.006-0.01 on such corners, 0.06-0.32 on the specimens' bodies.
    rim_max_sine: float = 0.03
    frame_gap_fraction: float = 0.03  # longest gap closed along the frame's edge, of its short side
    # What is behind the specimen: "dome" (the illumination dome: the distance is the largest channel's
    # difference), "chroma" (a green or blue screen: shadows keep its colour and stay background), or
    # "auto" (chroma when the fitted background is saturated, else dome).
    background: str = "auto"
    # Transparent membranes (wings, membrane.py): kept whole in the mask and returned as their own
    # label; None turns the step off (the mask as before it).
    membrane: MembraneOptions | None = field(default_factory=MembraneOptions)

    @classmethod
    def from_config(cls, masking, camera=None) -> "MaskOptions":
        """From scan.yaml's masking section; ``camera`` (its camera section) gives the tone curve."""
        return cls(detector=masking.detector, structured_model=masking.structured_model, background=masking.background,
                   clahe_clip=masking.clahe_clip, clahe_tiles=masking.clahe_tiles,
                   threshold=None if masking.threshold == "auto" else float(masking.threshold),
                   min_speck_fraction=masking.min_speck_fraction, min_hole_fraction=masking.min_hole_fraction,
                   work_px=masking.work_px, edge_fraction=masking.edge_fraction,
                   silhouette_fraction=masking.silhouette_fraction, rim_max_sine=masking.rim_max_sine,
                   gamma=1.0 if camera is None else float(camera.gamma))


@dataclass
class MaskResult:
    mask: np.ndarray  # (H, W) uint8, 255 = specimen
    threshold: float
    background: Background
    edges: np.ndarray  # working-resolution outline probability (0..1)
    warnings: list[str] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    mode: str = "dome"  # the background model used: dome or chroma
    # (H, W) uint8, 255 = transparent membrane (also in ``mask``); None when none was found.
    membrane: np.ndarray | None = None
    # (H, W) uint8, 255 = the mask and the fainter outline round it (MaskOptions.silhouette_fraction), a
    # superset for the visual hull; None when that share is off.
    silhouette: np.ndarray | None = None

    @property
    def coverage(self) -> float:
        return float(np.count_nonzero(self.mask)) / self.mask.size

    def record(self) -> dict:
        return {"threshold": round(self.threshold, 5), "background": self.mode,
                "dome_noise": round(self.background.noise, 5),
                "dome_fraction": round(self.background.fraction, 4), "coverage": round(self.coverage, 5),
                "membrane_px": 0 if self.membrane is None else int(np.count_nonzero(self.membrane)),
                "silhouette_px": None if self.silhouette is None else int(np.count_nonzero(self.silhouette)),
                "warnings": self.warnings, "timings_s": {k: round(v, 4) for k, v in self.timings.items()}}


def to_uint8(image: np.ndarray) -> np.ndarray:
    """8-bit RGB for masking; 16-bit input keeps its top byte, grey becomes three channels."""
    if image.ndim == 2:
        image = cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
    if image.shape[2] == 4:
        image = image[:, :, :3]
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
    elif image.dtype != np.uint8:
        raise ValueError(f"images must be 8- or 16-bit, not {image.dtype}")
    return np.ascontiguousarray(image)


def _forest(path: Path | None) -> EdgeForest:
    key = str(path or "")
    if key not in _FOREST:
        _FOREST[key] = EdgeForest.load(path) if path else EdgeForest.load()
    return _FOREST[key]


def mask_image(image: np.ndarray, options: MaskOptions | None = None) -> MaskResult:
    """Mask one image (RGB, 8 or 16 bit): 255 where the specimen (and its pin) is."""
    opts = options or MaskOptions()
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    rgb = to_uint8(image)
    H, W = rgb.shape[:2]
    bg = fit_background(rgb)
    mode = opts.background
    if mode not in ("dome", "chroma", "auto"):
        raise ValueError(f"masking background {mode!r}: use dome, chroma or auto")
    if mode == "auto":
        mode = "chroma" if is_chroma_screen(bg) else "dome"
    if mode == "chroma":
        # A shadow on a green screen keeps the screen's colour: the distance ignores brightness.
        bg = replace(bg, noise=chroma_noise(rgb, bg))
        dist = chroma_distance(rgb, bg)
    else:
        dist = relative_distance(rgb, bg)
    # Clearly above the dome's own scatter, and never below 3 % (dust, dome texture).
    thr = opts.threshold if opts.threshold is not None else max(1.25 * bg.noise, 0.03)
    t_low = int(np.ceil(thr * 255))
    timings["background"] = time.perf_counter() - t0

    # ---------------------------------------------------------------- outline at working resolution
    t1 = time.perf_counter()
    scale = min(1.0, opts.work_px / max(H, W))
    if scale < 1.0:
        w, h = max(int(round(W * scale)), 16), max(int(round(H * scale)), 16)
        rgb_w = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
        # From the fitted copy, not the full-size dome (a 20 MP reduction saved; the dome is smooth).
        bg_w = cv2.resize(bg.small, (w, h), interpolation=cv2.INTER_LINEAR) if bg.small is not None else \
            cv2.resize(bg.image, (w, h), interpolation=cv2.INTER_AREA)
        dist_w = cv2.resize(dist, (w, h), interpolation=cv2.INTER_AREA)
    else:
        rgb_w, bg_w, dist_w = rgb, bg.image, dist
    if opts.detector == "structured":
        _, smooth, _, _ = distance_features(dist_w, thr)
        edges = structured_edges(rgb_w, opts.structured_model)
    elif opts.detector == "forest" or opts.forest_path is not None:
        feats, cand = edge_features(rgb_w, bg_w, dist_w, thr, opts.clahe_clip, opts.clahe_tiles)
        smooth = feats[:, :, 1]
        edges = _forest(opts.forest_path).probability(feats, cand)
    else:  # "threshold": an outline candidate is outline where the smoothed distance passes the threshold
        # (only the distance's features: the forest's other nine were most of this step's time).
        _, smooth, _, cand = distance_features(dist_w, thr)
        edges = (cand & (smooth > 1.0)).astype(np.float32)
    timings["edges"] = time.perf_counter() - t1

    t2 = time.perf_counter()
    strong_w = (smooth > 2.0).astype(np.uint8)  # twice the threshold, smoothed: surely specimen
    solid = strong_w | (edges > opts.edge_probability).astype(np.uint8)
    solid = cv2.morphologyEx(solid, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    area_w = solid.shape[0] * solid.shape[1]
    solid = _keep_large_parts(solid, max(int(opts.min_speck_fraction * area_w), 4))
    warnings: list[str] = []
    if not solid.any():
        warnings.append("no specimen found: the image looks like empty dome")
        timings["total"] = time.perf_counter() - t0
        return MaskResult(np.zeros((H, W), np.uint8), thr, bg, edges, warnings, timings, mode)
    # Where the specimen leaves the frame (the pin, mostly), a short gap along the frame's edge
    # between two of its runs is closed, so that what they enclose is judged like any enclosed part.
    filled = _fill_holes(_close_frame_gaps(solid, max(int(opts.frame_gap_fraction * min(solid.shape)), 2)))
    # Enclosed dome: filled-in pixels that match the dome, in regions too big to be a pinhole,
    # ringed by an outline (not by the smooth shading round a highlight).
    dome_like = (filled > 0) & (solid == 0) & (smooth < 1.0) & (edges < opts.edge_probability)
    if scale <= SLIT_SCALE:
        # Decided at full resolution instead (below), where the rim is sharp and the cut exact:
        # measured on the 20 MP views, deciding here first loses boundary F.
        enclosed = np.zeros(dome_like.shape, np.uint8)
    else:
        # Slope per full-resolution pixel. The ring is two pixels: these regions end where the
        # smoothed distance passes the threshold, about a pixel short of the rise.
        enclosed = _pockets(dome_like.astype(np.uint8), dist_w, opts.pocket_slope * t_low / scale,
                            max(int(opts.min_hole_fraction * area_w), 2), ring_px=2)
    core_w = (filled > 0) & (enclosed == 0)
    timings["outline"] = time.perf_counter() - t2

    # ---------------------------------------------------------------- full-resolution decision
    t3 = time.perf_counter()
    core = core_w.astype(np.uint8)
    if scale < 1.0:
        core = cv2.resize(core, (W, H), interpolation=cv2.INTER_NEAREST)
    # A pixel is specimen where it stands out from the dome by the threshold and by a share of
    # the contrast next to it: a quarter-covered pixel at a leg's side passes, the blur halo
    # beside a dark body (a few percent of its contrast) does not. 8-bit OpenCV throughout:
    # at 20 MP every full-resolution pass counts.
    reach = np.ones((2 * opts.edge_reach_px + 1,) * 2, np.uint8)
    # The contrast and the share in linear light, where they measure coverage (the threshold stays
    # on the encoded distance, which the dome's noise was measured on).
    if mode == "chroma":
        # The screen's angle is not linear in coverage: the share is taken of the distance from the
        # screen as shadowed here (background.chroma_linear_distance). Measured on 4 green-screen views
        # of the independent world: thin recall 0.943 -> 0.999, IoU 0.983 -> 0.987 (docs/masking.md).
        lin = chroma_linear_distance(rgb, bg, cv2.compare(dist, t_low, cv2.CMP_LT), opts.gamma)
        contrast = cv2.dilate(lin, reach)

        def share_of(fraction):
            return contrast * np.float32(fraction)
    else:
        linear = mode == "dome" and opts.gamma != 1.0
        lin = linear_distance(rgb, bg.image, opts.gamma) if linear else dist
        contrast = cv2.dilate(lin, reach)

        def share_of(fraction):
            return cv2.convertScaleAbs(contrast, alpha=fraction)
    above = cv2.compare(dist, t_low, cv2.CMP_GE)

    def outline_at(fraction):  # 0/1: above the threshold and this share of the contrast next to it
        return cv2.threshold(cv2.bitwise_and(above, cv2.compare(lin, share_of(fraction), cv2.CMP_GE)), 0, 1,
                             cv2.THRESH_BINARY)[1]

    weak = outline_at(opts.edge_fraction)
    # Trust the outline's interior; decide its edge band (width of the downscaling) per pixel.
    r = int(np.ceil(1.0 / scale)) + 1
    inner = cv2.erode(core, np.ones((2 * r + 1, 2 * r + 1), np.uint8))  # square: separable, fast
    mask = cv2.bitwise_or(inner, cv2.bitwise_and(weak, cv2.dilate(core, np.ones((3, 3), np.uint8))))
    area = H * W
    pocket_slope = opts.pocket_slope * t_low
    if opts.pocket_sharpness > 0:
        sharpness = edge_sharpness(mask, dist, t_low)
        if sharpness is not None:
            pocket_slope *= min(1.0, sharpness / opts.pocket_sharpness)
    if scale <= SLIT_SCALE:
        # Slits of dome a pixel wide at the working resolution (between a wing and the body) are
        # several pixels wide here: dome-like regions inside the outline go, as at step 3.
        box = _bbox(mask, 2)
        if box is not None:
            m, wk = mask[box], weak[box]
            ys, xs, _ = _pocket_pixels(cv2.subtract(m, wk), dist[box], pocket_slope,
                                       max(int(opts.min_hole_fraction * area), 4))
            m[ys, xs] = 0
    # Hysteresis: every above-threshold structure touching the specimen belongs to it (thin legs).
    mask, parts = _grow_into(weak, mask)
    mask = _clean_parts(mask, parts, max(int(opts.min_speck_fraction * area), 4), rgb, bg.image, opts.rim_max_sine)
    mask = _fill_small_holes(mask, max(int(opts.min_hole_fraction * area), 4))
    # Enclosed dome of any size stays dome: inside the filled mask, every region whose pixels
    # match the dome (under the threshold) and that a steep rise rings (the rim rule of step 3)
    # is background, however small: the gaps between crossing legs. A pinhole in the body (a
    # highlight or a pale spot that happens to match the dome) fades into its surroundings and
    # stays filled. Deciding small holes by size alone filled every gap under the hole size.
    box = _bbox(mask, 2)
    if box is not None and opts.enclosed_min_px > 0:
        m, d = mask[box], dist[box]
        dome_px = cv2.bitwise_and(m, cv2.threshold(d, t_low - 1, 1, cv2.THRESH_BINARY_INV)[1])
        # At least three pixels across somewhere: a slit of a pixel or two is a highlight along a
        # pin or leg as often as dome (and blur decides those pixels anyway).
        ys, xs, ids = _pocket_pixels(dome_px, d, pocket_slope, opts.enclosed_min_px)
        if len(ys):
            pockets = np.zeros(m.shape, np.uint8)
            pockets[ys, xs] = 1
            # The pockets are whole 4-connected parts of dome_px: its labels name them.
            wide = np.zeros(int(ids.max()) + 1, bool)
            wide[ids[cv2.erode(pockets, np.ones((3, 3), np.uint8))[ys, xs] > 0]] = True
            gone = wide[ids]
            m[ys[gone], xs[gone]] = 0
    timings["refine"] = time.perf_counter() - t3

    # ---------------------------------------------------------------- transparent membranes
    membrane = None
    if opts.membrane is not None:
        t4 = time.perf_counter()
        # The mask as decided at full resolution, at the working one (core_w reaches a pixel past it).
        mask_w = mask if scale == 1.0 else cv2.resize(mask, (rgb_w.shape[1], rgb_w.shape[0]),
                                                         interpolation=cv2.INTER_NEAREST)
        cells, level = membrane_cells(rgb_w, bg_w, dist_w, mask_w, thr, opts.membrane)
        if cells.any():
            found = membrane_full(cells, level, rgb, bg.image, dist, opts.membrane)
            if found.any():
                mask |= found  # the whole membrane is specimen, faint cells too
                membrane = found * 255
        timings["membrane"] = time.perf_counter() - t4
    silhouette = None
    if opts.silhouette_fraction > 0:
        # The mask grown into the fainter outline touching it: rims under the mask's share and legs
        # too thin for it to keep (dome-like pockets stay out: they are under the threshold).
        t5 = time.perf_counter()
        low = outline_at(min(opts.silhouette_fraction, opts.edge_fraction))
        silhouette = cv2.threshold(_grow_into(low, mask)[0], 0, 255, cv2.THRESH_BINARY)[1]
        timings["silhouette"] = time.perf_counter() - t5
    timings["total"] = time.perf_counter() - t0
    if bg.fraction < 0.3:
        warnings.append(f"only {bg.fraction:.0%} of the image matched a smooth dome: check the lighting")
    return MaskResult(cv2.threshold(mask, 0, 255, cv2.THRESH_BINARY)[1], thr, bg, edges, warnings, timings, mode,
                      membrane, silhouette)


def edge_sharpness(mask: np.ndarray, dist: np.ndarray, t_low: int, reach: int = 3) -> float | None:
    """How sharp the image's edges are: the median, over the outline pixels of ``mask`` (0/1) next
    to a clear contrast (the largest ``dist`` within ``reach`` px at least 4 thresholds), of the
    distance's slope (Sobel, per pixel) as a share of that contrast. Measured 0.34-0.47 on camera-
    sharp images (blur 0.5-0.9 px), 0.16 on one enlarged 4x (the stencil's own width caps the sharp
    end, so not a quarter). None without such pixels."""
    box = _bbox(mask, reach + 1)
    if box is None:
        return None
    m, d = mask[box], dist[box]
    edge = cv2.subtract(m, cv2.erode(m, np.ones((3, 3), np.uint8)))
    edge[:reach, :], edge[-reach:, :], edge[:, :reach], edge[:, -reach:] = 0, 0, 0, 0  # stencils inside
    ys, xs = _nonzero(edge)
    if len(ys) < 20:
        return None

    def at(dy, dx):  # at the outline's pixels only (at 20 MP a few hundred thousand of millions)
        return d[ys + dy, xs + dx].astype(np.float32)

    # The largest distance within reach (the stencil inside the box: the window's plain maximum).
    contrast = cv2.dilate(d, np.ones((2 * reach + 1,) * 2, np.uint8))[ys, xs].astype(np.float32)
    gx = at(-1, 1) + 2 * at(0, 1) + at(1, 1) - at(-1, -1) - 2 * at(0, -1) - at(1, -1)
    gy = at(1, -1) + 2 * at(1, 0) + at(1, 1) - at(-1, -1) - 2 * at(-1, 0) - at(-1, 1)
    clear = contrast >= 4 * t_low
    if clear.sum() < 20:
        return None
    return float(np.median(np.hypot(gx, gy)[clear] / 8.0 / contrast[clear]))


def _clean_parts(mask: np.ndarray, parts, min_px: int, rgb: np.ndarray, dome: np.ndarray,
                 max_sine: float) -> np.ndarray:
    """``mask`` without specks (parts under ``min_px``, the largest part stays) and without the parts
    that are the dome's rim in shadow (MaskOptions.rim_max_sine). ``parts`` is ``_grow_into``'s
    labelling (labels, stats, which labels are in ``mask``, and what was labelled or None): the mask's
    parts are those labels."""
    labels, stats, alive, both = parts
    if np.count_nonzero(alive) <= 1:
        return mask
    H, W = mask.shape
    x, y, w, h, areas = (stats[:, k] for k in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP, cv2.CC_STAT_WIDTH,
                                                cv2.CC_STAT_HEIGHT, cv2.CC_STAT_AREA))
    largest = _largest(labels, stats, alive, both)
    drop = alive & (areas < min_px)
    drop[largest] = False
    at_edge = (x == 0) | (y == 0) | (x + w == W) | (y + h == H)
    for i in np.flatnonzero(at_edge & alive & ~drop):
        if i == largest or max_sine <= 0:
            continue
        box = (slice(y[i], y[i] + h[i]), slice(x[i], x[i] + w[i]))
        ys, xs = _nonzero(cv2.compare(labels[box], int(i), cv2.CMP_EQ))
        # Its nearest pixel to the frame's centre, as a share of the corner's distance.
        r = np.hypot((xs + x[i] + 0.5) / W * 2 - 1, (ys + y[i] + 0.5) / H * 2 - 1) / np.sqrt(2.0)
        if r.min() < 0.5:
            continue
        c = rgb[box][ys, xs].astype(np.float32)
        b = dome[box][ys, xs].astype(np.float32)
        cb, cc, bb = np.einsum("ij,ij->i", c, b), np.einsum("ij,ij->i", c, c), np.einsum("ij,ij->i", b, b)
        sine = np.sqrt(np.maximum(1.0 - cb * cb / np.maximum(cc * bb, 1.0), 0.0))
        drop[i] = cc.mean() < bb.mean() and sine.mean() < max_sine
    return _clear(mask, labels, stats, np.flatnonzero(drop))


def write_cutouts(image: np.ndarray, mask: np.ndarray, png: Path, jpg: Path | None = None,
                  jpeg_quality: int = 95) -> None:
    """RGBA cut-out and a black-background JPEG: alpha is the mask, soft on the outline (matting.py: each
    outline pixel's coverage, its colour un-mixed from the dome's); colour untouched inside."""
    from ..project import write_image
    from .matting import soft_alpha

    if image.ndim == 2:
        image = cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
    image = image[:, :, :3]
    a, colour = soft_alpha(image, mask)
    top = 255.0 if image.dtype == np.uint8 else 65535.0
    alpha = np.clip(a * top + 0.5, 0, top).astype(image.dtype)
    write_image(png, np.dstack([colour, alpha]))
    if jpg is not None:
        black = (to_uint8(colour).astype(np.float32) * a[:, :, None] + 0.5).astype(np.uint8)
        write_image(jpg, black, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
