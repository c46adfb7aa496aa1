"""The synthetic camera: Embree ray casting, thin-lens depth of field, a linear sensor.

Rendering one capture
---------------------
1. Cast one ray per pixel from the entrance pupil of the camera at this slider
   position (Embree through embreex, the engine trimesh uses), and 2 x 2 rays
   in a band along the silhouette, so partly covered pixels blend specimen
   and dome as a sensor does. Only the projected bounding box of the
   specimen is traced; the rest is dome.
2. Shade: solid-texture albedo times a soft dome term on interpolated normals.
3. Depth of field: the signed circle of confusion of every pixel follows the
   thin lens, c = A v (1/u_f - 1/s). Pixels are split into layers of similar
   blur, each layer is blurred with a Gaussian of the same second moment as
   its blur disk (sigma = c/4) and composited far to near, so a blurred
   foreground spreads over whatever lies behind it (occlusion edges).
   Each layer also covers the neighbouring nearer layer where they touch, so
   a continuous surface shows no seams between layers.
4. Sensor: exposure and gain scale photo-electrons; shot and read noise;
   clipping at full well; digital white balance and gamma; 8 or 16 bit.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from embreex import rtcore_scene as rtcs
from embreex.mesh_construction import TriangleMesh

from ..config import ScanConfig
from ..geometry import PinholeCamera, circle_of_confusion_px, gimbal_camera
from .coverage import CoverageRays
from .imperfections import ScannerImperfections
from .specimen import Specimen, make_scene

VIGNETTING = 0.22  # fall-off at the image corner


@dataclass
class Trace:
    """Pinhole render of one camera: what every pixel sees, before blur and noise."""

    camera: PinholeCamera
    mask: np.ndarray  # (H, W) bool, any part of the pixel covered
    depth: np.ndarray  # (H, W) float32, camera z in mm; NaN on background
    radiance: np.ndarray  # (H, W, 3) float32, linear, premultiplied by alpha (0 off the specimen)
    label: np.ndarray  # (H, W) int16, segment label; -1 on background
    alpha: np.ndarray  # (H, W) float32, fraction of the pixel the specimen covers
    # (H, W) bool, the pixel-centre ray hit: with ``alpha`` (2 x 2 rays on the outline band) what the
    # ground truth (:meth:`SyntheticCamera.ground_truth`) reuses instead of casting those rays again.
    centre: np.ndarray | None = None


@dataclass
class Capture:
    image: np.ndarray  # (H, W, 3) uint8 or uint16, RGB
    trace: Trace
    z_mm: float


_MAX_CACHED_RAY_PIXELS = 2_100_000  # the sub-pixel ray grids' cache (_shifted_rays_cam): up to 2 MP frames


class SyntheticCamera(CoverageRays):
    """Renders a specimen as the scanner's camera sees it at (X, Y, Z)."""

    def __init__(self, config: ScanConfig, specimen: Specimen | None = None):
        self.config = config
        sim = config.simulation
        self.specimen = specimen or make_scene(sim.scene, sim.length_mm, sim.seed, sim.wings)
        sp = self.specimen
        self._scene = rtcs.EmbreeScene()
        TriangleMesh(self._scene, sp.vertices.astype(np.float32), sp.faces.astype(np.int32))
        self._vnormals = sp.vertex_normals().astype(np.float32)
        self._fnormals = np.asarray(sp.mesh.face_normals, np.float32)
        self._smooth = np.array([m.smooth for m in sp.materials], bool)
        self._background = self._dome_background()
        self._vignette = self._vignetting()
        self._rays_cam: dict = {}
        self._subrays_cam: dict = {}
        self.imperfections = ScannerImperfections.for_config(config)

    # ------------------------------------------------------------------ geometry

    def camera(self, x_deg: float, y_deg: float, z_mm: float) -> PinholeCamera:
        """The true camera: the ideal gimbal's, or the realistic scanner's (``simulation.scanner``)."""
        if self.imperfections.ideal:
            return gimbal_camera(self.config, x_deg, y_deg, z_mm)
        return self.imperfections.camera(self.config, x_deg, y_deg, z_mm)

    def _footprint(self, cam: PinholeCamera) -> tuple[int, int, int, int] | None:
        """Pixel box (r0, r1, c0, c1) that holds the projected specimen, or None."""
        uv, z = cam.project(self.specimen.vertices)
        if not np.any(z > 0):
            return None
        uv = uv[z > 0]
        c0, r0 = np.floor(uv.min(axis=0)).astype(int) - 2
        c1, r1 = np.ceil(uv.max(axis=0)).astype(int) + 2
        c0, r0, c1, r1 = max(c0, 0), max(r0, 0), min(c1, cam.width), min(r1, cam.height)
        if c0 >= c1 or r0 >= r1:
            return None
        return r0, r1, c0, c1

    def _pixel_rays_cam(self, cam: PinholeCamera) -> np.ndarray:
        """Unit camera-frame rays through every pixel centre (same K for every capture)."""
        key = (cam.width, cam.height, tuple(cam.K.ravel()), tuple(np.asarray(cam.dist, float)))
        if key not in self._rays_cam:
            rows, cols = np.mgrid[0:cam.height, 0:cam.width]
            self._rays_cam = {key: cam.rays_camera(rows.astype(float), cols.astype(float)).astype(np.float32)}
        return self._rays_cam[key]

    def _cast(self, cam: PinholeCamera, rows: np.ndarray, cols: np.ndarray, box=None):
        """Embree first hits for rays through (fractional) pixel positions, or a whole pixel box."""
        if box is not None:
            r0, r1, c0, c1 = box
            dirs = self._pixel_rays_cam(cam)[r0:r1, c0:c1].reshape(-1, 3) @ cam.R.astype(np.float32)
        else:
            rays = self._shifted_rays_cam(cam, rows.ravel(), cols.ravel()) if cam.distorted else None
            if rays is None:
                dirs = cam.pixel_rays(rows.ravel(), cols.ravel()).astype(np.float32)
            else:
                dirs = (rays @ cam.R).astype(np.float32)  # as cam.pixel_rays does
        return self._run(cam, dirs)

    def _run(self, cam: PinholeCamera, dirs: np.ndarray):
        """Embree first hits of float32 world rays from the camera centre."""
        origins = np.broadcast_to(cam.center.astype(np.float32), dirs.shape).copy()
        return dirs, self._scene.run(origins, dirs, output=1)

    def _shifted_rays_cam(self, cam: PinholeCamera, rows: np.ndarray, cols: np.ndarray) -> np.ndarray | None:
        """Camera-frame rays (float64) through pixel positions at up to four sub-pixel shifts, from
        cached grids; None for any other batch.

        For a distorted lens, whose undistortion (20 fixed-point steps) is most of the cost of the
        outline's sub-rays and the truth mask's 2 x 2 rays, at the same four shifts in every capture.
        Element for element what ``cam.rays_camera`` gives at those points: bit-identical rays.
        """
        if cam.width * cam.height > _MAX_CACHED_RAY_PIXELS:
            return None  # four grids of a 20 MP frame would be 1.9 GB in every rendering process
        r_int, c_int = np.floor(rows), np.floor(cols)
        shift_r, shift_c = rows - r_int, cols - c_int
        fracs_r, fracs_c = np.unique(shift_r), np.unique(shift_c)
        if len(rows) == 0 or len(fracs_r) * len(fracs_c) > 4:
            return None
        ri, ci = r_int.astype(np.intp) + 1, c_int.astype(np.intp) + 1  # the grids start one pixel out
        if ri.min() < 0 or ci.min() < 0 or ri.max() > cam.height + 1 or ci.max() > cam.width + 1:
            return None
        lens = (cam.width, cam.height, tuple(cam.K.ravel()), tuple(np.asarray(cam.dist, float)))
        out = np.empty((len(rows), 3))
        for fr in fracs_r:
            for fc in fracs_c:
                sel = (shift_r == fr) & (shift_c == fc)
                key = (lens, float(fr), float(fc))
                if key not in self._subrays_cam:
                    if len(self._subrays_cam) >= 4 or any(k[0] != lens for k in self._subrays_cam):
                        self._subrays_cam.clear()  # four grids of (H + 2) x (W + 2) x 3 doubles at most
                    g_r, g_c = np.mgrid[-1:cam.height + 1, -1:cam.width + 1]
                    self._subrays_cam[key] = cam.rays_camera(g_r + float(fr), g_c + float(fc))
                out[sel] = self._subrays_cam[key][ri[sel], ci[sel]]
        return out

    def _shade(self, cam: PinholeCamera, dirs: np.ndarray, hit: dict):
        """Hit mask, radiance, camera depth and label of rays cast by :meth:`_cast`."""
        prim = hit["primID"]
        ok = prim >= 0
        prim = prim[ok]
        d = dirs[ok]
        tfar = hit["tfar"][ok]
        u, v = hit["u"][ok], hit["v"][ok]
        sp = self.specimen
        points = cam.center[None, :] + d.astype(np.float64) * tfar[:, None]
        tri = sp.faces[prim]
        n = ((1 - u - v)[:, None] * self._vnormals[tri[:, 0]] + u[:, None] * self._vnormals[tri[:, 1]]
             + v[:, None] * self._vnormals[tri[:, 2]])
        n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
        faceted = ~self._smooth[sp.labels[prim]]
        n[faceted] = self._fnormals[prim[faceted]]
        cosv = np.abs(np.einsum("ij,ij->i", n, d))  # two-sided: wings and thin slabs
        labels = sp.labels[prim]
        albedo = sp.albedo(points, labels)
        spec = np.array([m.specular for m in sp.materials], np.float32)[labels]
        # The dome lights from every direction around the camera: soft, mostly frontal.
        shade = 0.35 + 0.65 * cosv + spec * cosv**24
        rad = (albedo * shade[:, None]).astype(np.float32)
        zc = (points @ cam.R.T + cam.t)[:, 2].astype(np.float32)
        return ok, rad, zc, labels

    def trace(self, cam: PinholeCamera) -> Trace:
        """What the camera's pixels see: one ray per pixel, 2 x 2 along the silhouette.

        Pixels on or next to the outline are supersampled so that a pixel a leg
        covers in part is a blend of leg and dome (``alpha``), as on a real
        sensor, and legs thinner than a pixel do not vanish between pixel
        centres. ``radiance`` is premultiplied by ``alpha``.
        """
        H, W = cam.height, cam.width
        alpha = np.zeros((H, W), np.float32)
        depth = np.full((H, W), np.nan, np.float32)
        radiance = np.zeros((H, W, 3), np.float32)
        label = np.full((H, W), -1, np.int16)
        centre_hit = np.zeros((H, W), bool)
        box = self._footprint(cam)
        if box is None:
            return Trace(cam, alpha > 0, depth, radiance, label, alpha, centre_hit)
        r0, r1, c0, c1 = box
        dirs, hit = self._cast(cam, None, None, box)
        ok, rad, zc, labels = self._shade(cam, dirs, hit)
        if not ok.any():
            return Trace(cam, alpha > 0, depth, radiance, label, alpha, centre_hit)
        shape = (r1 - r0, c1 - c0)
        sub = ok.reshape(shape)
        alpha[r0:r1, c0:c1] = sub
        centre_hit[r0:r1, c0:c1] = sub
        depth[r0:r1, c0:c1][sub] = zc
        radiance[r0:r1, c0:c1][sub] = rad
        label[r0:r1, c0:c1][sub] = labels

        # The outline band: hit pixels next to a miss and misses within two pixels of a hit.
        hits8 = sub.astype(np.uint8)
        near = cv2.dilate(hits8, np.ones((5, 5), np.uint8)).astype(bool)
        inner = cv2.erode(hits8, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE).astype(bool)
        br, bc = np.nonzero(near & ~inner)
        if len(br):
            n = len(br)
            offsets = np.array([-0.25, 0.25], np.float32)
            # All four sub-rays of every band pixel in one cast.
            sr = (br[None, :] + r0 + np.repeat(offsets, 2)[:, None]).ravel()
            scol = (bc[None, :] + c0 + np.tile(offsets, 2)[:, None]).ravel()
            d2, h2 = self._cast(cam, sr, scol)
            pix_all = np.tile(np.arange(n), 4)
            hit2 = h2["primID"] >= 0
            count = np.bincount(pix_all[hit2], minlength=n).astype(np.float32)
            centre = sub[br, bc]
            # Where the centre ray hit, its colour stands for the pixel and only coverage is new;
            # where it missed, the sub-rays that hit are shaded (texture is the costly part).
            lone = ~centre[pix_all] & hit2
            rr, cc = br + r0, bc + c0
            a = count / 4.0
            alpha[rr, cc] = a
            radiance[rr[centre], cc[centre]] *= a[centre, None]
            if lone.any():
                keep = np.flatnonzero(lone)
                d3 = d2[keep]
                h3 = {k: v[keep] for k, v in h2.items()}
                ok3, rad3, zc3, lab3 = self._shade(cam, d3, h3)
                pix = pix_all[keep][ok3]
                acc = np.zeros((n, 3), np.float32)
                np.add.at(acc, pix, rad3)
                near_z = np.full(n, np.inf, np.float32)
                np.minimum.at(near_z, pix, zc3)
                near_label = np.full(n, -1, np.int16)
                nearest = zc3 <= near_z[pix]
                near_label[pix[nearest]] = lab3[nearest]
                miss = ~centre & (count > 0)
                radiance[rr[miss], cc[miss]] = acc[miss] / 4.0
                depth[rr[miss], cc[miss]] = near_z[miss]
                label[rr[miss], cc[miss]] = near_label[miss]
        return Trace(cam, alpha > 0, depth, radiance, label, alpha, centre_hit)

    # ------------------------------------------------------------------ optics

    def _dome_background(self) -> np.ndarray:
        cam = self.config.camera
        rows = np.linspace(-1.0, 1.0, cam.height_px, dtype=np.float32)[:, None]
        sim = self.config.simulation
        grad = sim.dome_radiance * (1.0 + sim.dome_gradient * -rows)  # a little brighter towards the top
        return np.repeat(np.broadcast_to(grad, (cam.height_px, cam.width_px))[:, :, None], 3, axis=2).copy()

    def _vignetting(self) -> np.ndarray:
        cam = self.config.camera
        yy, xx = np.mgrid[0:cam.height_px, 0:cam.width_px].astype(np.float32)
        cx, cy = cam.width_px / 2.0, cam.height_px / 2.0
        r2 = ((xx + 0.5 - cx) ** 2 + (yy + 0.5 - cy) ** 2) / (cx**2 + cy**2)
        return (1.0 - VIGNETTING * r2)[:, :, None]

    def defocus(self, tr: Trace) -> np.ndarray:
        """Linear radiance with thin-lens depth of field, over the dome."""
        out = self._background.copy()
        if not tr.mask.any():
            return out
        coc_all = circle_of_confusion_px(self.config.camera, tr.depth[tr.mask])
        edges = _blur_bin_edges(float(coc_all.min()), float(coc_all.max()))
        # Work inside the specimen's box, grown by the widest blur it can spread.
        reach = int(np.ceil(3 * np.abs(edges).max() / 4.0)) + 3
        R0, R1, C0, C1 = _bbox(tr.mask, reach)
        mask = tr.mask[R0:R1, C0:C1]
        radiance = tr.radiance[R0:R1, C0:C1]
        alpha = tr.alpha[R0:R1, C0:C1]
        canvas = out[R0:R1, C0:C1]
        bins = np.full(mask.shape, -1, np.int32)
        rr, cc = np.nonzero(mask)
        # The box holds every specimen pixel, in the same (row-major) order: coc_all is their blur.
        pix_bin = np.clip(np.searchsorted(edges, coc_all) - 1, 0, len(edges) - 2)
        del coc_all
        bins[rr, cc] = pix_bin
        # A stable sort has one answer: as 16-bit keys numpy gives it by radix sort; the runs of the
        # sorted bins are what np.unique(..., return_index=True) returned.
        order = np.argsort(pix_bin.astype(np.int16) if len(edges) < 2**15 else pix_bin, kind="stable")
        ranked = pix_bin[order]
        starts = np.r_[0, np.flatnonzero(ranked[1:] != ranked[:-1]) + 1]
        present = ranked[starts]
        ends = np.r_[starts[1:], len(order)]
        H, W = mask.shape
        # Far to near: the circle of confusion grows with depth behind the focus.
        for b, i0, i1 in zip(present[::-1], starts[::-1], ends[::-1]):
            idx = order[i0:i1]
            lr, lc = rr[idx], cc[idx]
            centre = 0.5 * (edges[b] + edges[b + 1])
            sigma = abs(centre) / 4.0  # Gaussian with the blur disk's second moment
            if sigma < 0.3:
                a = alpha[lr, lc]
                part = a < 1.0
                pr, pc = lr[part], lc[part]
                behind = canvas[pr, pc] * (1.0 - a[part, None])  # along the outline only
                canvas[lr, lc] = radiance[lr, lc]
                canvas[pr, pc] += behind
                continue
            pad = int(np.ceil(3 * sigma)) + 2
            r0, r1 = max(lr.min() - pad, 0), min(lr.max() + pad + 1, H)
            c0, c1 = max(lc.min() - pad, 0), min(lc.max() + pad + 1, W)
            lay = np.zeros((r1 - r0, c1 - c0), np.uint8)
            lay[lr - r0, lc - c0] = 1
            nearer = bins[r0:r1, c0:c1] == b - 1
            if nearer.any():
                k = 2 * int(np.ceil(2 * sigma)) + 1
                grown = cv2.dilate(lay, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
                cover = (lay | (nearer & grown.astype(bool))).astype(np.float32)
            else:
                cover = lay.astype(np.float32)
            rgba = np.empty((r1 - r0, c1 - c0, 4), np.float32)
            # Channel by channel: numpy's inner loops then run along a row, not over 3 channels
            # (a broadcast last axis of 3 is most of the compositing's time); the same products.
            for ch in range(3):
                np.multiply(radiance[r0:r1, c0:c1, ch], cover, out=rgba[:, :, ch])  # premultiplied already
            np.multiply(cover, alpha[r0:r1, c0:c1], out=rgba[:, :, 3])
            rgba = _gaussian(rgba, sigma)
            region = canvas[r0:r1, c0:c1]
            behind = 1.0 - rgba[:, :, 3]
            for ch in range(3):
                plane = region[:, :, ch]
                plane *= behind
                plane += rgba[:, :, ch]
        return out

    # ------------------------------------------------------------------ sensor

    def expose(self, radiance: np.ndarray, rng: np.random.Generator | None) -> np.ndarray:
        """Linear sensor: electrons, noise, full-well clipping, gain, WB, gamma, quantisation."""
        cam, sim = self.config.camera, self.config.simulation
        frac = radiance * self._vignette * (cam.exposure_us / sim.exposure_for_full_well_us)
        electrons = np.minimum(frac * sim.full_well_e, sim.full_well_e)
        if rng is not None:
            noise = self._noise(rng, electrons.shape)
            electrons = electrons + noise * np.sqrt(np.maximum(electrons, 0) + sim.read_noise_e**2)
        signal = electrons / sim.full_well_e * (10.0 ** (cam.gain_db / 20.0))
        wb = np.array([cam.white_balance.red, 1.0, cam.white_balance.blue], np.float32)
        # Gamma through a 16-bit lookup table: exact to the output's precision, far cheaper than pow.
        code = np.empty(signal.shape, np.uint16)
        np.multiply(np.clip(signal * wb, 0.0, 1.0), 65535.0, out=signal)
        np.rint(signal, out=signal)
        code[...] = signal
        return self._gamma_lut(cam.gamma, cam.bit_depth)[code]

    _NOISE_BANK = 1 << 23

    def _noise(self, rng: np.random.Generator, shape: tuple) -> np.ndarray:
        """Unit Gaussian noise: a random window into a bank drawn once (i.i.d. within a frame).

        Drawing 2.4 M normals costs 20 ms a frame; a window into an 8 M bank costs 2 ms,
        and frames start at independent random offsets.
        """
        n = int(np.prod(shape))
        if n > self._NOISE_BANK // 2:
            return rng.standard_normal(shape, dtype=np.float32)
        bank = getattr(self, "_bank", None)
        if bank is None:
            bank = self._bank = np.random.default_rng(self.config.simulation.seed + 12345).standard_normal(
                self._NOISE_BANK, dtype=np.float32)
        start = int(rng.integers(0, self._NOISE_BANK - n))
        return bank[start:start + n].reshape(shape)

    @staticmethod
    def _gamma_lut(gamma: float, bit_depth: int) -> np.ndarray:
        top = 255 if bit_depth == 8 else 65535
        lut = np.round((np.arange(65536) / 65535.0) ** gamma * top)
        return lut.astype(np.uint8 if bit_depth == 8 else np.uint16)

    # ------------------------------------------------------------------ public

    def capture(self, x_deg: float, y_deg: float, z_mm: float, rng: np.random.Generator | None = None) -> Capture:
        """A raw capture: defocused, noisy (when ``rng`` is given), quantised RGB."""
        tr = self.trace(self.camera(x_deg, y_deg, z_mm))
        light = self.defocus(tr)
        if rng is not None and self.imperfections.flicker:
            light = light * self.imperfections.exposure_factor(rng)  # the light source's flicker
        return Capture(self.expose(light, rng), tr, z_mm)

    def all_in_focus(self, x_deg: float, y_deg: float, z_mm: float) -> Capture:
        """Ground truth: the same view with everything in focus and no noise."""
        tr = self.trace(self.camera(x_deg, y_deg, z_mm))
        lin = self._background * (1.0 - tr.alpha[:, :, None]) + tr.radiance
        return Capture(self.expose(lin, None), tr, z_mm)


def _blur_bin_edges(lo: float, hi: float) -> np.ndarray:
    """Layer edges in signed blur diameter (px): 1 px wide near focus, 25 % wider beyond."""
    pos = [0.5]
    while pos[-1] < hi:
        pos.append(pos[-1] + max(1.0, 0.25 * pos[-1]))
    neg = [-0.5]
    while neg[-1] > lo:
        neg.append(neg[-1] - max(1.0, 0.25 * -neg[-1]))
    return np.array(sorted(neg) + pos, dtype=np.float32)


def _bbox(mask: np.ndarray, pad: int) -> tuple[int, int, int, int]:
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    H, W = mask.shape
    return max(rows[0] - pad, 0), min(rows[-1] + pad + 1, H), max(cols[0] - pad, 0), min(cols[-1] + pad + 1, W)


def _gaussian(img: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur; wide kernels run on a downsampled copy (same result, far cheaper)."""
    if sigma <= 3.0:
        return cv2.GaussianBlur(img, (0, 0), sigma)
    f = int(2 ** np.floor(np.log2(sigma / 1.5)))
    h, w = img.shape[:2]
    small = cv2.resize(img, (max(w // f, 1), max(h // f, 1)), interpolation=cv2.INTER_AREA)
    # Box downsampling and linear upsampling add about (f/2)^2 of variance.
    small = cv2.GaussianBlur(small, (0, 0), np.sqrt(sigma**2 - (f / 2.0) ** 2) / f)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)
