"""Texture baking: UV atlas, per-texel view blending, gap filling, model files.

An untextured triangle mesh (millimetres, specimen frame) and calibrated views
(all-in-focus EDOF images, optional masks) become a textured mesh:

1. **Atlas** (:func:`unwrap`): xatlas charts and packs the mesh into one
   ``size`` x ``size`` atlas. The texel density is chosen from the surface
   area, and lowered until everything fits one atlas. Vertices are split at
   chart seams (``source_vertex`` remembers where each came from).
2. **Rasterise** (:func:`rasterize_atlas`): every texel whose centre lies in
   an atlas triangle gets its triangle, barycentric coordinates, 3D point and
   normal. Vectorised scanline over all triangles at once (one span per
   triangle and texel row), in batches; no Python loop over triangles.
3. **Views**: per view, texels are kept if they face the camera
   (``cos > min_cos``), project inside the image and inside the mask (at least
   ``mask_margin_px`` from its edge), and are not occluded. Occlusion: a depth
   map of the view is ray cast from the camera (Embree through trimesh); texels
   whose four neighbouring depth samples lie on one plane are decided against
   the interpolated depth, every other texel (silhouettes, depth edges, steep
   slopes) by its own ray from the texel towards the camera centre
   (``visibility="depth+rays"``; ``"rays"`` casts a ray for every texel).
   Colours are sampled bilinearly (``cv2.remap``; pixel centres at +0.5).
4. **Blend**: weight = ``cos(normal, view ray) ** angle_power`` x sampling
   density ``(f / z)**2`` x a ramp that fades views out towards the mask's
   edge. The best ``views_per_texel + 1`` weights per texel are kept and the
   smallest of them is subtracted from the others, so a view leaving the top
   set has weight zero at the moment it leaves: seams between view sets are
   continuous instead of hard.
5. **Fill**: texels no view sees get colours diffused over the *surface*
   (harmonic interpolation of vertex colours on the mesh graph, then
   barycentric lookup), so holes are filled from their neighbours on the
   specimen, not from whichever chart happens to be next in the atlas. The gutter
   around each chart is dilated by ``padding`` texels and the rest of the atlas
   is filled by push-pull, so bilinear and mip-mapped lookups never fetch black.

Timings, 2-core machine shared with other jobs (load 3-6), GT mesh of the
``scant demo`` specimen (19 840 faces), 24 views at 1024 x 768, 2048 atlas,
defaults: 12-15 s wall, peak RSS 0.9 GB (atlas 1.6-1.9 s, rasterise 0.7-1.7 s,
views 7-10 s of which Embree ray casting 2.3-3.4 s for 3.7 M rays, fill
1.3-1.5 s); quick demo (8 views at 640 x 480, 1024 atlas): 3-4 s.
``visibility="rays"`` casts about 3x as many rays (1.3 M instead of 0.47 M
on the quick demo) and agrees on 99 % of the texels. Command and details:
``docs/reconstruction-texture-notes.md``.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import cv2
import numpy as np

from ..geometry import PinholeCamera

if TYPE_CHECKING:  # pragma: no cover
    import trimesh

log = logging.getLogger(__name__)

VISIBILITY_MODES = ("depth+rays", "rays")


# --------------------------------------------------------------------------- data


@dataclass
class TextureView:
    """One calibrated view: camera, all-in-focus RGB image, optional specimen mask."""

    camera: PinholeCamera
    image: np.ndarray  # H x W x 3 uint8 RGB
    mask: np.ndarray | None = None  # H x W bool, True = specimen; None = every pixel
    name: str = ""


@dataclass
class TextureOptions:
    size: int = 2048  # atlas width = height in texels
    views_per_texel: int = 3  # blend the best N views per texel
    angle_power: float = 4.0  # weight = cos(normal, view ray) ** angle_power
    padding: int = 4  # xatlas chart padding and gutter dilation, texels
    min_cos: float = 0.1  # views seeing the face more grazing than this are not used (~84 deg)
    mask_margin_px: float = 1.0  # texels closer than this to the mask edge are not used
    mask_ramp_px: float = 4.0  # a view's weight ramps up over this distance inside the mask
    visibility: str = "depth+rays"  # or "rays": one ray per candidate texel and view (exact, slower)
    depth_tolerance_px: float = 1.0  # depth-map test tolerance, in pixel footprints at the texel
    ray_offset_mm: float | None = None  # ray origin offset along the normal; None: 1e-4 x bbox diagonal
    fit_tries: int = 8  # atlas attempts, each with 8 % lower texel density, until it fits one atlas

    def validate(self) -> None:
        if int(self.size) != self.size or self.size < 16:
            raise ValueError(f"TextureOptions.size must be an integer >= 16, got {self.size!r}")
        if int(self.views_per_texel) != self.views_per_texel or self.views_per_texel < 1:
            raise ValueError(f"TextureOptions.views_per_texel must be an integer >= 1, got {self.views_per_texel!r}")
        if self.angle_power < 0:
            raise ValueError(f"TextureOptions.angle_power must be >= 0, got {self.angle_power!r}")
        if int(self.padding) != self.padding or self.padding < 0:
            raise ValueError(f"TextureOptions.padding must be an integer >= 0, got {self.padding!r}")
        if not -1.0 <= self.min_cos < 1.0:
            raise ValueError(f"TextureOptions.min_cos must be in [-1, 1), got {self.min_cos!r}")
        if self.mask_margin_px < 0 or self.mask_ramp_px <= 0:
            raise ValueError("TextureOptions.mask_margin_px must be >= 0 and mask_ramp_px > 0")
        if self.visibility not in VISIBILITY_MODES:
            raise ValueError(f"TextureOptions.visibility must be one of {VISIBILITY_MODES}, got {self.visibility!r}")
        if self.depth_tolerance_px <= 0:
            raise ValueError(f"TextureOptions.depth_tolerance_px must be > 0, got {self.depth_tolerance_px!r}")


@dataclass
class TexturedMesh:
    vertices: np.ndarray  # (V, 3) float64 mm, split at UV seams
    faces: np.ndarray  # (F, 3) int
    uv: np.ndarray  # (V, 2) in [0, 1], OpenGL convention (v up)
    texture: np.ndarray  # (size, size, 3) uint8 RGB
    coverage: float  # fraction of used texels that got colour from at least one view
    used: np.ndarray | None = None  # (size, size) bool: texel centre inside a triangle
    seen: np.ndarray | None = None  # (size, size) bool: used and coloured from a view
    source_vertex: np.ndarray | None = None  # (V,) index of the input vertex each vertex was split from
    stats: dict = field(default_factory=dict)  # timings (s) and counts

    def to_trimesh(self) -> "trimesh.Trimesh":
        """A trimesh with the texture as a PBR base colour; ``process=False`` keeps the seam split."""
        import trimesh
        from PIL import Image

        material = trimesh.visual.material.PBRMaterial(
            name="specimen", baseColorTexture=Image.fromarray(np.ascontiguousarray(self.texture)),
            baseColorFactor=[255, 255, 255, 255], metallicFactor=0.0, roughnessFactor=1.0)
        visual = trimesh.visual.TextureVisuals(uv=np.asarray(self.uv, np.float64), material=material)
        return trimesh.Trimesh(vertices=np.asarray(self.vertices, np.float64), faces=np.asarray(self.faces),
                               visual=visual, process=False)


# --------------------------------------------------------------------------- atlas


def _check_mesh(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) < 3:
        raise ValueError(f"vertices must be an (V, 3) array with V >= 3, got shape {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise ValueError(f"faces must be a non-empty (F, 3) array of vertex indices, got shape {f.shape}")
    if not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces must be integer vertex indices, got {f.dtype}")
    if not np.isfinite(v).all():
        raise ValueError("vertices contain NaN or infinite coordinates")
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError(f"faces index vertices outside 0..{len(v) - 1}")
    return v, f.astype(np.int64)


def _unwrap(vertices: np.ndarray, faces: np.ndarray, options: TextureOptions
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """xatlas into one size x size atlas: vertex mapping, faces, uv in texels (x right, y down)."""
    import xatlas

    size = int(options.size)
    tri = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
    if area <= 0:
        raise ValueError("the mesh has no surface area")
    # Charts cover their triangles plus padding and packing slack: about 0.4-0.6 of the atlas is
    # triangles for an insect mesh, less where the padding is a larger part of a small atlas.
    # Start a little below what fits and lower the density until it all fits one atlas.
    fill = max(0.2, 0.45 - 0.1 * options.padding * 256.0 / size)
    tpu = float(np.sqrt(fill * size * size / area))
    pos32 = np.ascontiguousarray(vertices, np.float32)
    idx32 = np.ascontiguousarray(faces, np.uint32)
    for attempt in range(max(1, int(options.fit_tries))):
        atlas = xatlas.Atlas()
        atlas.add_mesh(pos32, idx32)
        pack = xatlas.PackOptions()
        pack.resolution = size
        pack.padding = int(options.padding)
        pack.bilinear = True
        pack.texels_per_unit = tpu
        atlas.generate(xatlas.ChartOptions(), pack)
        if atlas.atlas_count == 1 and atlas.width <= size and atlas.height <= size:
            break
        tpu *= 0.92
    else:
        raise ValueError(f"xatlas could not pack the mesh into one {size} x {size} atlas "
                         f"in {options.fit_tries} tries; raise TextureOptions.size or decimate the mesh")
    vmap, new_faces, uv = atlas[0]
    vmap = vmap.astype(np.int64)
    new_faces = new_faces.astype(np.int64)
    if new_faces.shape != faces.shape or not np.array_equal(vmap[new_faces], faces):
        raise ValueError("xatlas changed the face list (degenerate or duplicate faces?); clean the mesh first")
    uv_px = uv.astype(np.float64) * np.array([atlas.width, atlas.height], np.float64)
    info = {"atlas_texels_per_mm": tpu, "atlas_charts": int(atlas.chart_count),
            "atlas_utilization": float(np.ravel(atlas.utilization)[0]),
            "atlas_tries": attempt + 1}
    return vmap, new_faces, uv_px, info


def unwrap(vertices: np.ndarray, faces: np.ndarray, options: TextureOptions | None = None
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """UV atlas with xatlas: (new_vertices, new_faces, uv), vertices split at seams, uv OpenGL (v up)."""
    options = options or TextureOptions()
    options.validate()
    v, f = _check_mesh(vertices, faces)
    vmap, new_faces, uv_px, _ = _unwrap(v, f, options)
    return v[vmap], new_faces, _texel_to_gl(uv_px, options.size)


def _texel_to_gl(uv_px: np.ndarray, size: int) -> np.ndarray:
    return np.stack([uv_px[:, 0] / size, 1.0 - uv_px[:, 1] / size], axis=1)


# --------------------------------------------------------------------------- rasterisation


def rasterize_atlas(uv_px: np.ndarray, faces: np.ndarray, size: int, batch: int = 4_000_000
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Texels whose centre lies in an atlas triangle.

    ``uv_px``: (V, 2) texel coordinates, x right, y down, texel (r, c) centred at
    (c + 0.5, r + 0.5). Returns flat texel index (r * size + c), face index and
    barycentric coordinates (N, 3), one entry per texel (a texel on an edge
    shared by two triangles belongs to one of them).

    Scanline, vectorised: every (triangle, texel row) pair gets the span of its
    row-centre line inside the triangle, so only texels inside are generated
    (about a third of the bounding-box candidates for atlas triangles).
    """
    tri = np.asarray(uv_px, np.float64)[faces]  # (F, 3, 2)
    a, b, c = (np.ascontiguousarray(tri[:, k]) for k in range(3))
    area2 = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    ys = tri[:, :, 1]
    r0 = np.clip(np.ceil(ys.min(axis=1) - 0.5), 0, size).astype(np.int64)
    r1 = np.clip(np.floor(ys.max(axis=1) - 0.5), -1, size - 1).astype(np.int64)
    h = np.where(np.abs(area2) > 1e-12, np.maximum(r1 - r0 + 1, 0), 0)
    # (triangle, row) pairs and the span of each row inside its triangle.
    fr = np.repeat(np.arange(len(faces)), h)
    if len(fr) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3), np.float32)
    row = np.take(r0, fr) + (np.arange(len(fr)) - np.repeat(np.cumsum(h) - h, h))
    y = row + 0.5
    xl = np.full(len(fr), np.inf)
    xr = np.full(len(fr), -np.inf)
    for p, q in ((a, b), (b, c), (c, a)):
        px, py = np.take(p[:, 0], fr), np.take(p[:, 1], fr)
        qx, qy = np.take(q[:, 0], fr), np.take(q[:, 1], fr)
        lo = np.minimum(py, qy)
        hi = np.maximum(py, qy)
        hit = (y >= lo) & (y <= hi) & (hi > lo)
        with np.errstate(divide="ignore", invalid="ignore"):
            x = px + (y - py) * (qx - px) / (qy - py)
        xl = np.where(hit, np.minimum(xl, x), xl)
        xr = np.where(hit, np.maximum(xr, x), xr)
    c_lo = np.clip(np.ceil(xl - 0.5 - 1e-9), 0, size).astype(np.int64)
    c_hi = np.clip(np.floor(xr - 0.5 + 1e-9), -1, size - 1).astype(np.int64)
    n = np.maximum(c_hi - c_lo + 1, 0)
    out_lin, out_face, out_bary = [], [], []
    csum = np.cumsum(n)
    start = 0
    while start < len(n):
        base = csum[start - 1] if start else 0
        stop = max(int(np.searchsorted(csum, base + batch, side="right")), start + 1)
        nn = n[start:stop]
        pair = np.repeat(np.arange(start, stop), nn)
        start = stop
        if len(pair) == 0:
            continue
        cols = np.take(c_lo, pair) + (np.arange(len(pair)) - np.repeat(np.cumsum(nn) - nn, nn))
        rows = np.take(row, pair)
        f = np.take(fr, pair)
        px = cols + 0.5
        py = rows + 0.5
        ax, ay = np.take(a[:, 0], f), np.take(a[:, 1], f)
        bx, by = np.take(b[:, 0], f), np.take(b[:, 1], f)
        cx, cy = np.take(c[:, 0], f), np.take(c[:, 1], f)
        d = np.take(area2, f)
        l0 = ((bx - px) * (cy - py) - (by - py) * (cx - px)) / d
        l1 = ((cx - px) * (ay - py) - (cy - py) * (ax - px)) / d
        out_lin.append(rows * size + cols)
        out_face.append(f)
        out_bary.append(np.stack([l0, l1, 1.0 - l0 - l1], axis=1).astype(np.float32))
    lin = np.concatenate(out_lin)
    face = np.concatenate(out_face)
    bary = np.concatenate(out_bary)
    owner = np.full(size * size, -1, np.int64)
    owner[lin] = np.arange(len(lin))
    keep = owner[owner >= 0]  # one entry per texel, in texel order
    bary = np.clip(bary[keep], 0.0, 1.0)  # centres on an edge may sit a rounding error outside
    bary /= bary.sum(axis=1, keepdims=True)
    return lin[keep], face[keep], bary


