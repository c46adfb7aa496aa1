"""The working resolution: silhouettes and photo-consistency at the detail the hull's voxels can hold.

A 20 MP EDOF resolves about 6 µm on the specimen; the hull's voxels (512 along the specimen's
box) are ten times that. Carving and matching at full resolution would cost a hundred times the
pixels for nothing the mesh can show, and 360 such views do not fit in memory (21 GB of RGB,
29 GB of distance fields). So the geometry works on the EDOFs and masks reduced by an integer
factor chosen from the voxel size, and only the texture goes back to the full-resolution images:

1. **Probe.** The masks of the matching views (below), reduced to about ``PROBE_WIDTH`` wide,
   give the hull's bounding box (its coarse pass) and so its voxel size, ``voxel_mm``.
2. **Factor.** A voxel spans ``voxel_px = voxel_mm * f / z`` full-resolution pixels at the
   specimen (median over the views); the factor is ``floor(voxel_px / PX_PER_VOXEL)``, at least 1,
   so a working pixel is never coarser than a third of a voxel. The demo (1024 x 768, 2.5 px a
   voxel) and the 2 MP benchmark (2.9 px) stay at full resolution; a 20 MP scan (9.4 px) works at
   a third, 1824 x 1216. ``ReconstructionOptions.working_downsample`` overrides it.
3. **Silhouettes of every view** at that resolution for the hull: a mask pixel is specimen where
   any of its full-resolution pixels is (the masks' own convention), and the distance fields are
   cropped to the mask's box (:class:`~.hull.Silhouette`).
4. **Matching views.** Free-space carving and photo-consistency compare each view with its
   nearest neighbours; 360 views 9° apart have baselines too short to name a depth and would
   cost five times 72. At most ``match_views`` (72) views, spread over the viewing directions by
   farthest-point sampling, keep their grey images (and masks) for those two steps; every view
   keeps its silhouette.
5. **Texture** from the full-resolution EDOFs, one view at a time (:class:`TextureSource`), its
   visibility depth map at the working resolution.

Cameras are scaled exactly: a resize maps the image's edges onto the new image's edges, so
``K' = diag(w'/w, h'/h, 1) K`` (pixel centres at +0.5). Lens distortion is removed at the
working resolution with the scaled K (distortion acts on normalised coordinates).
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np

from ..geometry import PinholeCamera
from ..project import read_image
from .hull import HullOptions, ReconstructionError, Silhouette, hull_bounds, hull_voxel

PX_PER_VOXEL = 3.0  # working pixels a hull voxel spans, at least
PROBE_WIDTH = 1024  # the probe's masks are reduced to about this width
MATCH_VIEWS = 72  # most views free-space carving and photo-consistency compare


# --------------------------------------------------------------------------- pixels and cameras


def reduced_size(width: int, height: int, factor: int) -> tuple[int, int]:
    """The size of an image reduced by ``factor`` (at least one pixel each way)."""
    if factor <= 1:
        return int(width), int(height)
    return max(1, int(round(width / factor))), max(1, int(round(height / factor)))


def scaled_camera(cam: PinholeCamera, width: int, height: int) -> PinholeCamera:
    """The camera of the same view resized to ``width`` x ``height`` (edges onto edges)."""
    if (width, height) == (cam.width, cam.height):
        return cam
    s = np.diag([width / cam.width, height / cam.height, 1.0])
    return replace(cam, K=s @ cam.K, width=int(width), height=int(height))


def reduce_mask(mask: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """A bool mask at ``size`` (w, h): specimen wherever any of its pixels was."""
    m = np.asarray(mask)
    if (m.shape[1], m.shape[0]) == tuple(size):
        return m.astype(bool, copy=False)
    factor = max(m.shape[1] / size[0], m.shape[0] / size[1])
    # INTER_AREA averages; in 8 bits one pixel of up to 15 x 15 still rounds to a non-zero level.
    src = (m > 0).astype(np.uint8) * 255 if factor <= 15 else (m > 0).astype(np.float32)
    return cv2.resize(src, tuple(size), interpolation=cv2.INTER_AREA) > 0


def reduce_image(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    if (img.shape[1], img.shape[0]) == tuple(size):
        return img
    return cv2.resize(img, tuple(size), interpolation=cv2.INTER_AREA)


_MAPS: dict = {}


def _undistort_maps(cam: PinholeCamera):
    key = (cam.width, cam.height, cam.K.tobytes(), np.asarray(cam.dist, float).tobytes())
    if key not in _MAPS:
        if len(_MAPS) >= 2:  # a full-resolution pair is 160 MB at 20 MP
            _MAPS.pop(next(iter(_MAPS)))
        # Pixel centres at +0.5 in this project, at integers in OpenCV: its K is ours less half a pixel.
        k_cv = cam.K.copy()
        k_cv[:2, 2] -= 0.5
        _MAPS[key] = cv2.initUndistortRectifyMap(k_cv, np.asarray(cam.dist, float), None, k_cv,
                                                 (cam.width, cam.height), cv2.CV_32FC1)
    return _MAPS[key]


def undistort(cam: PinholeCamera, mask: np.ndarray | None, image: np.ndarray | None):
    """A distorted view as a pinhole camera on remapped pixels: the same K, every pixel moved once.
    A mask pixel stays specimen where any of it was (the hull must not lose a thin leg)."""
    if not cam.distorted:
        return cam, mask, image
    maps = _undistort_maps(cam)
    if image is not None:
        image = cv2.remap(image, *maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    if mask is not None:
        soft = cv2.remap(mask.astype(np.float32), *maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        mask = soft > 0.25
    return replace(cam, dist=np.zeros(5)), mask, image


def read_mask(path: Path, cam: PinholeCamera) -> np.ndarray:
    m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if m is None:
        raise ReconstructionError(f"{path}: unreadable mask; rerun `scant process --force` for its view")
    if m.shape != (cam.height, cam.width):
        raise ReconstructionError(f"{path}: {m.shape[1]} x {m.shape[0]} px, its camera {cam.width} x {cam.height}")
    return m > 127


def rgb8(img: np.ndarray) -> np.ndarray:
    return img if img.dtype == np.uint8 else (img.astype(np.float32) / 257.0 + 0.5).astype(np.uint8)


def read_rgb(path: Path, cam: PinholeCamera) -> np.ndarray:
    img = rgb8(read_image(path))
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    img = img[..., :3]
    if img.shape[:2] != (cam.height, cam.width):
        raise ReconstructionError(f"{path}: {img.shape[1]} x {img.shape[0]} px, its camera "
                                  f"{cam.width} x {cam.height}")
    return img


def grey(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0


# --------------------------------------------------------------------------- choices


def spread_views(cameras: Sequence[PinholeCamera], n: int) -> list[int]:
    """At most ``n`` views spread over the viewing directions (farthest-point sampling of the
    directions from the rotation centre to the cameras), in their original order."""
    if n <= 0 or len(cameras) <= n:
        return list(range(len(cameras)))
    dirs = np.array([c.center / max(np.linalg.norm(c.center), 1e-12) for c in cameras])
    chosen = [0]
    gap = 1.0 - dirs @ dirs[0]
    for _ in range(n - 1):
        i = int(np.argmax(gap))
        chosen.append(i)
        gap = np.minimum(gap, 1.0 - dirs @ dirs[i])
    return sorted(chosen)


def voxel_px(voxel_mm: float, cameras: Sequence[PinholeCamera], centre: np.ndarray) -> float:
    """Full-resolution pixels a voxel spans at the specimen's centre (median over the views)."""
    px = [voxel_mm * float(c.K[0, 0]) / max(float((c.R @ centre + c.t)[2]), 1e-9) for c in cameras]
    return float(np.median(px))


