"""Photo-consistency carving of the field's surface voxels: what the views agree is not matter.

Free-space carving (carve.py) opens what a view sees *through* the hull from a confident
depth-map match; with 24 views many concavities get no such vote and stay filled: the wedge
between a wing and the abdomen, the fat a few silhouettes leave on a smooth body. On such a
false surface the views disagree: each sees a different point of the floor behind it. So, as in
space carving (Kutulakos and Seitz), surface voxels are tested and peeled, a layer a round:

1. visibility from the current volume: every view's depth buffer is splatted from the shell of
   the occupied cells (a voxel is about a working pixel); a surface voxel is seen by a view that
   faces it (normal from the smoothed occupancy) and whose buffer it is not behind;
2. a small patch on the voxel's tangent plane is projected into the best-facing views (sharp
   EDOFs, so patches have texture) and scored by the mean NCC of the others with the best one,
   at the voxel and at depths up to ``search_voxels`` behind it along the inward normal;
3. the voxel is removed when a deeper depth scores clearly better (``min_gain``) and well
   (``min_ncc``) and the voxel's own score is poor (``max_ncc_here``): the views agree that the
   surface lies deeper. Patches without texture above the images' noise never vote.

Thin parts are safe: a voxel is only removed where the matter behind it along the normal is at
least ``min_depth_voxels`` thick (a tarsus is 2-3 voxels), so legs and antennae stay connected.
Given the visual hull (``hull``), space free-space carving opened inside it counts as depth too
(``peel_skins``): free-space carving often hollows the wedge under a wing but leaves a skin of a few
voxels over the hollow (its mouth refilled as a narrow channel), which the thickness rule alone
would never let go. A leg has the outside of the hull behind it, never carved space, so it stays.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from .carve import CarveResult, _narrow_channels
from .hull import HullField, sample_bilinear


@dataclass
class PhotoCarveOptions:
    rounds: int = 0  # layers peeled at most; 0: off
    work_px: int = 512  # width of the visibility buffers (a voxel about a pixel there at the demo's size)
    views_per_voxel: int = 4  # reference + up to 3 others
    min_cos: float = 0.3  # views more oblique than this do not vote
    patch: int = 5  # patch side, samples
    patch_voxels: float = 0.6  # sample spacing, voxels
    search_voxels: int = 20  # deepest offset tried behind the voxel, in steps of a voxel
    margin_voxels: int = 2  # cells freed along the normal stop this far short of the agreed depth
    min_ncc: float = 0.6  # the deeper depth's score must reach this ...
    min_gain: float = 0.25  # ... stand this far above the voxel's own ...
    max_ncc_here: float = 0.5  # ... and the voxel's own must be below this
    min_peak: float = 0.15  # ... and above every depth more than peak_steps from it
    peak_steps: int = 2
    noise_sigmas: float = 4.0  # a reference patch needs a grey standard deviation of this many noise sigmas
    min_depth_voxels: int = 4  # matter behind the voxel along the normal, voxels, for it to be removable
    peel_skins: bool = True  # with the hull given: carved space inside it counts as matter for that depth
    consensus: float = 0.3  # share of the tested surface voxels within 2 cells that must want to go too; 0: off
    close_voxels: int = 2  # freed channels narrower than about twice this are refilled (carve.py); 0: off
    chunk: int = 8192


def _noise_sigma(grey: np.ndarray, mask: np.ndarray) -> float:
    """Robust image noise: the MAD of grey minus its 3 x 3 median on the background away from the
    specimen (the smooth dome: what is left there is noise, not texture)."""
    g = grey.astype(np.float32)
    far = cv2.dilate(mask.astype(np.uint8), np.ones((15, 15), np.uint8)) == 0
    r = np.abs(g - cv2.medianBlur(g, 3))[far]
    return float(1.4826 * np.median(r)) if r.size else 0.0


def _project(cam, pts: np.ndarray, scale: float = 1.0):
    pc = pts @ cam.R.T + cam.t
    z = pc[..., 2]
    u = (pc[..., 0] / z * cam.K[0, 0] + cam.K[0, 2]) * scale - 0.5
    v = (pc[..., 1] / z * cam.K[1, 1] + cam.K[1, 2]) * scale - 0.5
    return u, v, z


def _visibility(views, surf_pts, normals, shell_pts, voxel, opt) -> np.ndarray:
    """cos(view angle) per surface voxel and view, 0 where the view does not see it."""
    cos = np.zeros((len(surf_pts), len(views)), np.float32)
    for j, view in enumerate(views):
        cam = view.camera
        scale = min(1.0, opt.work_px / cam.width)
        w, h = int(round(cam.width * scale)), int(round(cam.height * scale))
        u, v, z = _project(cam, shell_pts, scale)
        ui, vi = np.rint(u).astype(np.int64), np.rint(v).astype(np.int64)
        ok = (ui >= 0) & (vi >= 0) & (ui < w) & (vi < h) & (z > 0)
        zbuf = np.full(w * h, np.inf)
        np.minimum.at(zbuf, vi[ok] * w + ui[ok], z[ok])
        d = cam.center[None] - surf_pts
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        c = np.einsum("ij,ij->i", d, normals)
        u, v, z = _project(cam, surf_pts, scale)
        ui, vi = np.rint(u).astype(np.int64), np.rint(v).astype(np.int64)
        inside = (ui >= 0) & (vi >= 0) & (ui < w) & (vi < h) & (c > opt.min_cos)
        seen = np.zeros(len(surf_pts), bool)
        idx = np.flatnonzero(inside)
        # A voxel's centre lies up to half a voxel behind the front of its neighbours' splats.
        seen[idx] = z[idx] <= zbuf[vi[idx] * w + ui[idx]] + 1.5 * voxel
        cos[seen, j] = c[seen]
    return cos


def _tangents(n: np.ndarray):
    a = np.where(np.abs(n[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    t1 = np.cross(n, a)
    t1 /= np.maximum(np.linalg.norm(t1, axis=1, keepdims=True), 1e-12)
    return t1, np.cross(n, t1)


def _scores(views, pts, normals, order, chosen_cos, depths, spacing, opt, min_sd) -> tuple[np.ndarray, np.ndarray]:
    """Mean NCC of the other views with the reference per voxel and depth (n, depths); NaN where no
    view pair had texture; and whether the reference patch at the voxel has texture."""
    half = (opt.patch - 1) / 2.0
    g = np.arange(opt.patch) - half
    ga, gb = [x.ravel() for x in np.meshgrid(g, g, indexing="ij")]
    t1, t2 = _tangents(normals)
    offs = (ga[None, :, None] * t1[:, None] + gb[None, :, None] * t2[:, None]) * spacing  # (n, P, 3)
    centre = pts[:, None, :] - depths[None, :, None] * normals[:, None, :]  # (n, D, 3)
    sample_pts = centre[:, :, None, :] + offs[:, None, :, :]  # (n, D, P, 3)
    k_views = order.shape[1]
    samples = np.full((len(pts), k_views, len(depths), len(ga)), np.nan, np.float32)
    for k in range(k_views):
        vk = order[:, k]
        valid = chosen_cos[:, k] > 0
        for j in np.unique(vk[valid]):
            sel = np.flatnonzero(valid & (vk == j))
            u, v, _ = _project(views[j].camera, sample_pts[sel])
            samples[sel, k] = sample_bilinear(views[j].grey, u.ravel(), v.ravel()).reshape(u.shape)
    with warnings.catch_warnings():  # views a voxel has fewer of than views_per_voxel are all-NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        a = samples[:, :1] - np.nanmean(samples[:, :1], -1, keepdims=True)
        b = samples[:, 1:] - np.nanmean(samples[:, 1:], -1, keepdims=True)
    sa, sb = (a * a).sum(-1), (b * b).sum(-1)
    ref_sd = np.sqrt(sa[:, 0, 0] / len(ga))
    textured = (sa > (min_sd ** 2) * len(ga)) & (sb > (min_sd ** 2) * len(ga))
    with np.errstate(invalid="ignore", divide="ignore"):
        ncc = np.where(textured, (a * b).sum(-1) / np.sqrt(sa * sb), np.nan)  # (n, K-1, D)
    with np.errstate(invalid="ignore"):
        n_ok = np.sum(~np.isnan(ncc), axis=1)
        score = np.where(n_ok > 0, np.nansum(ncc, axis=1) / np.maximum(n_ok, 1), np.nan)
    return score, ref_sd > min_sd


def photo_carve(hf: HullField, views: Sequence, options: PhotoCarveOptions | None = None,
                hull_inside: np.ndarray | None = None) -> CarveResult:
    """Peel surface voxels the views disagree on where a deeper surface agrees (module docstring).

    ``views``: objects with ``camera``, ``grey`` (float 0..1, the camera's resolution) and ``mask``
    (carve.CarveView). ``hull_inside``: the visual hull's cells (``values < 0`` before free-space
    carving, the field's shape), for ``peel_skins``."""
    from scipy import ndimage

    opt = options or PhotoCarveOptions()
    t0 = time.perf_counter()
    values = hf.values.copy()
    voxel = hf.voxel_mm
    rounds, total = [], 0
    if not opt.rounds:
        return CarveResult(hf, 0, rounds, 0.0)
    noise = np.median([_noise_sigma(v.grey, v.mask) for v in views])
    min_sd = max(opt.noise_sigmas * noise, 1e-3)
    depths = np.arange(0, opt.search_voxels + 1, dtype=np.float64) * voxel
    spacing = opt.patch_voxels * voxel
    six = ndimage.generate_binary_structure(3, 1)
    for rnd in range(opt.rounds):
        t = time.perf_counter()
        occ = values < 0
        nz = np.argwhere(occ)
        lo = np.maximum(nz.min(0) - 3, 0)
        hi = np.minimum(nz.max(0) + 4, occ.shape)
        sub = occ[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
        eroded = ndimage.binary_erosion(sub, six, border_value=0)
        surf = np.argwhere(sub & ~eroded)
        shell = np.argwhere(sub & ~ndimage.binary_erosion(sub, six, iterations=3, border_value=0))
        smooth = ndimage.gaussian_filter(sub.astype(np.float32), 1.0)
        grad = np.stack(np.gradient(smooth), -1)[surf[:, 0], surf[:, 1], surf[:, 2]]
        normals = -grad / np.maximum(np.linalg.norm(grad, axis=1, keepdims=True), 1e-9)
        surf_pts = hf.centres(surf + lo)
        # Matter behind the voxel along the inward normal: thin parts are never peeled. With the
        # hull, space carved out of it counts too: a skin over a carved hollow may go.
        depth_ok = sub
        if opt.peel_skins and hull_inside is not None:
            depth_ok = sub | hull_inside[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
        thick = np.ones(len(surf), bool)
        for k in range(1, opt.min_depth_voxels + 1):
            q = np.rint(surf - normals * k).astype(np.int64)
            q = np.clip(q, 0, np.array(sub.shape) - 1)
            thick &= depth_ok[q[:, 0], q[:, 1], q[:, 2]]
        cand = np.flatnonzero(thick)
        cos = _visibility(views, surf_pts[cand], normals[cand], hf.centres(shell + lo), voxel, opt)
        order = np.argsort(-cos, axis=1)[:, :opt.views_per_voxel]
        chosen = np.take_along_axis(cos, order, 1)
        usable = chosen[:, 1] > 0
        cand, order, chosen = cand[usable], order[usable], chosen[usable]
        # First the voxel's own score; only the poorly agreeing ones search behind them.
        here = np.full(len(cand), np.nan)
        textured = np.zeros(len(cand), bool)
        for s in range(0, len(cand), opt.chunk):
            sl = slice(s, s + opt.chunk)
            idx = cand[sl]
            sc, tx = _scores(views, surf_pts[idx], normals[idx], order[sl], chosen[sl], depths[:1], spacing, opt, min_sd)
            here[sl], textured[sl] = sc[:, 0], tx
        here = np.where(np.isnan(here), 0.0, here)  # no textured pair at the voxel: it gets no credit
        poor = np.flatnonzero(textured & (here < opt.max_ncc_here))
        best_k = np.zeros(len(poor), np.int64)
        for s in range(0, len(poor), opt.chunk):
            sl = slice(s, s + opt.chunk)
            p = poor[sl]
            idx = cand[p]
            sc, _ = _scores(views, surf_pts[idx], normals[idx], order[p], chosen[p], depths[1:], spacing, opt, min_sd)
            sc = np.where(np.isnan(sc), -2.0, sc)
            k = np.argmax(sc, axis=1)
            best = sc[np.arange(len(k)), k]
            # A single sharp peak: every depth more than peak_steps away scores clearly lower
            # (repetitive texture and weak baselines give plateaus and rival peaks).
            far = np.abs(np.arange(sc.shape[1])[None] - k[:, None]) > opt.peak_steps
            rival = np.where(far, sc, -2.0).max(1)
            ok = (best >= opt.min_ncc) & (best - here[p] >= opt.min_gain) & (best - rival >= opt.min_peak)
            best_k[sl] = np.where(ok, k + 1, 0)
        # Consensus: a voxel goes only where most tested surface voxels round it (5 x 5 x 5) agree;
        # lone decisions pit the surface (one run without: 1.2 M faces instead of 0.6 M, F -0.24).
        go = best_k > 0
        if opt.consensus > 0 and len(poor):
            tested = np.zeros(sub.shape, np.float32)
            wants = np.zeros(sub.shape, np.float32)
            t_idx = surf[cand[textured]]
            tested[t_idx[:, 0], t_idx[:, 1], t_idx[:, 2]] = 1.0
            w_idx = surf[cand[poor[go]]]
            wants[w_idx[:, 0], w_idx[:, 1], w_idx[:, 2]] = 1.0
            share = ndimage.uniform_filter(wants, 5) / np.maximum(ndimage.uniform_filter(tested, 5), 1e-6)
            go[go] = share[w_idx[:, 0], w_idx[:, 1], w_idx[:, 2]] >= opt.consensus
        sel_surf = surf[cand[poor[go]]]
        sel_n = normals[cand[poor[go]]]
        reach = np.maximum(best_k[go] - opt.margin_voxels, 0)
        cells = [sel_surf]
        for k in range(1, int(reach.max()) + 1 if len(reach) else 1):
            m = reach >= k
            cells.append(np.rint(sel_surf[m] - sel_n[m] * k).astype(np.int64))
        g = np.unique(np.concatenate(cells), axis=0)
        g = np.clip(g, 0, np.array(sub.shape) - 1)
        g = g[sub[g[:, 0], g[:, 1], g[:, 2]]] + lo
        values[g[:, 0], g[:, 1], g[:, 2]] = voxel
        if opt.close_voxels > 0 and len(g):  # narrow channels are refilled, as after free-space carving
            back = _narrow_channels(values < 0, g, opt.close_voxels)
            values[back[:, 0], back[:, 1], back[:, 2]] = -voxel
            keep = np.ones(len(g), bool)
            if len(back):
                gone = np.zeros(values.shape, bool)
                gone[back[:, 0], back[:, 1], back[:, 2]] = True
                keep = ~gone[g[:, 0], g[:, 1], g[:, 2]]
            g = g[keep]
        total += len(g)
        rounds.append({"round": rnd + 1, "surface_cells": len(surf), "thick_enough": int(thick.sum()),
                       "seen_twice": int(usable.sum()), "poor": len(poor), "agreed_deeper": int(go.sum()),
                       "carved_cells": len(g),
                       "carved_mm3": float(len(g) * voxel ** 3), "seconds": round(time.perf_counter() - t, 2)})
        if not len(g):
            break
    out = HullField(values, hf.origin, voxel, hf.bounds, dict(hf.timings), dict(hf.cells))
    return CarveResult(out, total, rounds, time.perf_counter() - t0)


__all__ = ["PhotoCarveOptions", "photo_carve"]