# --------------------------------------------------------------------------- per-view sampling


def _check_views(views: Sequence[TextureView]) -> list[TextureView]:
    views = list(views) if views is not None else []
    if not views:
        raise ValueError("bake_texture: no views given; need at least one TextureView with an image and camera")
    for i, view in enumerate(views):
        label = f"view {i} ({view.name!r})" if view.name else f"view {i}"
        cam = view.camera
        img = np.asarray(view.image)
        if img.ndim != 3 or img.shape[2] != 3:
            raise ValueError(f"{label}: image must be H x W x 3 RGB, got shape {img.shape}")
        if img.dtype != np.uint8:
            raise ValueError(f"{label}: image must be uint8, got {img.dtype}")
        if img.shape[:2] != (cam.height, cam.width):
            raise ValueError(f"{label}: image is {img.shape[1]} x {img.shape[0]} px but its camera is "
                             f"{cam.width} x {cam.height} px; image and camera size must match")
        if view.mask is not None:
            m = np.asarray(view.mask)
            if m.shape != (cam.height, cam.width):
                raise ValueError(f"{label}: mask is {m.shape[1] if m.ndim > 1 else '?'} x {m.shape[0]} px but its "
                                 f"camera is {cam.width} x {cam.height} px; mask and camera size must match")
    return views


