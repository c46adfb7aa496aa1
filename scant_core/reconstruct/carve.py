"""Free-space carving: what the views see *through* the visual hull is empty.

A visual hull fills every concavity no silhouette reveals: the wedge under a
wing, the notch where a femur meets the thorax, the V between crossed wings.
But a camera looking into such a concavity sees its floor, and everything
between the camera and that floor is empty space. So, per view:

1. the hull's own depth map is ray cast (Embree through trimesh) for every
   specimen pixel, at a working resolution of about ``work_px`` wide;
2. a plane sweep *behind* the hull surface (offsets 0 .. ``search_mm`` along
   each pixel's ray) scores every offset by the normalised cross-correlation
   of a small window with the same window resampled from the nearest gimbal
   neighbours (the best one's, so occluded neighbours do not veto);
3. the sweep lays each window on the hull's surface moved back, the wrong shape
   for a floor behind a web, so the depth field is refined with windows on its
   own shape (``refine_iterations``) where a pixel's whole window is specimen;
4. where the best offset is clearly better than the hull surface itself and
   the match is confident, and a neighbour's own depth map agrees on the point
   it names (the geometric cross-check), the pixel's ray is free up to that
   depth less a margin.

A hull cell is then carved when at least ``min_votes`` views see through it.
Several views must agree because one view's mismatch (repetitive texture, a
thin leg against the dome) would otherwise cut real matter away. The carved
field is meshed again by marching cubes; the photo-consistency step then
refines the surface as before. This is the free-space half of depth-map fusion
(as in KinectFusion or COLMAP's fusion), restricted to the hull's inside.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Sequence

import cv2
import numpy as np

from ..geometry import PinholeCamera
from .hull import HullField, field_to_mesh


@dataclass
class CarveOptions:
    rounds: int = 1
    search_mm: float | None = None  # how far behind the hull surface to look; None: 8 % of the box's longest side
    step_voxels: float = 1.5  # sweep step, in hull voxels
    work_px: int = 800  # working width of the depth maps
    window: int = 5  # NCC window side, working pixels
    neighbours: int = 4  # nearest views by optical-axis angle
    max_angle_deg: float = 40.0  # farther neighbours do not vote
    # A depth's score: the mean of its best this many neighbours' NCC. 1 since the cross-check (below)
    # stands in for the second view (2 was the mean of the best two, so one occluded neighbour could not veto).
    score_views: int = 1
    # Rounds of refining the depth field with windows on its own shape (0: off). 2 on the demo, seed 0 with
    # spread and with crossed wings: F 0.789 -> 0.804 and 0.795 -> 0.812, volume +8.0 -> +3.6 % and +5.8 -> +2.9 %.
    refine_iterations: int = 2
    refine_steps: int = 3  # offsets each round tries either side, in sweep steps
    min_ncc: float = 0.5  # best score a pixel needs to carve (0.7 before the cross-check)
    min_gain: float = 0.15  # ... above its score at the hull surface
    min_peak: float = 0.05  # ... and above every offset more than peak_steps from its own
    peak_steps: int = 3
    smooth_steps: float = 1.0  # largest difference from the 5 x 5 median of the offsets, in sweep steps
    margin_voxels: float = 3.0  # stop this far in front of the matched surface (2: F 0.919, 3: 0.922 at 72 views)
    min_votes: int = 2  # views that must see through a cell
    # Carved channels narrower than about this many voxels are filled again (a closing of the matter,
    # on carved cells only): scattered votes punch voxel-sized tunnels through thin walls, thousands
    # of handles that cost faces and accuracy once decimation keeps the topology (cleanup.py). 0: off.
    close_voxels: int = 2
    workers: int = 2
    # Geometric cross-check (COLMAP's geometric consistency): a pixel carves only where at least
    # ``cross_support`` neighbours' own depth maps put their matched surface within
    # ``cross_tol_steps`` sweep steps of the same 3D point. Two views that each chose a depth
    # independently and agree on it are evidence a single score is not, so the photometric tests
    # can be looser where it runs (``score_views``, ``min_ncc``).
    # On the demo (seed 0) with best-one scores at 0.5: F 0.804 -> 0.833 (spread wings), 0.812 -> 0.828
    # (crossed), all legs whole; without the cross-check loose tests cut legs (crossed: 5/8 whole at 0.6).
    cross_check: bool = True
    cross_tol_steps: float = 2.0
    cross_support: int = 1
    # Votes a carving pixel casts where its whole window lies on the specimen and on one smooth stretch
    # of the hull (the hull's depths over the window within ``planar_voxels`` RMS of a plane), so that
    # one confirmed view carves there. Elsewhere one vote: a leg in front of the body puts a depth jump
    # in the window, and a window mostly on the body behind it would carve the leg. 2 lifts the demo's
    # F 0.833 -> 0.846 and the 72-view scan's 0.954 -> 0.958, but leaves 4 of 8 legs whole there
    # against 7: not the default.
    inner_votes: int = 1
    # The two demos' F: 0.5 voxel 0.844 / 0.838, 1.0 voxel 0.846 / 0.844, no plane test 0.854 / 0.854 but a leg cut.
    planar_voxels: float = 1.0


@dataclass
class CarveResult:
    field: HullField
    carved: int
    rounds: list[dict] = field(default_factory=list)
    seconds: float = 0.0


@dataclass
class CarveView:
    camera: PinholeCamera
    grey: np.ndarray  # float32 0..1, full resolution
    mask: np.ndarray  # bool, full resolution


class _Work:
    """One view at the working resolution: grey image, mask, scaled intrinsics."""

    def __init__(self, view: CarveView, scale: float):
        c = view.camera
        self.cam = c
        self.scale = scale
        if scale != 1.0:
            self.grey = cv2.resize(view.grey, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
            self.mask = cv2.resize(view.mask.astype(np.uint8), (self.grey.shape[1], self.grey.shape[0]),
                                   interpolation=cv2.INTER_NEAREST) > 0
        else:
            self.grey, self.mask = view.grey, view.mask
        # Pixel-edge coordinates scale exactly; indices are edges - 0.5.
        self.K = np.diag([scale, scale, 1.0]) @ c.K
        self.axis = c.R[2]
        self.center = c.center

    def project(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        pc = pts @ self.cam.R.T + self.cam.t
        z = pc[..., 2]
        u = pc[..., 0] / z * self.K[0, 0] + self.K[0, 2] - 0.5
        v = pc[..., 1] / z * self.K[1, 1] + self.K[1, 2] - 0.5
        return u, v, z

    def rays(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """World directions of pixel-index coordinates, scaled to unit camera depth."""
        x = (u + 0.5 - self.K[0, 2]) / self.K[0, 0]
        y = (v + 0.5 - self.K[1, 2]) / self.K[1, 1]
        d = np.stack([x, y, np.ones_like(x)], -1)
        return d @ self.cam.R  # camera to world: R^T d


def _box_mean(a: np.ndarray, k: int) -> np.ndarray:
    return cv2.boxFilter(a, cv2.CV_32F, (k, k), normalize=True, borderType=cv2.BORDER_REFLECT)


def _ncc_map(ref: np.ndarray, ref_mu: np.ndarray, ref_sd: np.ndarray, warped: np.ndarray, valid: np.ndarray,
             k: int) -> np.ndarray:
    w = np.where(valid, warped, 0.0).astype(np.float32)
    frac = _box_mean(valid.astype(np.float32), k)
    mu = _box_mean(w, k)
    sd = np.sqrt(np.maximum(_box_mean(w * w, k) - mu * mu, 0.0))
    cross = _box_mean(ref * w, k) - ref_mu * mu
    with np.errstate(invalid="ignore", divide="ignore"):
        ncc = cross / (ref_sd * sd)
    ok = (frac > 0.999) & (ref_sd > 4e-3) & (sd > 4e-3)  # a whole window, some texture in both
    return np.where(ok, ncc, -1.0).astype(np.float32)


def _plane_residual(z: np.ndarray, k: int) -> np.ndarray:
    """RMS of ``z`` about its least-squares plane over every k x k window (k odd). Over a symmetric
    window the plane's slopes decouple: b = sum(x z) / sum(x^2), likewise in y."""
    z = z.astype(np.float64)
    off = np.arange(k, dtype=np.float64) - (k - 1) / 2
    kx = np.tile(off, (k, 1))
    sxx = float((kx * kx).sum())
    mean = cv2.boxFilter(z, cv2.CV_64F, (k, k), normalize=True, borderType=cv2.BORDER_REFLECT)
    mean2 = cv2.boxFilter(z * z, cv2.CV_64F, (k, k), normalize=True, borderType=cv2.BORDER_REFLECT)
    # filter2D correlates: with the offsets as kernel, the sum of x z (y z) over each window.
    bx = cv2.filter2D(z, cv2.CV_64F, kx, borderType=cv2.BORDER_REFLECT) / sxx
    by = cv2.filter2D(z, cv2.CV_64F, np.ascontiguousarray(kx.T), borderType=cv2.BORDER_REFLECT) / sxx
    return np.sqrt(np.maximum(mean2 - mean * mean - (bx * bx + by * by) * sxx / (k * k), 0.0))