def choose_downsample(voxel_pixels: float, px_per_voxel: float = PX_PER_VOXEL) -> int:
    return max(1, int(np.floor(voxel_pixels / px_per_voxel + 1e-9)))


# --------------------------------------------------------------------------- the working inputs


@dataclass
class ViewFiles:
    name: str
    camera: PinholeCamera  # full resolution, possibly distorted
    image: Path
    mask: Path


@dataclass
class WorkingInputs:
    """Every view's silhouette, and the matching views' cameras, masks and greys, at the working
    resolution (pinhole cameras: distortion removed)."""
    silhouettes: list[Silhouette]
    match: list[int]  # indices into the views
    cameras: list[PinholeCamera]  # of the matching views
    masks: list[np.ndarray]
    greys: list[np.ndarray]
    record: dict = field(default_factory=dict)
    seconds: dict = field(default_factory=dict)


def _prepare(view: ViewFiles, factor: int, dilate_px: int, want_grey: bool, mask: np.ndarray | None = None,
             want_silhouette: bool = True):
    """One view at the working resolution: (camera, mask, grey or None, silhouette or None, sdf seconds)."""
    cam = view.camera
    size = reduced_size(cam.width, cam.height, factor)
    m = reduce_mask(read_mask(view.mask, cam) if mask is None else mask, size)
    cam_w, m, _ = undistort(scaled_camera(cam, *size), m, None)
    g = None
    if want_grey:
        img = reduce_image(read_rgb(view.image, cam), size)
        _, _, img = undistort(scaled_camera(cam, *size), None, img)
        g = grey(img)
    t = time.perf_counter()
    sil = Silhouette(cam_w, m, dilate_px) if want_silhouette else None
    return cam_w, m, g, sil, time.perf_counter() - t