def _remap(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples of img at pixel-index coordinates (x, y), any count (cv2 maps stay < 32767)."""
    n = len(x)
    if n == 0:
        return np.zeros((0,) + img.shape[2:], img.dtype)
    cols = 4096
    rows = -(-n // cols)
    mx = np.zeros(rows * cols, np.float32)
    my = np.zeros(rows * cols, np.float32)
    mx[:n] = x
    my[:n] = y
    out = cv2.remap(img, mx.reshape(rows, cols), my.reshape(rows, cols), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.reshape((rows * cols,) + img.shape[2:])[:n]


class _Sampler:
    """Per-texel geometry and the ray caster shared by all views."""

    def __init__(self, vertices, faces, face_normals, texel_face, points, fnormals, snormals, options):
        import trimesh

        self.mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
        self.embree = bool(getattr(trimesh.ray, "has_embree", False)) and "embree" in type(self.mesh.ray).__module__
        if not self.embree:
            log.warning("trimesh ray casting without Embree (install embreex): texture baking will be slow")
        self.vertices = vertices
        self.faces = faces
        self.face_normals = face_normals
        self.texel_face = texel_face  # (N,) input face of each texel
        self.P = points  # (N, 3) float64
        self.P32 = points.astype(np.float32)
        self.nf = fnormals  # (N, 3) float32 geometric normals
        self.ns = snormals  # (N, 3) float32 interpolated normals
        self.options = options
        diag = float(np.linalg.norm(vertices.max(0) - vertices.min(0)))
        self.eps = options.ray_offset_mm if options.ray_offset_mm is not None else 1e-4 * diag
        self.rays = 0
        self.ray_seconds = 0.0
        self.depth_seconds = 0.0

    def _occluded(self, idx: np.ndarray, center: np.ndarray) -> np.ndarray:
        if len(idx) == 0:
            return np.zeros(0, bool)
        p = self.P[idx]
        d = center[None, :] - p
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        o = p + self.eps * np.take(self.nf, idx, axis=0).astype(np.float64)
        t = time.perf_counter()
        hit = self.mesh.ray.intersects_any(o, d)
        self.ray_seconds += time.perf_counter() - t
        self.rays += len(idx)
        return np.asarray(hit, bool)

    def _depth_map(self, cam: PinholeCamera, mask: np.ndarray | None) -> np.ndarray:
        """Camera depth of the first surface at every pixel centre that may matter (inf elsewhere)."""
        H, W = cam.height, cam.width
        uv, z = cam.project(self.vertices)
        front = z > 0
        depth = np.full((H, W), np.inf, np.float32)
        if not front.any():
            return depth
        lo = np.floor(uv[front].min(0)).astype(int) - 2
        hi = np.ceil(uv[front].max(0)).astype(int) + 2
        c0, r0 = max(lo[0], 0), max(lo[1], 0)
        c1, r1 = min(hi[0], W), min(hi[1], H)
        if c1 <= c0 or r1 <= r0:
            return depth
        want = np.zeros((H, W), bool)
        want[r0:r1, c0:c1] = True
        if mask is not None:
            want &= cv2.dilate(mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        rows, cols = np.nonzero(want)
        if len(rows) == 0:
            return depth
        dirs = cam.pixel_rays(rows.astype(np.float64), cols.astype(np.float64))
        origins = np.broadcast_to(cam.center, dirs.shape)
        t = time.perf_counter()
        tri = np.asarray(self.mesh.ray.intersects_first(origins, dirs))
        self.ray_seconds += time.perf_counter() - t
        self.rays += len(rows)
        hit = tri >= 0
        # Ray parameter at the hit triangle's plane, then camera z.
        n = self.face_normals[tri[hit]]
        v0 = self.vertices[self.faces[tri[hit], 0]]
        d = dirs[hit]
        s = np.einsum("ij,ij->i", n, v0 - cam.center) / np.einsum("ij,ij->i", n, d)
        pts = cam.center + d * s[:, None]
        depth[rows[hit], cols[hit]] = (pts @ cam.R[2] + cam.t[2]).astype(np.float32)
        return depth

    def sample(self, view: TextureView) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
        """Texel indices, weights and colours of the texels this view sees."""
        o = self.options
        cam = view.camera
        H, W = cam.height, cam.width
        C = cam.center
        # Faces that may face the camera (cheap, per face), then the exact test per texel.
        dv = C[None, :] - self.vertices
        dv /= np.maximum(np.linalg.norm(dv, axis=1, keepdims=True), 1e-12)
        fcos = np.max([np.einsum("ij,ij->i", self.face_normals, dv[self.faces[:, k]]) for k in range(3)], axis=0)
        idx = np.flatnonzero((fcos > o.min_cos - 0.01)[self.texel_face])
        d = C.astype(np.float32)[None, :] - np.take(self.P32, idx, axis=0)
        dist = np.sqrt(np.einsum("ij,ij->i", d, d))
        cosf = np.einsum("ij,ij->i", np.take(self.nf, idx, axis=0), d) / np.maximum(dist, 1e-12)
        idx = idx[cosf > o.min_cos]
        del d, dist, cosf
        info = {"facing": len(idx)}
        pc = np.take(self.P32, idx, axis=0) @ cam.R.T.astype(np.float32) + cam.t.astype(np.float32)
        z = pc[:, 2]
        zs = np.where(z > 0, z, 1.0)
        u = pc[:, 0] / zs * cam.K[0, 0] + cam.K[0, 2]
        v = pc[:, 1] / zs * cam.K[1, 1] + cam.K[1, 2]
        ok = (z > 0) & (u >= 0.5) & (u <= W - 0.5) & (v >= 0.5) & (v <= H - 0.5)
        idx, z, u, v = idx[ok], z[ok], u[ok], v[ok]
        mask_w = np.ones(len(idx), np.float32)
        mask = None
        if view.mask is not None:
            mask = np.asarray(view.mask).astype(bool)
            dt = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 3)
            dts = _remap(dt, u - 0.5, v - 0.5)
            ok = dts >= o.mask_margin_px
            idx, z, u, v, dts = idx[ok], z[ok], u[ok], v[ok], dts[ok]
            mask_w = np.clip((dts - o.mask_margin_px) / o.mask_ramp_px, 0.02, 1.0).astype(np.float32)
        info["in_mask"] = len(idx)
        if o.visibility == "rays":
            vis = ~self._occluded(idx, cam.center)
            info["rays"] = len(idx)
        else:
            t_depth = time.perf_counter()
            depth = self._depth_map(cam, mask).ravel()
            self.depth_seconds += time.perf_counter() - t_depth
            # The four depth samples around the texel's projection: if they lie on one plane
            # (d00 + d11 == d01 + d10), the bilinear depth is the surface's there, and the
            # texel is visible when it is not behind it; otherwise (depth edges, silhouettes,
            # steep or unsampled pixels) its own ray decides.
            x = (u - 0.5).astype(np.float32)
            y = (v - 0.5).astype(np.float32)
            x0 = np.clip(x.astype(np.int32), 0, W - 2)
            y0 = np.clip(y.astype(np.int32), 0, H - 2)
            fx = np.clip(x - x0, 0, 1)
            fy = np.clip(y - y0, 0, 1)
            li = y0 * W + x0
            d00, d01, d10, d11 = depth[li], depth[li + 1], depth[li + W], depth[li + (W + 1)]
            zf = z.astype(np.float32)
            tol = zf * np.float32(o.depth_tolerance_px / cam.K[0, 0]) + np.float32(2.0 * self.eps)
            with np.errstate(invalid="ignore"):
                top = d00 + fx * (d01 - d00)
                bot = d10 + fx * (d11 - d10)
                interp = top + fy * (bot - top)
                planar = np.abs(d00 + d11 - d01 - d10) <= tol  # inf - inf is NaN: not planar
                vis = planar & (zf <= interp + tol)
            amb = np.flatnonzero(~planar)
            vis[amb] = ~self._occluded(idx[amb], cam.center)
            info["rays"] = len(amb)
        idx, z, u, v, mask_w = idx[vis], z[vis], u[vis], v[vis], mask_w[vis]
        info["visible"] = len(idx)
        d = C.astype(np.float32)[None, :] - np.take(self.P32, idx, axis=0)
        dist = np.maximum(np.sqrt(np.einsum("ij,ij->i", d, d)), 1e-12)
        cos = np.einsum("ij,ij->i", np.take(self.ns, idx, axis=0), d) / dist
        cos = np.clip(cos, 1e-3, 1.0)
        density = (float(cam.K[0, 0]) / z) ** 2
        weight = (cos ** o.angle_power * density * mask_w).astype(np.float32)
        weight = np.maximum(weight, np.float32(1e-30))
        colour = _remap(np.ascontiguousarray(view.image), u - 0.5, v - 0.5)
        return idx, weight, colour, info


# --------------------------------------------------------------------------- filling


def _vertex_normals(vertices: np.ndarray, faces: np.ndarray, face_normals: np.ndarray, area2: np.ndarray) -> np.ndarray:
    vn = np.zeros_like(vertices)
    wn = face_normals * area2[:, None]
    for k in range(3):
        for ax in range(3):
            vn[:, ax] += np.bincount(faces[:, k], weights=wn[:, ax], minlength=len(vertices))
    return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)


def _diffuse_vertex_colours(n_vertices: int, faces: np.ndarray, vid: np.ndarray, bary: np.ndarray,
                            colour: np.ndarray) -> np.ndarray:
    """Vertex colours from coloured texels, harmonic over the mesh graph where no texel reached."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import spsolve

    acc = np.zeros((n_vertices, 3))
    wsum = np.bincount(vid.ravel(), weights=bary.ravel().astype(np.float64), minlength=n_vertices)
    for ch in range(3):
        acc[:, ch] = np.bincount(vid.ravel(), weights=(bary * colour[:, ch:ch + 1]).ravel().astype(np.float64),
                                 minlength=n_vertices)
    known = wsum > 1e-6
    vc = np.zeros((n_vertices, 3))
    if not known.any():
        vc[:] = 127.0
        return vc
    vc[known] = acc[known] / wsum[known, None]
    unknown = np.flatnonzero(~known)
    if len(unknown) == 0:
        return vc
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    A = sp.coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])),
                      shape=(n_vertices, n_vertices)).tocsr()
    deg = np.asarray(A.sum(axis=1)).ravel()
    lam = 1e-6  # pulls components that no view reached towards the mean colour
    Auu = A[unknown][:, unknown]
    Auk = A[unknown][:, np.flatnonzero(known)]
    L = sp.diags(deg[unknown] + lam) - Auu
    mean = vc[known].mean(axis=0)
    rhs = Auk @ vc[known] + lam * mean[None, :]
    sol = spsolve(L.tocsc(), rhs)
    vc[unknown] = np.asarray(sol).reshape(len(unknown), 3)
    return vc