def _neighbours(i: int, works: list[_Work], opt: CarveOptions) -> list[int]:
    """View i's nearest views by optical-axis angle, up to ``neighbours`` within ``max_angle_deg``."""
    ang = np.degrees(np.arccos(np.clip([works[j].axis @ works[i].axis for j in range(len(works))], -1, 1)))
    ang[i] = np.inf
    return [int(j) for j in np.argsort(ang)[:opt.neighbours] if ang[j] <= opt.max_angle_deg]


def _depth_behind_hull(i: int, works: list[_Work], mesh, deltas: np.ndarray, opt: CarveOptions) -> dict | None:
    """Per specimen pixel of view i: hull depth, best offset behind it, its score and the hull's score."""
    w = works[i]
    vv, uu = np.nonzero(w.mask)
    if not len(uu):
        return None
    d = w.rays(uu.astype(np.float64), vv.astype(np.float64))
    dn = d / np.linalg.norm(d, axis=1, keepdims=True)
    origins = np.repeat(w.center[None], len(uu), 0)
    loc, ray_idx, _ = mesh.ray.intersects_location(origins, dn, multiple_hits=False)
    if not len(ray_idx):
        return None
    zc = (loc - w.center) @ w.axis  # camera depth of the first hit
    h, wd = w.grey.shape
    y0, y1 = int(vv[ray_idx].min()), int(vv[ray_idx].max()) + 1
    x0, x1 = int(uu[ray_idx].min()), int(uu[ray_idx].max()) + 1
    hull_z = np.full((y1 - y0, x1 - x0), np.nan)
    hull_z[vv[ray_idx] - y0, uu[ray_idx] - x0] = zc
    hit = ~np.isnan(hull_z)
    # Fill the box (window neighbours off the specimen take the nearest hit's depth), so windows
    # straddling the outline still warp coherently.
    if (~hit).any():
        _, lab = cv2.distanceTransformWithLabels((~hit).astype(np.uint8), cv2.DIST_L2, 5,
                                                 labelType=cv2.DIST_LABEL_PIXEL)
        src = np.zeros(lab.max() + 1, np.float64)
        src[lab[hit]] = hull_z[hit]
        hull_z = src[lab]
    gy, gx = np.mgrid[y0:y1, x0:x1].astype(np.float64)
    rays = w.rays(gx, gy)
    ref = w.grey[y0:y1, x0:x1].astype(np.float32)
    k = opt.window
    ref_mu = _box_mean(ref, k)
    ref_sd = np.sqrt(np.maximum(_box_mean(ref * ref, k) - ref_mu * ref_mu, 0.0))
    nbrs = _neighbours(i, works, opt)
    if not nbrs:
        return None
    def score_at(depth: np.ndarray) -> np.ndarray:
        """The score of every pixel's window with its pixels at ``depth`` (camera z per pixel)."""
        pts = w.center + rays * depth[..., None]
        scores = []
        for j in nbrs:
            u, v, z = works[j].project(pts)
            hj, wj = works[j].grey.shape
            valid = (z > 0) & (u >= 0) & (v >= 0) & (u <= wj - 1) & (v <= hj - 1)
            warped = cv2.remap(works[j].grey, u.astype(np.float32), v.astype(np.float32), cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REPLICATE)
            scores.append(_ncc_map(ref, ref_mu, ref_sd, warped, valid, k))
        s = np.sort(np.stack(scores), axis=0)
        return s[-opt.score_views:].mean(0)

    voxel = float(deltas[1] - deltas[0]) / opt.step_voxels if len(deltas) > 1 else 1.0
    inner = cv2.erode((w.mask[y0:y1, x0:x1] & hit).astype(np.uint8), np.ones((k, k), np.uint8)) > 0
    flat = (inner & (_plane_residual(hull_z, k) <= opt.planar_voxels * voxel) if opt.inner_votes != 1
            else np.zeros_like(inner))
    curve = np.empty((len(deltas),) + hull_z.shape, np.float32)
    for n, delta in enumerate(deltas):
        curve[n] = score_at(hull_z + delta)
    j_best = np.argmax(curve, axis=0)
    best = np.take_along_axis(curve, j_best[None], 0)[0]
    # How far the peak stands above every offset more than ``peak_steps`` away from it: a broad
    # plateau (smooth texture, small baseline) names no depth and must not carve.
    far = np.abs(np.arange(len(deltas))[:, None, None] - j_best[None]) > opt.peak_steps
    rival = np.where(far, curve, -1.0).max(0)
    delta = deltas[j_best].astype(np.float32)
    # A real concavity's floor is a smooth depth field; scattered matches (blur, weak texture) are not.
    step = float(deltas[1] - deltas[0]) if len(deltas) > 1 else 1.0
    smooth = np.abs(delta - cv2.medianBlur(delta, 5)) <= opt.smooth_steps * step
    if opt.refine_iterations and len(deltas) > 1:
        # The sweep lays every window on the hull's surface moved back along the rays: where carving
        # matters (a web under a wing) that is the wrong shape for the floor behind it. Refine the
        # depth field with windows on its own current shape: each pixel tries small offsets of the
        # (median-smoothed) field, and takes the best; a pixel that ends confident replaces the sweep's.
        offsets = np.arange(-opt.refine_steps, opt.refine_steps + 1) * step
        field_d = cv2.medianBlur(delta, 5)
        for _ in range(opt.refine_iterations):
            trial = np.stack([score_at(hull_z + np.clip(field_d + e, 0.0, deltas[-1])) for e in offsets])
            field_d = np.clip(field_d + offsets[np.argmax(trial, 0)], 0.0, deltas[-1]).astype(np.float32)
            field_d = cv2.medianBlur(field_d, 5)
        refined = score_at(hull_z + field_d)
        calm = np.abs(field_d - cv2.medianBlur(field_d, 5)) <= opt.smooth_steps * step
        # Only where the whole window lies on the specimen (``inner``): a leg a few pixels wide has its
        # window mostly on what lies behind it, and a field drawn there carves the leg away.
        better = (inner & (refined >= opt.min_ncc) & calm
                  & (refined > np.where(smooth & (best - rival >= opt.min_peak), best, -1)))
        delta = np.where(better, field_d, delta).astype(np.float32)
        best = np.where(better, refined, best)
        rival = np.where(better, refined - opt.min_peak, rival)  # a refined pixel passes the peak test
        smooth = smooth | better
    return {"box": (y0, y1, x0, x1), "hull_z": hull_z, "delta": delta, "score": best,
            "at_hull": curve[0], "peak": best - rival, "smooth": smooth, "specimen": w.mask[y0:y1, x0:x1] & hit,
            "nbrs": nbrs, "flat": flat}


