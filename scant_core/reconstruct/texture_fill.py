"""Filling the texture where no view reached: vertex normals, vertex colours diffused harmonically
over the mesh graph, gutter dilation around the charts and push-pull over the rest of the atlas."""

from __future__ import annotations

import cv2
import numpy as np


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