def load_working(views: Sequence[ViewFiles], hull: HullOptions, downsample: int | str = "auto",
                 match_views: int = MATCH_VIEWS, greys: bool = True, workers: int = 2,
                 say: Callable[[str], None] = lambda s: None) -> WorkingInputs:
    """Probe, factor, silhouettes and matching views (the module docstring), reading each file once
    or twice (the matching views' masks) and holding only working-resolution pixels. ``greys``:
    the matching views' grey images too (free-space carving and photo-consistency need them)."""
    t0 = time.perf_counter()
    cams = [v.camera for v in views]
    match = spread_views(cams, match_views)
    in_match = set(match)
    width = max(c.width for c in cams)
    record: dict = {"requested": downsample, "full_size_px": [cams[0].width, cams[0].height],
                    "px_per_voxel_min": PX_PER_VOXEL, "views": len(views), "matching_views": len(match)}
    pool = ThreadPoolExecutor(max(1, workers))  # cv2 decodes and distance transforms release the GIL
    probe_masks: dict[int, np.ndarray] = {}
    probe_sils: dict[int, Silhouette] = {}
    try:
        if downsample == "auto":
            pf = max(1, width // PROBE_WIDTH)
            say(f"probing the voxel size on {len(match)} masks at 1/{pf}")

            def probe(i):
                v = views[i]
                m = read_mask(v.mask, v.camera)
                size = reduced_size(v.camera.width, v.camera.height, pf)
                cam_p, mp, _ = undistort(scaled_camera(v.camera, *size), reduce_mask(m, size), None)
                return i, (m if pf == 1 else None), Silhouette(cam_p, mp, hull.dilate_px)

            for i, m, sil in pool.map(probe, match):
                probe_sils[i] = sil
                if m is not None:
                    probe_masks[i] = m
            lo, hi = hull_bounds(list(probe_sils.values()), hull)
            vox, _ = hull_voxel(lo, hi, hull)
            vpx = voxel_px(vox, cams, (lo + hi) / 2.0)
            factor = choose_downsample(vpx)
            record.update(probe_downsample=pf, voxel_mm_probe=round(vox, 5), voxel_px_full=round(vpx, 3))
            if pf != 1 or factor != 1:
                probe_sils.clear()  # made at another resolution
        else:
            factor = int(downsample)
            if factor < 1:
                raise ValueError(f"working_downsample={downsample!r}: 'auto' or an integer >= 1")
        t_probe = time.perf_counter() - t0
        size = reduced_size(cams[0].width, cams[0].height, factor)
        record.update(downsample=factor, size_px=list(size))
        dilate = hull.dilate_px
        if hull.dilate_to_voxel and downsample == "auto":
            dilate = max(dilate, int(np.ceil(vpx / factor - 1.0 - 1e-9)))
            if dilate != hull.dilate_px:
                probe_sils.clear()  # made with the configured dilation
        record["dilate_px"] = dilate
        say(f"silhouettes of {len(views)} views at {size[0]} x {size[1]} (1/{factor})")
        sdf_s = 0.0

        def work(i):  # a silhouette the probe made at this resolution is kept, not made again
            return _prepare(views[i], factor, dilate, greys and i in in_match, probe_masks.pop(i, None),
                            i not in probe_sils)

        sils: list[Silhouette] = [None] * len(views)  # type: ignore[list-item]
        w_cams, w_masks, w_greys = {}, {}, {}
        for i, (cam_w, m, g, sil, s) in enumerate(pool.map(work, range(len(views)))):
            sils[i] = probe_sils.get(i, sil)
            sdf_s += s
            if i in in_match:
                w_cams[i], w_masks[i], w_greys[i] = cam_w, m, g
    finally:
        pool.shutdown()
    record["distance_field_mb"] = round(sum(s.nbytes for s in sils) / 2**20, 1)
    record["grey_mb"] = round(sum(g.nbytes for g in w_greys.values() if g is not None) / 2**20, 1)
    return WorkingInputs(sils, match, [w_cams[i] for i in match], [w_masks[i] for i in match],
                         [w_greys[i] for i in match], record,
                         {"probe": t_probe, "read": time.perf_counter() - t0 - t_probe, "distance_fields": sdf_s})


# --------------------------------------------------------------------------- texture views, streamed


def texture_loader(view: ViewFiles) -> Callable[[], tuple[PinholeCamera, np.ndarray, np.ndarray]]:
    """Reads a view's full-resolution EDOF and mask when called (undistorted: a pinhole camera)."""

    def load():
        cam, m, img = undistort(view.camera, read_mask(view.mask, view.camera), read_rgb(view.image, view.camera))
        return cam, img, m

    return load


__all__ = ["MATCH_VIEWS", "PX_PER_VOXEL", "ViewFiles", "WorkingInputs", "choose_downsample", "load_working",
           "reduce_mask", "reduced_size", "scaled_camera", "spread_views", "texture_loader", "undistort", "voxel_px"]