def _enclosed_pockets(occupied: np.ndarray) -> np.ndarray:
    """Empty cells not connected to the grid's border through empty cells (6-connected)."""
    from scipy import ndimage

    filled = ndimage.binary_fill_holes(occupied)
    return filled & ~occupied


def _narrow_channels(occupied: np.ndarray, carved: np.ndarray, voxels: int) -> np.ndarray:
    """The ``carved`` cells (k, 3) that a closing of the matter by ``voxels`` fills again: channels
    about 2 x ``voxels`` wide or narrower."""
    from scipy import ndimage

    if not len(carved):
        return carved
    lo = np.maximum(carved.min(0) - 2 * voxels - 1, 0)
    hi = np.minimum(carved.max(0) + 2 * voxels + 2, occupied.shape)
    sub = occupied[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
    closed = ndimage.binary_closing(sub, ndimage.generate_binary_structure(3, 1), iterations=voxels,
                                    border_value=0)
    c = carved - lo
    refill = closed[c[:, 0], c[:, 1], c[:, 2]] & ~sub[c[:, 0], c[:, 1], c[:, 2]]
    return carved[refill]


@dataclass
class _DepthMap:
    """One view's result at the working resolution, on its specimen's box: the hull's depth, the
    matched offset behind it (float16: offsets are a few mm), the pixels whose match passes the
    photometric tests (``matched``), those that would carve (``ok``) and those whose window lies on one
    smooth stretch of the specimen's hull (``flat``: ``inner_votes`` votes)."""

    box: tuple[int, int, int, int]
    hull_z: np.ndarray
    delta: np.ndarray
    matched: np.ndarray
    ok: np.ndarray
    nbrs: list[int]
    flat: np.ndarray

    def surface_at(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """The matched surface's camera depth at pixel indices (u, v); NaN off the box or unmatched."""
        y0, y1, x0, x1 = self.box
        ui, vi = np.rint(u).astype(np.int64), np.rint(v).astype(np.int64)
        inb = (ui >= x0) & (ui < x1) & (vi >= y0) & (vi < y1)
        out = np.full(len(u), np.nan, np.float32)
        r, c = vi[inb] - y0, ui[inb] - x0
        out[inb] = np.where(self.matched[r, c], self.hull_z[r, c] + self.delta[r, c].astype(np.float32), np.nan)
        return out


def _cross_support(i: int, works: list[_Work], maps: dict[int, _DepthMap], tol: float) -> np.ndarray:
    """Per pixel of view i's box: how many neighbours' matched surfaces lie within ``tol`` (mm of
    camera depth) of the point view i's own match names. Only its ``ok`` pixels are counted."""
    dm, w = maps[i], works[i]
    y0, _, x0, _ = dm.box
    support = np.zeros(dm.ok.shape, np.int16)
    rr, cc = np.nonzero(dm.ok)
    if not len(rr):
        return support
    rays = w.rays((cc + x0).astype(np.float64), (rr + y0).astype(np.float64))
    pts = w.center + rays * (dm.hull_z[rr, cc] + dm.delta[rr, cc].astype(np.float32))[:, None]
    count = np.zeros(len(rr), np.int16)
    for j in dm.nbrs:
        if j in maps:
            u, v, z = works[j].project(pts)
            with np.errstate(invalid="ignore"):
                count += np.abs(maps[j].surface_at(u, v) - z) <= tol
    support[rr, cc] = count
    return support


def _vote(w: _Work, dm: _DepthMap, ok: np.ndarray, centres: np.ndarray, votes: np.ndarray, voxel: float,
          margin: float, flat_votes: int) -> None:
    """Votes for every hull cell centre view ``w`` sees in front of an ``ok`` pixel's matched surface
    (less the margin): one, or ``flat_votes`` where the pixel is ``flat``. A cell projects to one
    pixel, so each view adds to a cell once."""
    y0, y1, x0, x1 = dm.box
    u, v, z = w.project(centres)
    ui, vi = np.rint(u).astype(np.int64), np.rint(v).astype(np.int64)
    inb = (ui >= x0) & (ui < x1) & (vi >= y0) & (vi < y1)
    idx = np.flatnonzero(inb)
    r, c = vi[idx] - y0, ui[idx] - x0
    sel = ok[r, c]
    idx, r, c = idx[sel], r[sel], c[sel]
    zh = dm.hull_z[r, c]
    free = (z[idx] > zh - voxel) & (z[idx] < zh + dm.delta[r, c].astype(np.float32) - margin)
    idx, r, c = idx[free], r[free], c[free]
    votes[idx] += np.where(dm.flat[r, c], flat_votes, 1).astype(votes.dtype)


def carve_free_space(hf: HullField, views: Sequence[CarveView], options: CarveOptions | None = None) -> CarveResult:
    """Carve hull cells that at least ``min_votes`` views see through (module docstring)."""
    import trimesh

    opt = options or CarveOptions()
    t0 = time.perf_counter()
    values = hf.values.copy()
    voxel = hf.voxel_mm
    side = float((hf.bounds[1] - hf.bounds[0]).max())
    search = opt.search_mm if opt.search_mm is not None else 0.08 * side
    deltas = np.arange(0.0, search + 1e-9, opt.step_voxels * voxel)
    width = max(v.camera.width for v in views)
    scale = min(1.0, opt.work_px / width)
    works = [_Work(v, scale) for v in views]
    margin = opt.margin_voxels * voxel
    rounds, total = [], 0
    for rnd in range(opt.rounds):
        verts, faces = field_to_mesh(HullField(values, hf.origin, voxel, hf.bounds, {}, {}))
        mesh = trimesh.Trimesh(verts, faces, process=False)
        inside = np.argwhere(values < 0)
        centres = hf.centres(inside)
        votes = np.zeros(len(inside), np.int16)
        confident_px = 0
        t = time.perf_counter()
        pool = ThreadPoolExecutor(max(1, opt.workers))  # OpenCV and NumPy release the GIL here
        # Without the cross-check, depth maps are consumed as they come (each is tens of MB at 2 MP).
        pending = [pool.submit(_depth_behind_hull, i, works, mesh, deltas, opt) for i in range(len(works))]
        kept: dict[int, _DepthMap] = {}  # with it, every view's map until all are in
        for i, w in enumerate(works):
            dm = pending[i].result()
            pending[i] = None
            if dm is None:
                continue
            matched = (dm["specimen"] & (dm["score"] >= opt.min_ncc) & (dm["peak"] >= opt.min_peak)
                       & dm["smooth"])
            ok = matched & (dm["score"] - dm["at_hull"] >= opt.min_gain) & (dm["delta"] > margin + voxel)
            depth_map = _DepthMap(dm["box"], dm["hull_z"].astype(np.float32), dm["delta"].astype(np.float16),
                                  matched, ok, dm["nbrs"], dm["flat"])
            del dm
            if opt.cross_check:
                kept[i] = depth_map
                continue
            confident_px += int(ok.sum())
            _vote(w, depth_map, ok, centres, votes, voxel, margin, opt.inner_votes)
        if opt.cross_check:
            tol = opt.cross_tol_steps * opt.step_voxels * voxel
            for i, depth_map in kept.items():
                ok = depth_map.ok & (_cross_support(i, works, kept, tol) >= opt.cross_support)
                confident_px += int(ok.sum())
                _vote(works[i], depth_map, ok, centres, votes, voxel, margin, opt.inner_votes)
            kept.clear()
        pool.shutdown()
        t_depth = time.perf_counter() - t
        carve = votes >= opt.min_votes
        g = inside[carve]
        values[g[:, 0], g[:, 1], g[:, 2]] = voxel
        back = _narrow_channels(values < 0, g, opt.close_voxels) if opt.close_voxels > 0 else g[:0]
        values[back[:, 0], back[:, 1], back[:, 2]] = -voxel
        narrow = len(back)
        # Free space is reached from outside: a carved pocket enclosed by matter is a mismatch.
        enclosed = _enclosed_pockets(values < 0)
        refilled = int(enclosed[g[:, 0], g[:, 1], g[:, 2]].sum())  # of this round's cells
        values[enclosed] = -voxel
        net = int(carve.sum()) - refilled - narrow
        total += net
        rounds.append({"round": rnd + 1, "inside_cells": len(inside), "carved_cells": net,
                       "refilled_pocket_cells": refilled,
                       "refilled_narrow_cells": narrow, "carved_mm3": float(net * voxel ** 3),
                       "confident_px": confident_px, "sweep_and_votes_s": round(t_depth, 2)})
        if net <= 0:
            break
    out = HullField(values, hf.origin, voxel, hf.bounds, dict(hf.timings), dict(hf.cells))
    return CarveResult(out, total, rounds, time.perf_counter() - t0)


__all__ = ["CarveOptions", "CarveResult", "CarveView", "carve_free_space"]
