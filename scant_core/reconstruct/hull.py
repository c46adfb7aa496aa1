"""Visual hull by octree carving with distance transforms of the masks.

Each view's mask becomes a signed distance field in pixels (positive outside
the specimen). A cubic cell whose centre projects to a pixel farther outside
than the cell's projected radius is entirely outside the specimen in that view
and is carved; one deeper inside than its radius in every view is entirely
inside. Only the cells in between are split, so the work follows the surface
(about N² cells at N³ resolution), not the volume. The finest cells keep the
largest per-view signed distance (in millimetres at their depth) as a smooth
field whose zero level marching cubes turns into the mesh.

A visual hull cannot see concavities, and any specimen pixel a mask misses cuts
real geometry away in every cell that projects onto it: masks are dilated by
``dilate_px`` first, which costs a fraction of a pixel of fattening instead.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Sequence

import cv2
import numpy as np

from ..geometry import PinholeCamera


class ReconstructionError(ValueError):
    """Inputs that cannot be reconstructed; the message says which and why."""


@dataclass
class HullOptions:
    resolution: int = 384  # finest cells along the box's longest side, rounded up to coarse_cells * 2^k (512)
    dilate_px: int = 1
    # At the working resolution (working.py), grow the masks by at least ceil(voxel px - 1): a leg two
    # pixels wide then spans over two voxels, so the grid's samples do not break it. The 72-view 2 MP
    # scan (2.7 px a voxel, 2 px): 3 -> 7 of 8 legs and antennae whole, F 0.949 -> 0.946. Off by default:
    # on the 8-view quick demo the fatter hull left a piece hanging 2.9 mm below the body after pin removal.
    dilate_to_voxel: bool = False
    coarse_cells: int = 16  # cells along the side of the first (bounding) grid
    min_framed: float = 0.75  # fraction of the views that must frame a cell for it to be kept


@dataclass
class HullResult:
    vertices: np.ndarray
    faces: np.ndarray
    voxel_mm: float
    bounds: np.ndarray  # 2 x 3, mm
    timings: dict = field(default_factory=dict)
    cells: dict = field(default_factory=dict)


def signed_distance(mask: np.ndarray, dilate_px: int = 0) -> np.ndarray:
    """Pixels to the outline, positive outside the mask, negative inside (float32)."""
    m = (mask > 0).astype(np.uint8)
    if dilate_px > 0:
        m = cv2.dilate(m, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * dilate_px + 1,) * 2))
    outside = cv2.distanceTransform(1 - m, cv2.DIST_L2, 5)
    inside = cv2.distanceTransform(m, cv2.DIST_L2, 5)
    # The outline lies half a pixel between an inside and an outside pixel centre.
    return np.where(m > 0, 0.5 - inside, outside - 0.5).astype(np.float32)


def sample_bilinear(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear samples of a float image at pixel-index coordinates (any number of points)."""
    n = len(u)
    cols = 4096  # cv2.remap maps must stay below 32767 on each side
    rows = -(-n // cols)
    mu = np.zeros(rows * cols, np.float32)
    mv = np.zeros(rows * cols, np.float32)
    mu[:n], mv[:n] = u, v
    out = cv2.remap(img, mu.reshape(rows, cols), mv.reshape(rows, cols), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1)[:n]


class Silhouette:
    """One view's mask as a signed distance field (px), cropped to the mask's box and a margin.

    Outside the crop (but inside the frame) the distance is at least the distance to the crop plus
    the margin: every mask pixel lies ``margin`` inside the crop. The margin is wider than any
    finest cell's projected radius plus the carving slack, so a cell outside the crop is outside
    the view exactly when the full field says so, and the field of the finest cells (clipped to
    one voxel) is the full field's; only coarse cells near the crop are split once more. A 20 MP
    frame's pin and body cover about a quarter of it: the crop keeps that much of the field.
    """

    def __init__(self, camera: PinholeCamera, mask: np.ndarray, dilate_px: int):
        if mask.shape[:2] != (camera.height, camera.width):
            raise ReconstructionError(f"mask is {mask.shape[1]} x {mask.shape[0]} px but its camera is "
                                      f"{camera.width} x {camera.height}")
        self.cam = camera
        self.f = float(camera.K[0, 0])
        h, w = mask.shape[:2]
        self.size = (w, h)
        m = mask > 0
        rows, cols = np.flatnonzero(m.any(axis=1)), np.flatnonzero(m.any(axis=0))
        self.margin = 16 + dilate_px + int(np.ceil(0.01 * np.hypot(w, h)))
        if len(rows):
            y0, y1 = max(rows[0] - self.margin, 0), min(rows[-1] + self.margin + 1, h)
            x0, x1 = max(cols[0] - self.margin, 0), min(cols[-1] + self.margin + 1, w)
        else:
            y0, y1, x0, x1 = 0, min(h, 2), 0, min(w, 2)
        self.box = (x0, y0, x1, y1)
        # Every (dilated) mask pixel lies margin - dilate_px inside the crop; less the outline's half
        # pixel and a pixel of slack for the chamfer distance's approximation.
        self.floor = float(self.margin - dilate_px - 1.5)
        self.sdf = signed_distance(m[y0:y1, x0:x1], dilate_px)
        # What a view does not frame, it knows nothing about (NaN in classify): at steep pitches the
        # abdomen's tip can leave the frame. Cells too few views frame count as outside instead
        # (HullOptions.min_framed): the pin runs out of every frame, and is cut where most lose it.

    @property
    def nbytes(self) -> int:
        return int(self.sdf.nbytes)

    def classify(self, centres: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
        """Per cell: signed distance (px) at its centre and its projected radius (px)."""
        pc = centres @ self.cam.R.T + self.cam.t
        z = pc[:, 2]
        u = pc[:, 0] / z * self.f + self.cam.K[0, 2] - 0.5
        v = pc[:, 1] / z * self.cam.K[1, 1] + self.cam.K[1, 2] - 0.5
        w, h = self.size
        inside = (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1) & (z > radius)
        d = np.full(len(centres), np.nan, np.float32)
        if inside.any():
            x0, y0, x1, y1 = self.box
            # In float32 before the shift: cv2.remap rounds the same map values the full frame gave.
            uc = u[inside].astype(np.float32) - np.float32(x0)
            vc = v[inside].astype(np.float32) - np.float32(y0)
            dx = np.maximum(np.maximum(-uc, uc - (x1 - x0 - 1)), 0.0)
            dy = np.maximum(np.maximum(-vc, vc - (y1 - y0 - 1)), 0.0)
            off = (dx > 0) | (dy > 0)
            di = np.empty(len(uc), np.float32)
            if (~off).any():
                di[~off] = sample_bilinear(self.sdf, uc[~off], vc[~off])
            di[off] = np.hypot(dx[off], dy[off]) + self.floor  # a lower bound (see the class)
            d[inside] = di
        rad = self.f * radius / np.maximum(z - radius, 1e-6)
        return d, rad, z


_View = Silhouette  # the name before the crop


def _carve(views: list[_View], centres: np.ndarray, half: float, min_framed: float):
    """Split cells into outside (any view that frames them), inside (every such view) and unknown."""
    radius = half * np.sqrt(3.0)
    outside = np.zeros(len(centres), bool)
    inside = np.ones(len(centres), bool)
    framed = np.zeros(len(centres), np.int32)
    for view in views:
        d, rad, _ = view.classify(centres, radius)
        seen = ~np.isnan(d)
        framed += seen
        outside |= seen & (d > rad + 0.75)  # + the distance transform's and the bilinear lookup's slack
        inside &= ~seen | (d < -(rad + 0.75))
    outside |= framed < min_framed * len(views)
    return outside, inside & ~outside


def _children(centres: np.ndarray, half: float) -> np.ndarray:
    q = half / 2.0
    offs = np.array([[dx, dy, dz] for dx in (-q, q) for dy in (-q, q) for dz in (-q, q)])
    return (centres[:, None, :] + offs[None]).reshape(-1, 3)


def _scene_cube(views: list[_View]) -> tuple[np.ndarray, float]:
    """A cube round the rotation centre that holds everything every view frames."""
    half = 0.0
    for v in views:
        c = v.cam
        dist = float(np.linalg.norm(c.center))
        half = max(half, 0.5 * np.hypot(c.width, c.height) * dist / v.f)
    return np.zeros(3), half


def _octree(views: list[_View], centre: np.ndarray, half_side: float, cells0: int, levels: int, min_framed: float):
    """Carve down ``levels`` splits; returns the finest unknown cells, the inside cells per level, sizes."""
    step = 2 * half_side / cells0
    ax = (np.arange(cells0) + 0.5) * step - half_side
    centres = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3) + centre
    half = step / 2.0
    full: list[tuple[np.ndarray, float]] = []
    counts = []
    for lvl in range(levels + 1):
        outside, inside = _carve(views, centres, half, min_framed)
        counts.append((len(centres), int(inside.sum()), int(outside.sum())))
        if inside.any():
            full.append((centres[inside], half))
        unknown = centres[~outside & ~inside]
        if lvl == levels:
            return unknown, full, half, counts
        centres = _children(unknown, half)
        half /= 2.0


@dataclass
class HullField:
    """The hull as a sampled field (mm, positive outside) on a cubic grid with one cell of margin."""
    values: np.ndarray  # (n + 2)^3 float32, clipped to +-voxel
    origin: np.ndarray  # mm; grid index j + 1 samples the centre of cell j
    voxel_mm: float
    bounds: np.ndarray
    timings: dict
    cells: dict

    def centres(self, index: np.ndarray) -> np.ndarray:
        """Cell centres in mm of grid indices (k, 3)."""
        return self.origin + (np.asarray(index, np.float64) - 0.5) * self.voxel_mm


def field_to_mesh(hf: HullField) -> tuple[np.ndarray, np.ndarray]:
    """Marching cubes at the field's zero level, outward-facing triangles in mm."""
    from skimage.measure import marching_cubes

    if hf.values.min() >= 0:
        raise ReconstructionError("the visual hull is empty at this resolution")
    verts, faces, _, _ = marching_cubes(-hf.values, level=0.0, spacing=(hf.voxel_mm,) * 3)
    verts = verts + hf.origin - 0.5 * hf.voxel_mm  # grid index j + 1 samples the centre of cell j
    return verts.astype(np.float64), faces[:, ::-1].astype(np.int64)  # marching cubes faces inwards


def visual_hull(cameras: Sequence[PinholeCamera], masks: Sequence[np.ndarray],
                options: HullOptions | None = None) -> HullResult:
    """The visual hull of masks seen by calibrated cameras, as a triangle mesh in mm."""
    hf = hull_field(cameras, masks, options)
    t = time.perf_counter()
    verts, faces = field_to_mesh(hf)
    timings = dict(hf.timings, marching_cubes=time.perf_counter() - t)
    timings["total"] += timings["marching_cubes"]
    return HullResult(verts, faces, hf.voxel_mm, hf.bounds, timings, hf.cells)


def hull_field(cameras: Sequence[PinholeCamera], masks: Sequence[np.ndarray],
               options: HullOptions | None = None) -> HullField:
    """The visual hull's signed field (see the module docstring), before meshing."""
    opt = options or HullOptions()
    if len(cameras) != len(masks):
        raise ReconstructionError(f"{len(cameras)} cameras but {len(masks)} masks")
    if len(cameras) < 2:
        raise ReconstructionError("a visual hull needs at least two views")
    t0 = time.perf_counter()
    views = [Silhouette(c, m, opt.dilate_px) for c, m in zip(cameras, masks)]
    return hull_field_from(views, opt, time.perf_counter() - t0)


def hull_bounds(views: Sequence[Silhouette], options: HullOptions | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Pass 1: the specimen's bounding box (mm) from a coarse carving of the whole framed cube."""
    opt = options or HullOptions()
    centre, half_side = _scene_cube(list(views))
    unknown, full, half, _ = _octree(list(views), centre, half_side, opt.coarse_cells, 4, opt.min_framed)
    pts = np.concatenate([unknown] + [c for c, _ in full]) if (len(unknown) or full) else np.empty((0, 3))
    if not len(pts):
        raise ReconstructionError("the masks leave nothing: every cell is outside some view's mask "
                                  "(are the masks empty, or the cameras wrong?)")
    return pts.min(0) - 2 * half, pts.max(0) + 2 * half


def hull_voxel(lo: np.ndarray, hi: np.ndarray, options: HullOptions | None = None) -> tuple[float, int]:
    """The finest cell (mm) and the cells along the side of the cube over the box ``lo``..``hi``."""
    opt = options or HullOptions()
    levels = max(1, int(np.ceil(np.log2(opt.resolution / opt.coarse_cells))))
    n = opt.coarse_cells * 2 ** levels
    return float((hi - lo).max()) / n, n


def hull_field_from(views: Sequence[Silhouette], options: HullOptions | None = None,
                    sdf_seconds: float = 0.0) -> HullField:
    """:func:`hull_field` on silhouettes made already (``sdf_seconds``: what making them took)."""
    opt = options or HullOptions()
    views = list(views)
    if len(views) < 2:
        raise ReconstructionError("a visual hull needs at least two views")
    t_sdf = time.perf_counter()
    t0 = t_sdf - sdf_seconds
    lo, hi = hull_bounds(views, opt)
    # Pass 2: a cube over that box, split down to the requested resolution.
    side = float((hi - lo).max())
    voxel, n = hull_voxel(lo, hi, opt)
    levels = int(round(np.log2(n / opt.coarse_cells)))
    origin = (lo + hi) / 2.0 - side / 2.0
    unknown, full, half, counts = _octree(views, origin + side / 2.0, side / 2.0, opt.coarse_cells, levels,
                                          opt.min_framed)
    t_carve = time.perf_counter()
    # Dense field on the finest grid (+1 voxel outside, -1 inside), exact values on unknown cells.
    field_ = np.full((n + 2, n + 2, n + 2), voxel, np.float32)  # one voxel of margin: closed surfaces

    def index(c):
        return np.floor((c - origin) / voxel).astype(np.int64) + 1

    for centres, h in full:
        k = int(round(h * 2 / voxel))
        base = index(centres - (h - voxel / 2.0))
        if k >= 4:  # few large cells: one block each
            for b in base:
                field_[b[0]:b[0] + k, b[1]:b[1] + k, b[2]:b[2] + k] = -voxel
            continue
        for dx in range(k):
            for dy in range(k):
                for dz in range(k):
                    i = base + np.array([dx, dy, dz])
                    field_[i[:, 0], i[:, 1], i[:, 2]] = -voxel
    if len(unknown):
        worst = np.full(len(unknown), -np.inf, np.float32)
        for view in views:
            d, _, z = view.classify(unknown, 0.0)
            worst = np.fmax(worst, d * z / view.f)  # px -> mm at the cell's depth; NaN: not framed
        i = index(unknown)
        field_[i[:, 0], i[:, 1], i[:, 2]] = np.clip(worst, -voxel, voxel)
    t_field = time.perf_counter()
    return HullField(field_, origin, voxel, np.array([lo, hi]),
                     {"distance_fields": t_sdf - t0, "carve": t_carve - t_sdf, "field": t_field - t_carve,
                      "total": t_field - t0},
                     {"levels": counts, "finest": n, "views": len(views),
                      "distance_field_mb": round(sum(v.nbytes for v in views) / 2**20, 1)})
