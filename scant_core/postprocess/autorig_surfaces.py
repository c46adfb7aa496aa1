"""The last step of :mod:`scant_core.postprocess.autorig`'s face assignment: each face (and vertex) to
the part whose *estimated true surface* lies nearest, as the truth's labels are the nearest true
surface's.

The reconstruction spans fins where no camera saw between parts (between a hind femur, the abdomen
and the wing above them; between the wings and the abdomen they lie on). Such a fin is solid to the
voxels, so the body's opening swallows its base and its faces took the body's part, though the
surface nearest to them is the femur's or the wing's. Here every part's own surface is estimated
from the rig, not from the voxels that the fins thicken:

- a limb segment: a tube about its bone, of the radius its own faces have (a low quantile of their
  distances to the bone, over the middle of the bone, where no joint or fin widens it);
- the body: per cross-section along the axis, an ellipse fitted to the body's boundary voxels away
  from the limbs and the wings (the lower flanks and the belly, which the fins do not reach);
- a wing: a quadric height field fitted to a dorsal plate's voxels, over the plate's outline in
  its own plane closed to its convex hull (where two wings lie over each other on the abdomen the
  reconstruction fills in below them and only their rims are plates; the hull spans the middle).

A plate counts as a wing only when it lies flat over the back (its normal within about 30 degrees of
dorsal, its centre above the body's): plates standing on a leg's flank are the fins themselves.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

WING_NORMAL_DORSAL = 0.85  # |normal . dorsal| of a plate that lies flat over the back
LIMB_RADIUS_QUANTILE = 0.3  # of a segment's own faces' distances to its bone


def segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    t = np.clip((p - a) @ ab / max(float(ab @ ab), 1e-12), 0.0, 1.0)
    return np.linalg.norm(p - a - t[:, None] * ab, axis=1)


def _quadric(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return np.c_[np.ones_like(u), u, v, u * u, u * v, v * v]


class WingSurfaces:
    """Quadric height fields over the dorsal plates (the wings), each limited to its outline's hull."""

    def __init__(self, plates: list[np.ndarray], dorsal: np.ndarray, centre: np.ndarray, h: float):
        from scipy.spatial import Delaunay, QhullError

        self.h = h
        self.fields = []
        for P in plates:
            if len(P) < 10:
                continue
            c0 = P.mean(axis=0)
            _, _, vt = np.linalg.svd(P - c0, full_matrices=False)
            n = vt[2]
            if abs(n @ dorsal) < WING_NORMAL_DORSAL or (c0 - centre) @ dorsal < 0:
                continue
            u, v, w = (P - c0) @ vt[0], (P - c0) @ vt[1], (P - c0) @ n
            coef = np.linalg.lstsq(_quadric(u, v), w, rcond=None)[0]
            lo = np.array([u.min(), v.min()]) - 3 * h
            cells = np.floor((np.c_[u, v] - lo) / h).astype(np.int64)
            shape = tuple(cells.max(axis=0) + 4)
            try:
                hull = Delaunay(np.unique(cells, axis=0))
            except QhullError:
                continue
            grid = np.indices(shape).reshape(2, -1).T
            outline = (hull.find_simplex(grid) >= 0).reshape(shape)
            self.fields.append((c0, vt[0], vt[1], n, coef, lo, outline))

    def distance(self, p: np.ndarray) -> np.ndarray:
        """Distance to the nearest wing surface (inf where a point lies over none)."""
        d = np.full(len(p), np.inf)
        for c0, e1, e2, n, coef, lo, outline in self.fields:
            q = p - c0
            u, v = q @ e1, q @ e2
            cells = np.floor((np.c_[u, v] - lo) / self.h).astype(np.int64)
            ok = np.all((cells >= 0) & (cells < outline.shape), axis=1)
            over = np.zeros(len(p), bool)
            over[ok] = outline[cells[ok, 0], cells[ok, 1]]
            d = np.minimum(d, np.where(over, np.abs(q @ n - _quadric(u, v) @ coef), np.inf))
        return d


def body_ellipses(boundary: np.ndarray, t: np.ndarray, y: np.ndarray, z: np.ndarray, h: float):
    """Per slice along the axis (2 voxels wide), an ellipse (cy, cz, ry, rz) in the (left, dorsal)
    plane fitted to the ``boundary`` points of the slice by least squares; a median over five slices
    smooths them. Returns the slices' positions and their ellipses (NaN where too few points)."""
    width = 2 * h
    at = np.arange(t.min(), t.max() + width, width)
    ell = np.full((len(at), 4), np.nan)
    for i, t0 in enumerate(at):
        s = boundary & (np.abs(t - t0) <= width)
        if s.sum() < 12:
            continue
        Y, Z = y[s], z[s]
        a, b, c, d = np.linalg.lstsq(np.c_[Y * Y, Z * Z, Y, Z], np.ones(len(Y)), rcond=None)[0]
        if a <= 0 or b <= 0:
            continue
        cy, cz = -c / (2 * a), -d / (2 * b)
        k = 1 + a * cy * cy + b * cz * cz
        ell[i] = cy, cz, np.sqrt(k / a), np.sqrt(k / b)
    good = ~np.isnan(ell[:, 0])
    for col in range(4):
        if good.sum() >= 1:
            ell[good, col] = ndimage.median_filter(ell[good, col], 5, mode="nearest")
    return at, ell


