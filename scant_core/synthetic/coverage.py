"""The synthetic camera's ground truth: how much of each pixel the specimen covers.

:class:`CoverageRays` holds :class:`~scant_core.synthetic.camera.SyntheticCamera`'s ray-counting
methods (its base class): the any-ray silhouette and the coverage >= 1/2 mask a scan writes as
``ground_truth/silhouettes`` and ``ground_truth/masks``, and the coverage estimate behind them. They
cast rays through the camera's ``_cast`` and project with its ``_footprint``; apart from the rendering
so that each module stays one task.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from ..geometry import PinholeCamera

if TYPE_CHECKING:
    from .camera import Trace

@dataclass
class GroundTruth:
    """Both truths of one view (:meth:`SyntheticCamera.ground_truth`)."""

    silhouette: np.ndarray  # (H, W) bool, every pixel any of 2 x 2 rays (or any other ray cast) hits
    mask: np.ndarray  # (H, W) bool, coverage >= the level asked for (1/2: what a perfect mask is)
    # (H, W) float32, the share of each pixel the specimen covers, estimated where it may reach 1/2 (on
    # the render's outline band, 1-3 of its 2 x 2 rays hit); elsewhere 0 or 1 (what centre rays miss is
    # under half a pixel: thin strips between them are in the silhouette, not here).
    coverage: np.ndarray
    depth: np.ndarray  # (H, W) float32, nearest camera z among the rays that hit; NaN off the silhouette
    label: np.ndarray  # (H, W) int16, label of that nearest surface; -1 off the silhouette


class CoverageRays:
    """Ground-truth coverage from rays (mixed into SyntheticCamera, which provides ``specimen``,
    ``_cast`` and ``_footprint``)."""

    def coverage(self, cam: PinholeCamera, samples: int = 2,
                 level: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ground-truth silhouette: pixels any part of which the specimen covers, or (``level``) at
        least that share of.

        By default ``samples`` x ``samples`` rays per pixel, and the mask holds every pixel any of them
        hits, so legs thinner than a pixel are still in it: a superset, as the visual hull and the
        scan's ``ground_truth/silhouettes`` want (a scan writes both from :meth:`ground_truth`). With ``level`` the mask is coverage >= ``level`` estimated
        with up to 8 x 8 rays on the outline (:meth:`coverage_fraction`): at 1/2 a pixel more
        specimen than dome, the masking benchmarks' truth. Returns the mask, the nearest depth among
        the rays that hit (NaN off the mask) and the label of the nearest surface (-1 off it).
        """
        if level is not None:
            frac, near_depth, near_label = self.coverage_fraction(cam)
            mask = frac >= level
            return mask, np.where(mask, near_depth, np.nan), np.where(mask, near_label, -1).astype(np.int16)
        mask = np.zeros((cam.height, cam.width), bool)
        depth = np.full((cam.height, cam.width), np.nan, np.float32)
        label = np.full((cam.height, cam.width), -1, np.int16)
        box = self._footprint(cam)
        if box is None:
            return mask, depth, label
        r0, r1, c0, c1 = box
        rows, cols = np.mgrid[r0:r1, c0:c1]
        best = np.full(rows.shape, np.inf, np.float32)
        best_label = np.full(rows.shape, -1, np.int16)
        for i in range(samples):
            for j in range(samples):
                off_r, off_c = (i + 0.5) / samples - 0.5, (j + 0.5) / samples - 0.5
                dirs, hit = self._cast(cam, rows + off_r, cols + off_c)
                ok = hit["primID"] >= 0
                zc = np.full(ok.shape, np.inf, np.float32)
                # Camera depth = ray length times the ray's forward component.
                zc[ok] = hit["tfar"][ok] * (dirs[ok] @ cam.R[2].astype(np.float32))
                lab = np.full(ok.shape, -1, np.int16)
                lab[ok] = self.specimen.labels[hit["primID"][ok]]
                zc, lab = zc.reshape(rows.shape), lab.reshape(rows.shape)
                closer = zc < best
                best[closer] = zc[closer]
                best_label[closer] = lab[closer]
        found = np.isfinite(best)
        mask[r0:r1, c0:c1] = found
        depth[r0:r1, c0:c1] = np.where(found, best, np.nan)
        label[r0:r1, c0:c1] = best_label
        return mask, depth, label

    def coverage_fraction(self, cam: PinholeCamera, fine: int = 8) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Share of each pixel the specimen covers; nearest depth and label among the rays that hit.

        Rays go where the answer is uncertain, so the cost stays near the old 2 x 2 everywhere:
        one ray per pixel centre over the specimen's box; a 4 x 4 grid on the outline band (pixels
        within two of a centre hit, not ringed by hits, as in :meth:`trace`); the rest of a
        ``fine`` x ``fine`` grid (4 x 4 is every other row and column of it) where the 4 x 4 count
        is not clearly above or below half. A straight strip that slips between pixel centres covers
        under half of every pixel it crosses, so what the centre rays miss stays under 1/2.
        """
        H, W = cam.height, cam.width
        frac = np.zeros((H, W), np.float32)
        depth = np.full((H, W), np.nan, np.float32)
        label = np.full((H, W), -1, np.int16)
        box = self._footprint(cam)
        if box is None:
            return frac, depth, label
        r0, r1, c0, c1 = box
        shape = (r1 - r0, c1 - c0)
        ok, zc, lab = self._first_hits(cam, *self._cast(cam, None, None, box))
        cover, best, best_label = self._refine_coverage(cam, box, ok.reshape(shape), zc.reshape(shape),
                                                        lab.reshape(shape), fine)
        frac[r0:r1, c0:c1] = cover
        found = np.isfinite(best)
        depth[r0:r1, c0:c1] = np.where(found, best, np.nan)
        label[r0:r1, c0:c1] = best_label
        return frac, depth, label

    def _first_hits(self, cam: PinholeCamera, dirs: np.ndarray, hit: dict):
        """Hit flags, camera depth (inf on a miss) and label (-1) of rays cast by :meth:`_cast`."""
        ok = hit["primID"] >= 0
        zc = np.full(ok.shape, np.inf, np.float32)
        zc[ok] = hit["tfar"][ok] * (dirs[ok] @ cam.R[2].astype(np.float32))  # ray length x forward part
        lab = np.full(ok.shape, -1, np.int16)
        lab[ok] = self.specimen.labels[hit["primID"][ok]]
        return ok, zc, lab

    def _refine_coverage(self, cam: PinholeCamera, box, sub: np.ndarray, best: np.ndarray,
                         best_label: np.ndarray, fine: int, quarters: np.ndarray | None = None):
        """:meth:`coverage_fraction`'s outline rays, given the box's pixel-centre hits ``sub`` and their
        depth and label (inf / -1 on a miss): coverage, nearest depth and label over the box.

        ``quarters``: the box's 2 x 2 hit counts on the band (the render's), where they are known; a
        band pixel all four hit or all four missed keeps that (1 or 0) and casts no more rays: a
        straight edge or strip that misses all four of them covers under half of the pixel, one that
        leaves none of them uncovered over half of it, so only 1-3 of 4 can be on either side of 1/2."""
        r0, r1, c0, c1 = box
        cover = sub.astype(np.float32)
        best, best_label = best.copy(), best_label.copy()
        hits8 = sub.astype(np.uint8)
        near = cv2.dilate(hits8, np.ones((5, 5), np.uint8)).astype(bool)
        inner = cv2.erode(hits8, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE).astype(bool)
        band = near & ~inner
        if quarters is not None:
            settled = band & ((quarters == 0) | (quarters == 4))
            cover[settled] = quarters[settled] / 4.0
            band &= ~settled
        br, bc = np.nonzero(band)
        offsets = (np.arange(fine, dtype=np.float32) + 0.5) / fine - 0.5

        def grid(pix: np.ndarray, cells: list[tuple[int, int]]) -> np.ndarray:
            """Hit counts of the grid ``cells`` in band pixels ``pix``; keeps the nearest hit's depth."""
            off = offsets[np.array(cells)]
            rows = (br[pix][None, :] + r0 + off[:, :1]).ravel()
            cols = (bc[pix][None, :] + c0 + off[:, 1:]).ravel()
            hit, z, lb = self._first_hits(cam, *self._cast(cam, rows, cols))
            owner = np.tile(pix, len(cells))[hit]
            count = np.bincount(np.tile(np.arange(len(pix)), len(cells))[hit], minlength=len(pix))
            before = band_z.copy()
            np.minimum.at(band_z, owner, z[hit])
            nearest = (z[hit] == band_z[owner]) & (z[hit] < before[owner])
            band_label[owner[nearest]] = lb[hit][nearest]
            return count

        if len(br):
            band_z, band_label = best[br, bc].copy(), best_label[br, bc].copy()
            half = fine // 2
            coarse = [(i, j) for i in range(0, fine, 2) for j in range(0, fine, 2)]
            count = grid(np.arange(len(br)), coarse).astype(np.float32)
            share = count / len(coarse)
            unsure = np.flatnonzero((count >= 3) & (count <= len(coarse) - 3)) if half > 1 else np.arange(0)
            if len(unsure):
                rest = [(i, j) for i in range(fine) for j in range(fine) if i % 2 or j % 2]
                share[unsure] = (count[unsure] + grid(unsure, rest)) / fine**2
            cover[br, bc] = share
            best[br, bc], best_label[br, bc] = band_z, band_label
        return cover, best, best_label

    def ground_truth(self, tr: Trace, level: float = 0.5, fine: int = 8) -> GroundTruth:
        """A view's two truths, from the rays its rendering (:meth:`trace`) cast and few more.

        ``silhouette``: every pixel any of 2 x 2 rays hits, the superset the visual hull, poses and
        texture read (the scan's ``ground_truth/silhouettes``); ``mask``: coverage >= ``level`` (the
        scan's ``ground_truth/masks``, what a perfect mask is at 1/2). The render's rays are reused:
        one per pixel centre over the specimen's box and 2 x 2 on the outline band. The coverage
        estimate adds its grid on that same band (:meth:`coverage_fraction`); off the band, 2 x 2 rays
        are cast only where a projected triangle lies (a leg thinner than a pixel that slips between
        pixel centres), and pixels ringed by centre hits count as hit. So the silhouette holds every
        pixel :meth:`coverage` (``samples=2``) holds, plus any pixel one of the other rays hit; depth
        and label are the nearest hit among all of them.
        """
        cam = tr.camera
        if tr.centre is None:
            raise ValueError("ground_truth needs a Trace made by SyntheticCamera.trace (its centre rays)")
        H, W = cam.height, cam.width
        silhouette = np.zeros((H, W), bool)
        coverage = np.zeros((H, W), np.float32)
        depth = np.full((H, W), np.nan, np.float32)
        label = np.full((H, W), -1, np.int16)
        box = self._footprint(cam)
        if box is None:
            return GroundTruth(silhouette, silhouette.copy(), coverage, depth, label)
        r0, r1, c0, c1 = box
        sub = tr.centre[r0:r1, c0:c1]
        t_depth, t_label = tr.depth[r0:r1, c0:c1], tr.label[r0:r1, c0:c1]
        # The centre rays' depth and label, as the render kept them where the centre hit.
        quarters = np.rint(tr.alpha[r0:r1, c0:c1] * 4)  # on the band, the render's 2 x 2 hit count
        cover, best, best_label = self._refine_coverage(
            cam, box, sub, np.where(sub, t_depth, np.inf).astype(np.float32), np.where(sub, t_label, -1), fine,
            quarters)
        # Where only the render's 2 x 2 rays hit (centre missed), their nearest hit.
        t_z = np.where(np.isfinite(t_depth), t_depth, np.inf)
        closer = t_z < best
        best[closer], best_label[closer] = t_z[closer], t_label[closer]
        # The render's hits (centre, or 2 x 2 on the band), and a pixel covered by half that they missed.
        sil = (tr.alpha[r0:r1, c0:c1] > 0) | (cover >= level)
        # Off the band: what the render's rays cannot see, thin structures between pixel centres.
        near = cv2.dilate(sub.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        fr, fc = np.nonzero(self._touched(cam, box, near))
        if len(fr):
            offsets = np.array([-0.25, 0.25], np.float32)
            rows = (fr[None, :] + r0 + np.repeat(offsets, 2)[:, None]).ravel()
            cols = (fc[None, :] + c0 + np.tile(offsets, 2)[:, None]).ravel()
            hit, z, lb = self._first_hits(cam, *self._cast(cam, rows, cols))
            owner = np.tile(np.arange(len(fr)), 4)[hit]
            far_z = np.full(len(fr), np.inf, np.float32)
            np.minimum.at(far_z, owner, z[hit])
            far_label = np.full(len(fr), -1, np.int16)
            nearest = z[hit] == far_z[owner]
            far_label[owner[nearest]] = lb[hit][nearest]
            got = np.isfinite(far_z)
            gr, gc = fr[got], fc[got]
            sil[gr, gc] = True
            closer = far_z[got] < best[gr, gc]
            best[gr[closer], gc[closer]] = far_z[got][closer]
            best_label[gr[closer], gc[closer]] = far_label[got][closer]
        silhouette[r0:r1, c0:c1] = sil
        coverage[r0:r1, c0:c1] = cover
        depth[r0:r1, c0:c1] = np.where(sil, best, np.nan)
        label[r0:r1, c0:c1] = np.where(sil, best_label, -1)
        return GroundTruth(silhouette, coverage >= level, coverage, depth, label)

    def _touched(self, cam: PinholeCamera, box, skip: np.ndarray) -> np.ndarray:
        """Pixels of ``box`` outside ``skip`` (both box-shaped) that a projected triangle of the specimen
        may touch, so that a ray there may hit: the triangles rasterised (filled and outlined) and
        grown by two pixels, more than rasterisation and the lens's bending of straight edges lose."""
        r0, r1, c0, c1 = box
        shape = (r1 - r0, c1 - c0)
        uv, z = cam.project(self.specimen.vertices)
        if not np.all(z > 0):
            return ~skip  # a triangle behind the camera has no bounded image: every pixel may be hit
        tri = (uv - 0.5 - np.array([c0, r0]))[self.specimen.faces]  # pixel (r, c)'s centre at (c, r)
        size = np.array([shape[1], shape[0]])
        lo = np.clip(np.floor(tri.min(axis=1)).astype(np.int64) - 2, 0, size)
        hi = np.clip(np.floor(tri.max(axis=1)).astype(np.int64) + 3, lo, size)
        # Only triangles whose grown box reaches a pixel outside ``skip`` (summed-area table).
        free = np.pad((~skip).astype(np.int32).cumsum(0).cumsum(1), ((1, 0), (1, 0)))
        lo_c, lo_r, hi_c, hi_r = lo[:, 0], lo[:, 1], hi[:, 0], hi[:, 1]
        reach = free[hi_r, hi_c] - free[lo_r, hi_c] - free[hi_r, lo_c] + free[lo_r, lo_c]
        keep = reach > 0
        canvas = np.zeros(shape, np.uint8)
        if keep.any():
            pts = np.round(tri[keep] * 16).astype(np.int32)  # 4 fractional bits (shift=4)
            cv2.fillPoly(canvas, pts, 1, lineType=cv2.LINE_8, shift=4)
            cv2.polylines(canvas, pts, True, 1, lineType=cv2.LINE_8, shift=4)
            canvas = cv2.dilate(canvas, np.ones((5, 5), np.uint8))
        return canvas.astype(bool) & ~skip
