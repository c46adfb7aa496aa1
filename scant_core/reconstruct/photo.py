"""Photo-consistency refinement of the visual hull: what silhouettes cannot see.

A visual hull is right where it touches a silhouette rim and too fat in every
concavity no silhouette reveals (between a femur and the thorax, under the
body). There, the surface the images agree on lies *inside* the hull. Each
vertex searches along its inward normal: at every candidate depth a small
patch on the tangent plane (a few pixels across in the best view) is projected
into the views that see the vertex, and the mean normalised cross-correlation
of the other views with the best-facing one scores the depth. Confident
depths become displacements; a confidence-weighted smoothing of the
displacement field over the mesh fills in the rest, so weak texture does not
tear the surface. A few rounds, each with visibility recomputed on the moved
mesh (Embree ray casts through trimesh), follow concavities deeper than one
search range.

This is a plane sweep per vertex (PMVS- and Furukawa-style photo-consistency
on a surface prior), not a dense MVS: it needs the hull's topology to be right,
which the scanner's many silhouettes make the rule.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from ..geometry import PinholeCamera
from .hull import sample_bilinear


@dataclass
class PhotoOptions:
    rounds: int = 4
    search_mm: float | None = None  # inward search per round; None: 4 % of the bounding-box diagonal
    outward_mm: float | None = None  # outward allowance (the hull is fattened by mask dilation); None: 1 voxel-ish
    steps: int = 25  # candidate depths per round
    patch: int = 5  # patch side in samples
    patch_px: float = 1.5  # sample spacing in the reference view, pixels
    views_per_vertex: int = 4  # reference + up to 3 others (measured: 3-5 score alike, fewer is faster)
    # A depth scores the mean NCC of the best ``best_of`` other views with the reference (0: all of
    # them). In a narrow gap (under a wing) some of the views that see the fat surface do not see the
    # floor behind it, and their mismatch would veto the others' agreement.
    best_of: int = 0
    min_cos: float = 0.3  # views more oblique than this do not vote
    min_ncc: float = 0.5  # best mean NCC a depth needs to count
    min_margin: float = 0.15  # ... and how far it must stand above the score at the current surface
    smoothing_iterations: int = 30
    # Of the hull's thickness along the inward normal (measured on 72 and 24 views: 0.45 and four rounds
    # beat 0.4 and three, F 0.795 -> 0.799 and volume +3.2 -> +2.2 % at 72 views)
    max_thickness_fraction: float = 0.45
    chunk: int = 2048  # vertices per vectorised batch


@dataclass
class PhotoResult:
    vertices: np.ndarray
    faces: np.ndarray
    rounds: list[dict] = field(default_factory=list)
    seconds: float = 0.0


@dataclass
class PhotoView:
    camera: PinholeCamera
    grey: np.ndarray  # float32, 0..1
    mask: np.ndarray | None = None


def _tangents(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.where(np.abs(n[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    t1 = np.cross(n, a)
    t1 /= np.maximum(np.linalg.norm(t1, axis=1, keepdims=True), 1e-12)  # zero normals: unusable anyway
    return t1, np.cross(n, t1)


def _project(cam: PinholeCamera, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    pc = pts @ cam.R.T + cam.t
    z = pc[..., 2]
    u = pc[..., 0] / z * cam.K[0, 0] + cam.K[0, 2] - 0.5  # pixel-index coordinates
    v = pc[..., 1] / z * cam.K[1, 1] + cam.K[1, 2] - 0.5
    return u, v, z


def _visibility(mesh, verts: np.ndarray, normals: np.ndarray, views: Sequence[PhotoView], min_cos: float,
                eps: float) -> np.ndarray:
    """cos(view angle) per vertex and view, 0 where the view does not see the vertex."""
    n, m = len(verts), len(views)
    cos = np.zeros((n, m), np.float32)
    for j, view in enumerate(views):
        c = view.camera
        d = c.center[None] - verts
        dist = np.linalg.norm(d, axis=1)
        d /= dist[:, None]
        cj = np.einsum("ij,ij->i", d, normals)
        u, v, _ = _project(c, verts)
        ok = (cj > min_cos) & (u >= 2) & (v >= 2) & (u < c.width - 3) & (v < c.height - 3)
        if view.mask is not None and ok.any():
            ui, vi = np.round(u[ok]).astype(int), np.round(v[ok]).astype(int)
            inside = view.mask[vi, ui]
            idx = np.flatnonzero(ok)
            ok[idx[~inside]] = False
        idx = np.flatnonzero(ok)
        if len(idx):
            occluded = mesh.ray.intersects_any(verts[idx] + normals[idx] * eps, d[idx])
            ok[idx[occluded]] = False
        cos[ok, j] = cj[ok]
    return cos


def _ncc(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """NCC over the last axis; NaN where either patch is flat."""
    a = a - a.mean(-1, keepdims=True)
    b = b - b.mean(-1, keepdims=True)
    den = np.sqrt((a * a).sum(-1) * (b * b).sum(-1))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 1e-8, (a * b).sum(-1) / den, np.nan)


def _combine(scores: np.ndarray, best_of: int = 0) -> np.ndarray:
    """(n, others, depths) NCC to (n, depths): the mean over the views that saw a textured patch, or
    over the best ``best_of`` of them at each depth; -1 where none did."""
    if best_of and scores.shape[1] > best_of:
        top = -np.sort(np.where(np.isnan(scores), np.inf, -scores), axis=1)[:, :best_of]  # NaN last
        scores = np.where(np.isinf(top), np.nan, top)
    n_ok = np.sum(~np.isnan(scores), axis=1)
    return np.where(n_ok > 0, np.nansum(scores, axis=1) / np.maximum(n_ok, 1), -1.0)


def _smooth_field(values: np.ndarray, weights: np.ndarray, neighbours, iterations: int) -> np.ndarray:
    """Confidence-weighted diffusion of a per-vertex field over the mesh graph."""
    import scipy.sparse as sp

    n = len(values)
    rows = np.repeat(np.arange(n), [len(x) for x in neighbours])
    cols = np.concatenate([np.asarray(x, int) for x in neighbours]) if n else np.zeros(0, int)
    A = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    deg = np.maximum(np.asarray(A.sum(1)).ravel(), 1)
    f = values.copy()
    w = np.clip(weights, 0, 1)
    for _ in range(iterations):
        avg = (A @ f) / deg
        f = w * values + (1 - w) * avg
    return f


def refine_surface(vertices: np.ndarray, faces: np.ndarray, views: Sequence[PhotoView],
                   options: PhotoOptions | None = None) -> PhotoResult:
    """Move hull vertices inward to where the views agree (see the module docstring)."""
    import trimesh

    opt = options or PhotoOptions()
    t0 = time.perf_counter()
    verts = np.asarray(vertices, np.float64).copy()
    faces = np.asarray(faces, np.int64)
    diag = float(np.linalg.norm(verts.max(0) - verts.min(0)))
    search = opt.search_mm if opt.search_mm is not None else 0.04 * diag
    rounds = []
    half = (opt.patch - 1) / 2.0
    grid = (np.arange(opt.patch) - half)
    ga, gb = [g.ravel() for g in np.meshgrid(grid, grid, indexing="ij")]
    for rnd in range(opt.rounds):
        mesh = trimesh.Trimesh(verts, faces, process=False)
        normals = np.asarray(mesh.vertex_normals)
        edge = float(np.mean(mesh.edges_unique_length))
        outward = opt.outward_mm if opt.outward_mm is not None else edge
        cos = _visibility(mesh, verts, normals, views, opt.min_cos, eps=0.5 * edge)
        order = np.argsort(-cos, axis=1)[:, :opt.views_per_vertex]
        chosen_cos = np.take_along_axis(cos, order, 1)
        # A reference and at least one other view, and a normal (isolated vertices have none).
        usable = (chosen_cos[:, 1] > 0) & (np.linalg.norm(normals, axis=1) > 0.5)
        depths = np.linspace(-outward, search, opt.steps)  # positive = inward
        # Never move a vertex past half the hull's own thickness there (legs, wings would fold).
        thick = np.full(len(verts), search)
        loc, ray_idx, _ = mesh.ray.intersects_location(verts - normals * (0.05 * edge), -normals, multiple_hits=False)
        thick[ray_idx] = np.minimum(np.linalg.norm(loc - verts[ray_idx], axis=1), search)
        cap = opt.max_thickness_fraction * thick
        t1, t2 = _tangents(normals)
        best_d = np.zeros(len(verts))
        conf = np.zeros(len(verts))
        for s in range(0, len(verts), opt.chunk):
            idx = np.arange(s, min(s + opt.chunk, len(verts)))
            idx = idx[usable[idx]]
            if not len(idx):
                continue
            ref_view = order[idx, 0]
            # Patch spacing: patch_px pixels of the reference view at the vertex's depth.
            spacing = np.empty(len(idx))
            for j in np.unique(ref_view):
                sel = ref_view == j
                _, _, z = _project(views[j].camera, verts[idx[sel]])
                spacing[sel] = opt.patch_px * z / views[j].camera.K[0, 0]
            # (vertices, depths, patch samples, 3)
            centre = verts[idx, None, :] - depths[None, :, None] * normals[idx, None, :]
            offs = (ga[None, :, None] * t1[idx, None, :] + gb[None, :, None] * t2[idx, None, :]) * spacing[:, None, None]
            pts = centre[:, :, None, :] + offs[:, None, :, :]
            samples = np.full((len(idx), opt.views_per_vertex, len(depths), len(ga)), np.nan, np.float32)
            for k in range(opt.views_per_vertex):
                vk = order[idx, k]
                valid_k = chosen_cos[idx, k] > 0
                for j in np.unique(vk[valid_k]):
                    sel = np.flatnonzero(valid_k & (vk == j))
                    u, v, _ = _project(views[j].camera, pts[sel])
                    samples[sel, k] = sample_bilinear(views[j].grey, u.ravel(), v.ravel()).reshape(u.shape)
            scores = _ncc(samples[:, :1], samples[:, 1:])  # (n, K-1, depths)
            score = _combine(scores, opt.best_of)
            j_best = np.argmax(score, axis=1)
            s_best = score[np.arange(len(idx)), j_best]
            j_zero = int(np.argmin(np.abs(depths)))
            s_zero = score[:, j_zero]
            good = (s_best >= opt.min_ncc) & ((s_best - s_zero >= opt.min_margin) | (j_best == j_zero))
            good &= depths[j_best] <= cap[idx]
            best_d[idx[good]] = depths[j_best[good]]
            conf[idx[good]] = np.clip((s_best[good] - 0.3) / 0.5, 0, 1)
        # Rims seen edge-on are already right; unknown vertices keep the neighbours' moves.
        field_ = _smooth_field(best_d, conf, mesh.vertex_neighbors, opt.smoothing_iterations)
        field_ = np.clip(field_, -outward, np.minimum(search, cap))
        verts = verts - field_[:, None] * normals
        rounds.append({"round": rnd + 1, "vertices": len(verts), "usable": int(usable.sum()),
                       "confident": int((conf > 0).sum()), "moved_inward_mm_p90": float(np.percentile(field_, 90)),
                       "mean_move_mm": float(field_.mean()), "search_mm": search})
        search *= 0.6  # later rounds refine
    return PhotoResult(verts, faces, rounds, time.perf_counter() - t0)