def reassign_by_nearest_surface(points_list, labels_list, *, part_names, limb_bones, body_edge, plates, centre, forward, left, dorsal, neck_t, waist_t, h, r_body):
    """New labels for each (points, labels) pair: the part of the nearest estimated surface.

    ``labels`` index ``part_names`` (head, thorax, abdomen first). Moves allowed: a body face (not the
    head's: a scape's root there is too short to tell) to a limb or a wing, a limb face to the body
    or a wing (a limb face keeps its own segment: the joints split segments), a wing face to a limb.
    The first pair's (the faces') labels give the limbs' radii."""
    limb_ids = np.array([part_names.index(b.name) for b in limb_bones], np.int64)
    heads = np.array([b.head for b in limb_bones], float).reshape(-1, 3)
    tails = np.array([b.tail for b in limb_bones], float).reshape(-1, 3)
    wing_ids = [i for i, n in enumerate(part_names) if n.startswith("wing_")]
    if not len(limb_ids):
        return [np.asarray(lab).copy() for lab in labels_list]
    # Each segment's radius from its own faces over the middle of its bone.
    pts0, lab0 = points_list[0], labels_list[0]
    radii = np.full(len(limb_bones), h)
    for k, (a, b) in enumerate(zip(heads, tails)):
        ab = b - a
        along = (pts0 - a) @ ab / max(float(ab @ ab), 1e-12)
        own = (lab0 == limb_ids[k]) & (along > 0.2) & (along < 0.8)
        if own.sum() >= 20:
            radii[k] = max(float(np.quantile(segment_distance(pts0[own], a, b), LIMB_RADIUS_QUANTILE)), h)
    wings = WingSurfaces(plates, dorsal, centre, h)

    def near_limb_or_wing(p):
        m = np.zeros(len(p), bool)
        for a, b, r in zip(heads, tails, radii):
            m |= segment_distance(p, a, b) < r + r_body
        return m | (wings.distance(p) < r_body)

    def frame(p):
        q = p - centre
        return q @ forward, q @ left, q @ dorsal

    bt, by, bz = frame(body_edge)
    at, ell = body_ellipses(~near_limb_or_wing(body_edge), bt, by, bz, h)
    fitted = np.flatnonzero(~np.isnan(ell[:, 0]))
    out = []
    for pts, lab in zip(points_list, labels_list):
        lab = np.asarray(lab)
        new = lab.copy()
        if not len(fitted):
            out.append(new)
            continue
        t, y, z = frame(pts)
        i = np.clip(np.round((t - at[0]) / (at[1] - at[0] if len(at) > 1 else 1.0)).astype(np.int64), 0, len(at) - 1)
        j = fitted[np.clip(np.searchsorted(fitted, i), 0, len(fitted) - 1)]
        cy, cz, ry, rz = ell[j].T
        rho = np.sqrt(((y - cy) / ry) ** 2 + ((z - cz) / rz) ** 2)
        d_body = np.abs(rho - 1) * np.hypot(y - cy, z - cz) / np.maximum(rho, 1e-9)
        dl = np.stack([np.maximum(segment_distance(pts, a, b) - r, 0.0) for a, b, r in zip(heads, tails, radii)], 1)
        nearest_limb = dl.argmin(axis=1)
        d_limb = dl[np.arange(len(pts)), nearest_limb]
        d_wing = wings.distance(pts)
        which = np.stack([d_body, d_limb, d_wing], 1).argmin(axis=1)
        on_wing = np.isin(lab, wing_ids)
        on_limb = np.isin(lab, limb_ids)
        movable = np.isin(lab, [1, 2]) | on_limb | (on_wing & np.isfinite(d_wing))
        body_part = np.where(t > neck_t, 0, np.where(t < waist_t, 2, 1))
        to_body = movable & (which == 0) & ~on_wing
        new[to_body] = body_part[to_body]
        to_limb = movable & (which == 1) & ~on_limb
        new[to_limb] = limb_ids[nearest_limb[to_limb]]
        to_wing = movable & (which == 2) & ~on_wing
        if wing_ids:  # the wing on the point's side where the rig has one (both move with the thorax)
            side = {n.rsplit("_", 1)[-1]: i for i, n in enumerate(part_names) if i in wing_ids}
            here = np.where(y > 0, side.get("left", wing_ids[0]), side.get("right", wing_ids[0]))
            new[to_wing] = here[to_wing]
        out.append(new)
    return out