def _dilate(tex: np.ndarray, filled: np.ndarray, steps: int) -> np.ndarray:
    """Give every texel within `steps` texels of a filled one the colour of the nearest filled texel."""
    if steps <= 0 or filled.all() or not filled.any():
        return filled.copy()
    dist, lab = cv2.distanceTransformWithLabels((~filled).astype(np.uint8), cv2.DIST_L2, 5,
                                                labelType=cv2.DIST_LABEL_PIXEL)
    src = np.flatnonzero(filled.ravel())
    lut = np.zeros(int(lab.max()) + 1, np.int64)
    lut[lab.ravel()[src]] = src
    grow = (~filled) & (dist <= steps + 0.5)
    flat = tex.reshape(-1, 3)
    gi = np.flatnonzero(grow.ravel())
    flat[gi] = flat[lut[lab.ravel()[gi]]]
    return filled | grow


def _push_pull(tex: np.ndarray, filled: np.ndarray) -> None:
    """Fill every unfilled texel from a coarse-to-fine pyramid of the filled ones (in place)."""
    if filled.all() or not filled.any():
        return
    w = filled.astype(np.float32)
    levels = [(tex * w[:, :, None], w)]
    while max(levels[-1][1].shape) > 1:
        c, ww = levels[-1]
        h2, w2 = max(1, (ww.shape[0] + 1) // 2), max(1, (ww.shape[1] + 1) // 2)
        levels.append((cv2.resize(c, (w2, h2), interpolation=cv2.INTER_AREA),
                       cv2.resize(ww, (w2, h2), interpolation=cv2.INTER_AREA)))
    c, ww = levels[-1]
    col = c / np.maximum(ww, 1e-12)[:, :, None]
    for c, ww in reversed(levels[1:-1]):
        up = cv2.resize(col, (ww.shape[1], ww.shape[0]), interpolation=cv2.INTER_LINEAR)
        has = ww > 1e-6
        col = np.where(has[:, :, None], c / np.maximum(ww, 1e-12)[:, :, None], up)
    up = cv2.resize(col, (filled.shape[1], filled.shape[0]), interpolation=cv2.INTER_LINEAR)
    tex[~filled] = up[~filled]


# --------------------------------------------------------------------------- baking


def bake_texture(vertices: np.ndarray, faces: np.ndarray, views: Sequence[TextureView],
                 options: TextureOptions | None = None) -> TexturedMesh:
    """Unwrap the mesh and bake a blended texture from the views (see the module docstring)."""
    options = options or TextureOptions()
    options.validate()
    views = _check_views(views)
    v, f = _check_mesh(vertices, faces)
    size = int(options.size)
    K = int(options.views_per_texel)
    stats: dict = {"faces": len(f), "views": len(views), "size": size}
    t_all = time.perf_counter()
    cpu_all = time.process_time()

    t = time.perf_counter()
    vmap, new_faces, uv_px, info = _unwrap(v, f, options)
    stats.update(info)
    stats["unwrap_s"] = time.perf_counter() - t

    # Geometry on the input mesh (normals do not split at seams).
    tri = v[f]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area2 = np.linalg.norm(cross, axis=1)
    fn = cross / np.maximum(area2, 1e-300)[:, None]
    signed_volume = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0
    if signed_volume < 0:  # inward-facing winding: use outward normals internally
        fn = -fn
        stats["flipped_normals"] = True
    vn = _vertex_normals(v, f, fn, area2)

    t = time.perf_counter()
    lin, face, bary = rasterize_atlas(uv_px, new_faces, size)
    if len(lin) == 0:
        raise ValueError("the atlas has no texels inside triangles; raise TextureOptions.size")
    src = f[face]  # (N, 3) input vertex ids of each texel's triangle
    b64 = bary.astype(np.float64)
    P = np.einsum("nk,nkj->nj", b64, v[src])
    ns = np.einsum("nk,nkj->nj", b64, vn[src])
    ns /= np.maximum(np.linalg.norm(ns, axis=1, keepdims=True), 1e-12)
    stats["used_texels"] = len(lin)
    stats["rasterize_s"] = time.perf_counter() - t

    t = time.perf_counter()
    sampler = _Sampler(v, f, fn, face, P, fn[face].astype(np.float32), ns.astype(np.float32), options)
    stats["embree"] = sampler.embree
    N = len(lin)
    top_w = np.zeros((N, K + 1), np.float32)  # the best K + 1 weights per texel, unordered
    top_c = np.zeros((N, K + 1, 3), np.uint8)
    per_view = []
    for view in views:
        idx, w, col, vinfo = sampler.sample(view)
        cur = np.take(top_w, idx, axis=0)
        slot = np.argmin(cur, axis=1)
        better = w > cur[np.arange(len(idx)), slot]
        i, s = idx[better], slot[better]
        top_w[i, s] = w[better]
        top_c[i, s] = col[better]
        vinfo["name"] = view.name
        per_view.append(vinfo)
    stats["views_s"] = time.perf_counter() - t
    stats["rays"] = sampler.rays
    stats["ray_s"] = sampler.ray_seconds
    stats["depth_map_s"] = sampler.depth_seconds
    stats["per_view"] = per_view

    t = time.perf_counter()
    wmax = top_w.max(axis=1)
    seen = wmax > 0
    # Subtract the (K+1)-th best weight: a view drops out of the blend with weight zero.
    w_eff = top_w - top_w.min(axis=1, keepdims=True)
    flat = w_eff.sum(axis=1) <= 1e-6 * wmax
    w_eff[flat] = top_w[flat]
    wsum = w_eff.sum(axis=1)
    colour = np.einsum("nk,nkc->nc", w_eff, top_c.astype(np.float32))
    colour[seen] /= wsum[seen, None]
    del top_w, top_c, w_eff
    unseen = np.flatnonzero(~seen)
    if len(unseen):
        s_idx = np.flatnonzero(seen)
        vc = _diffuse_vertex_colours(len(v), f, src[s_idx], bary[s_idx], colour[s_idx])
        colour[unseen] = np.einsum("nk,nkj->nj", b64[unseen], vc[src[unseen]]).astype(np.float32)
    tex = np.zeros((size * size, 3), np.float32)
    tex[lin] = colour
    tex = tex.reshape(size, size, 3)
    used = np.zeros(size * size, bool)
    used[lin] = True
    used = used.reshape(size, size)
    seen_img = np.zeros(size * size, bool)
    seen_img[lin[seen]] = True
    filled = _dilate(tex, used, int(options.padding))
    _push_pull(tex, filled)
    texture = np.clip(np.rint(tex), 0, 255).astype(np.uint8)
    stats["fill_s"] = time.perf_counter() - t
    stats["total_s"] = time.perf_counter() - t_all
    stats["cpu_s"] = time.process_time() - cpu_all
    coverage = float(seen.mean())
    stats["coverage"] = coverage
    log.info("texture: %d faces, %d views, %d x %d atlas, coverage %.3f, %.1f s (atlas %.1f, views %.1f)",
             len(f), len(views), size, size, coverage, stats["total_s"], stats["unwrap_s"], stats["views_s"])
    return TexturedMesh(vertices=v[vmap], faces=new_faces, uv=_texel_to_gl(uv_px, size), texture=texture,
                        coverage=coverage, used=used, seen=seen_img.reshape(size, size), source_vertex=vmap,
                        stats=stats)


def sample_texture(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear texture colours (N, 3) float32 at OpenGL uv (v up), as a renderer looks them up."""
    size_h, size_w = texture.shape[:2]
    uv = np.asarray(uv, np.float64)
    x = uv[:, 0] * size_w - 0.5
    y = (1.0 - uv[:, 1]) * size_h - 0.5
    return _remap(np.ascontiguousarray(texture).astype(np.float32), x, y)


# --------------------------------------------------------------------------- files


def _atomic_write(path: Path, data: bytes) -> Path:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def _obj_text(mesh: TexturedMesh, name: str) -> str:
    import io

    buf = io.StringIO()
    buf.write("# scant textured specimen model; units: millimetres (specimen frame)\n")
    buf.write(f"mtllib {name}.mtl\no {name}\n")
    np.savetxt(buf, np.asarray(mesh.vertices, np.float64), fmt="v %.6f %.6f %.6f")
    np.savetxt(buf, np.asarray(mesh.uv, np.float64), fmt="vt %.7f %.7f")
    buf.write(f"usemtl {name}\ns off\n")
    fi = np.asarray(mesh.faces, np.int64) + 1
    np.savetxt(buf, np.repeat(fi, 2, axis=1), fmt="f %d/%d %d/%d %d/%d")
    return buf.getvalue()


def _mtl_text(name: str) -> str:
    return (f"# scant textured specimen model\nnewmtl {name}\nKa 1.000 1.000 1.000\nKd 1.000 1.000 1.000\n"
            f"Ks 0.000 0.000 0.000\nd 1.0\nillum 1\nmap_Kd {name}.png\n")


def _ply_bytes(mesh: TexturedMesh) -> bytes:
    """Binary PLY with vertex colours from the texture; seam-split vertices merged back where known."""
    colours = sample_texture(mesh.texture, mesh.uv)
    verts = np.asarray(mesh.vertices, np.float64)
    faces = np.asarray(mesh.faces, np.int64)
    if mesh.source_vertex is not None and len(mesh.source_vertex) == len(verts):
        uniq, inv = np.unique(mesh.source_vertex, return_inverse=True)
        count = np.bincount(inv, minlength=len(uniq)).astype(np.float64)
        merged = np.stack([np.bincount(inv, weights=colours[:, ch], minlength=len(uniq)) for ch in range(3)], 1)
        colours = merged / count[:, None]
        first = np.full(len(uniq), -1, np.int64)
        first[inv[::-1]] = np.arange(len(inv))[::-1]
        verts = verts[first]
        faces = inv[faces]
    vdt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    va = np.empty(len(verts), vdt)
    va["x"], va["y"], va["z"] = verts[:, 0], verts[:, 1], verts[:, 2]
    rgb = np.clip(np.rint(colours), 0, 255).astype(np.uint8)
    va["red"], va["green"], va["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    fdt = np.dtype([("n", "u1"), ("v", "<i4", (3,))])
    fa = np.empty(len(faces), fdt)
    fa["n"] = 3
    fa["v"] = faces
    header = ("ply\nformat binary_little_endian 1.0\ncomment scant textured specimen model\n"
              "comment units: millimetres (specimen frame)\n"
              f"element vertex {len(va)}\nproperty float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\n"
              f"element face {len(fa)}\nproperty list uchar int vertex_indices\nend_header\n")
    return header.encode("ascii") + va.tobytes() + fa.tobytes()


# glTF is Y-up; the scan's frame is Z-up (the pin along +Z). Turning the GLB by -90 deg about X
# makes viewers (and Blender's glTF importer, which turns it back) show the specimen upright.
Z_UP_TO_GLTF = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0], [0, -1.0, 0, 0], [0, 0, 0, 1.0]])


def write_model(mesh: TexturedMesh, folder: Path, name: str = "specimen") -> dict[str, Path]:
    """Write <name>.glb (texture embedded), .obj + .mtl + .png, and .ply (vertex colours).

    Units are millimetres (glTF readers assume metres: scale by 0.001 on import
    if a viewer needs true size). The OBJ and PLY are in the scan's Z-up frame;
    the GLB in glTF's Y-up one (``Z_UP_TO_GLTF``), so each format's readers see
    the specimen upright. Every file is written to a temporary name and
    renamed, the texture before the material and the material before the OBJ,
    so a crash never leaves a half file or an OBJ that points at nothing.
    """
    if not name or any(ch in name for ch in "/\\\0") or name.startswith("."):
        raise ValueError(f"model name {name!r} must be a plain file stem (no path separators, no leading dot)")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    tex = np.ascontiguousarray(mesh.texture)
    if tex.ndim != 3 or tex.shape[2] != 3 or tex.dtype != np.uint8:
        raise ValueError(f"texture must be an H x W x 3 uint8 image, got {tex.shape} {tex.dtype}")
    ok, png = cv2.imencode(".png", cv2.cvtColor(tex, cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError("could not encode the texture as PNG")
    out = {
        "png": folder / f"{name}.png",
        "mtl": folder / f"{name}.mtl",
        "obj": folder / f"{name}.obj",
        "glb": folder / f"{name}.glb",
        "ply": folder / f"{name}.ply",
    }
    _atomic_write(out["png"], png.tobytes())
    _atomic_write(out["mtl"], _mtl_text(name).encode("utf-8"))
    _atomic_write(out["obj"], _obj_text(mesh, name).encode("utf-8"))
    glb = mesh.to_trimesh()
    glb.apply_transform(Z_UP_TO_GLTF)
    _atomic_write(out["glb"], glb.export(file_type="glb"))
    _atomic_write(out["ply"], _ply_bytes(mesh))
    return out
