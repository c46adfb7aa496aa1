"""The texture atlas: mesh checks, the xatlas unwrap into one ``size`` x ``size`` atlas (texel
density from the surface area, lowered until everything fits; vertices split at chart seams), and
the vectorised scanline rasteriser that gives every texel inside an atlas triangle its triangle and
barycentric coordinates."""

from __future__ import annotations

import logging

import numpy as np

from .texture_types import TextureOptions

log = logging.getLogger(__name__)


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
    tries = max(1, int(options.fit_tries))
    for attempt in range(tries):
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
        # Each try packs 0.92^2 of the area; n atlases need at least ln(n) / ln(1 / 0.8464) more tries
        # (more: the charts' padding does not shrink). When even that is more than the tries left, the
        # rest would only cost time (the ideal-gimbal 72-view model spent 19 minutes in 8 of them).
        if np.log(max(atlas.atlas_count, 1)) / -np.log(0.92 ** 2) > tries - attempt - 1:
            return _grid_unwrap(faces, size, f"xatlas needed {atlas.atlas_count} atlases of {size} x {size} "
                                             f"(try {attempt + 1} of {tries}): too many to fit one in the tries left")
        tpu *= 0.92
    else:
        return _grid_unwrap(faces, size, f"xatlas could not pack the mesh into one {size} x {size} atlas "
                                         f"in {options.fit_tries} tries")
    vmap, new_faces, uv = atlas[0]
    vmap = vmap.astype(np.int64)
    new_faces = new_faces.astype(np.int64)
    if new_faces.shape != faces.shape or not np.array_equal(vmap[new_faces], faces):
        return _grid_unwrap(faces, size, "xatlas changed the face list (degenerate or duplicate faces)")
    uv_px = uv.astype(np.float64) * np.array([atlas.width, atlas.height], np.float64)
    info = {"atlas": "xatlas", "atlas_texels_per_mm": tpu, "atlas_charts": int(atlas.chart_count),
            "atlas_utilization": float(np.ravel(atlas.utilization)[0]),
            "atlas_tries": attempt + 1}
    return vmap, new_faces, uv_px, info


def _grid_unwrap(faces: np.ndarray, size: int, reason: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """The atlas when xatlas fails (a badly broken mesh: slivers, fins, pinched fans): every face
    its own right triangle, two to a square cell of one grid over the atlas, so the model is still
    written with a texture (coarser, seams at every edge) instead of the reconstruction failing at
    its last step with the geometry lost."""
    n_faces = len(faces)
    cells = int(np.ceil(np.sqrt((n_faces + 1) // 2)))
    s = size / cells  # texels per cell side
    if s < 4.0:
        raise ValueError(f"{reason}, and {n_faces} faces leave {s:.1f} texels per cell of the fallback "
                         f"grid atlas; raise TextureOptions.size or decimate the mesh")
    log.warning("%s: every face gets its own cell of a grid atlas (%.1f texels per cell)", reason, s)
    m, g = 0.5, 1.0  # margin from the cell's edges and the gap between its two triangles, texels
    lo, hi = m, s - m
    first = np.array([[lo, lo], [hi - g, lo], [lo, hi - g]])
    second = np.array([[hi, lo + g], [hi, hi], [lo + g, hi]])
    k = np.arange(n_faces)
    cell = k // 2
    origin = np.stack([(cell % cells) * s, (cell // cells) * s], axis=1)  # x, y of the cell's corner
    corner = np.where((k % 2 == 0)[:, None, None], first[None], second[None])
    uv_px = (origin[:, None, :] + corner).reshape(-1, 2)
    info = {"atlas": "grid", "atlas_fallback": reason, "atlas_texels_per_cell": round(s, 2),
            "atlas_charts": n_faces, "atlas_tries": 0}
    return faces.reshape(-1).astype(np.int64), np.arange(3 * n_faces, dtype=np.int64).reshape(-1, 3), uv_px, info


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
