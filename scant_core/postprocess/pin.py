"""Find the mounting pin on a reconstructed specimen from the scanner's geometry.

The pin is mounted along the gimbal's yaw axis, which in the model frame is
+Z through the origin (the rotation centre; see ``ground_truth/cameras.json``).
Walking along that axis, a point on it is either outside the mesh, inside a
thin tube (the pin: every horizontal ray from it leaves the surface within a
pin radius), or inside something wide (the body). The pin's free lengths are
the thin runs; each run that touches the body is cut where its width, walking
away from the body, first falls back to the shaft radius. The axis is refined
by a line fit through the centres of the thin cross-sections, so a pin a
little off-axis or tilted is still followed.

A reconstructed pin is not a clean tube: it wanders, breaks into pieces and
flares into a fillet where it enters the body (the visual hull of a thin pin
against the body). So each side with a pin beyond the body is cut *flush with
the body's surface* (:func:`_flush_cut`): the surface round the pin, seen from
outside on rings about the axis, is fitted with a tangent plane plus curvature
away from the fillet, the cut is that tangent plane at the axis, and the cut's
radius reaches out to where the surface lies back on the fitted body. The
add-on deletes everything beyond the cut inside that radius and every piece
that the deletion cuts loose beyond it (the rest of the shaft, however it
wanders, and the pin head), then closes the cut.

Everything here is geometry on arrays (trimesh, Embree ray casts), the cut
too (:func:`cut_pin_arrays`), so the Blender add-on runs it on a worker thread
and only swaps the cut mesh in.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


class PinNotFoundError(ValueError):
    """No thin tube along the axis enters the mesh."""


@dataclass
class PinOptions:
    axis_point: tuple[float, float, float] = (0.0, 0.0, 0.0)
    axis_direction: tuple[float, float, float] = (0.0, 0.0, 1.0)
    max_radius_mm: float = 0.75  # insect pins are 0.25-0.65 mm thick; the hull adds a little
    step_mm: float | None = None  # spacing of the cross-sections; None: a third of the median edge
    rays: int = 24  # horizontal rays per cross-section
    widen: float = 1.3  # a cross-section wider than this times the shaft radius is no longer free pin
    fillet_tolerance_mm: float = 0.1  # the surface within this of the fitted body is body, not fillet
    max_fillet_mm: float = 1.5  # the cut reaches at most this far from the axis
    min_pin_mm: float = 0.3  # a side has a pin where something near the axis stands this far off the body
    min_run_mm: float = 0.3  # shorter thin runs are not a pin (a leg crossing the axis)


@dataclass
class PinCut:
    height: float  # where the cut plane meets the axis, along it from axis_point, mm
    direction: int  # +1: the pin is at greater heights than the cut (above the body); -1: below
    radius: float  # faces nearer the axis than this, beyond the cut, are pin
    normal: tuple[float, float, float] | None = None  # the cut plane's normal, pointing to the pin; None: the axis
    body_height: float | None = None  # the fitted body surface on the axis (mm along it), for reports
    fillet_radius: float | None = None  # where the surface lies back on the fitted body, mm

    def signed(self, pin: "PinModel", points: np.ndarray) -> np.ndarray:
        """Distance of points beyond this cut's plane (> 0: on the pin's side), mm."""
        n = pin.axis_direction * self.direction if self.normal is None else np.asarray(self.normal, float)
        origin = pin.axis_point + pin.axis_direction * self.height
        return (np.asarray(points, float) - origin) @ n


@dataclass
class PinModel:
    axis_point: np.ndarray
    axis_direction: np.ndarray
    radius_mm: float  # the shaft's radius as reconstructed
    cuts: list[PinCut]
    heights: np.ndarray = field(repr=False)  # the profile: cross-section heights
    widths: np.ndarray = field(repr=False)  # exit radius per height; inf where wide, nan where outside

    def radial(self, points: np.ndarray) -> np.ndarray:
        d = np.asarray(points, float) - self.axis_point
        h = d @ self.axis_direction
        return np.linalg.norm(d - np.outer(h, self.axis_direction), axis=1)

    def height(self, points: np.ndarray) -> np.ndarray:
        return (np.asarray(points, float) - self.axis_point) @ self.axis_direction

    def beyond_cut(self, points: np.ndarray, margin: float | None = None) -> np.ndarray:
        """Points beyond a cut and nearer the axis than ``margin`` (None: the cut's radius, i.e. the pin)."""
        r = self.radial(points)
        out = np.zeros(len(r), bool)
        for c in self.cuts:
            out |= (r < (c.radius if margin is None else margin)) & (c.signed(self, points) > 0)
        return out

    def cut_plane(self, cut: PinCut) -> tuple[np.ndarray, np.ndarray]:
        """A point on the cut plane (on the axis) and its unit normal towards the pin."""
        n = self.axis_direction * cut.direction if cut.normal is None else np.asarray(cut.normal, float)
        return self.axis_point + self.axis_direction * cut.height, n


def _basis(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    u = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
    u /= np.linalg.norm(u)
    return u, np.cross(a, u)


def _profile(mesh, p0: np.ndarray, a: np.ndarray, heights: np.ndarray, rays: int):
    """Exit distance and exit-point centre of horizontal rays from each axis point."""
    u, w = _basis(a)
    ang = np.linspace(0, 2 * np.pi, rays, endpoint=False)
    dirs = np.outer(np.cos(ang), u) + np.outer(np.sin(ang), w)
    origins = np.repeat(p0 + np.outer(heights, a), rays, axis=0)
    directions = np.tile(dirs, (len(heights), 1))
    loc, ray_idx, tri = mesh.ray.intersects_location(origins, directions, multiple_hits=False)
    dist = np.full(len(origins), np.inf)
    exiting = np.zeros(len(origins), bool)
    hit = np.zeros((len(origins), 3))
    dist[ray_idx] = np.linalg.norm(loc - origins[ray_idx], axis=1)
    exiting[ray_idx] = np.einsum("ij,ij->i", mesh.face_normals[tri], directions[ray_idx]) > 0
    hit[ray_idx] = loc
    dist = dist.reshape(len(heights), rays)
    exiting = exiting.reshape(len(heights), rays)
    hits = np.isfinite(dist)
    # Inside where most rays hit and leave: a photo-consistency fold or a stray inner face may turn
    # one ray the wrong way without making the point outside.
    inside = (hits.mean(axis=1) >= 0.75) & (exiting.sum(axis=1) >= 0.6 * rays)
    ninety = np.sort(dist, axis=1)[:, int(0.9 * (rays - 1))]  # misses are inf and sort last
    width = np.where(inside, ninety, np.nan)
    centre = hit.reshape(len(heights), rays, 3).mean(axis=1)
    return width, centre, inside


def _close_gaps(flags: np.ndarray, blocker: np.ndarray, max_gap: int) -> np.ndarray:
    """Fill runs of at most ``max_gap`` False values between True ones, unless a blocker lies there."""
    out = flags.copy()
    idx = np.flatnonzero(flags)
    for a, b in zip(idx[:-1], idx[1:]):
        if 1 < b - a <= max_gap + 1 and not blocker[a + 1:b].any():
            out[a + 1:b] = True
    return out


def _runs(flags: np.ndarray) -> list[tuple[int, int]]:
    """Index ranges [start, stop) of consecutive True values."""
    f = np.r_[False, flags, False].astype(int)
    d = np.diff(f)
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


def find_pin(vertices: np.ndarray, faces: np.ndarray, options: PinOptions | None = None) -> PinModel:
    """Locate the pin's free lengths and where to cut them; raises :class:`PinNotFoundError`."""
    import trimesh

    o = options or PinOptions()
    mesh = trimesh.Trimesh(np.asarray(vertices, float), np.asarray(faces), process=False)
    p0 = np.asarray(o.axis_point, float)
    a = np.asarray(o.axis_direction, float)
    a = a / np.linalg.norm(a)
    edge = float(np.median(mesh.edges_unique_length)) if len(mesh.faces) else 0.1
    step = o.step_mm or max(edge / 3.0, 1e-3)
    h = (mesh.vertices - p0) @ a
    heights = np.arange(h.min() + step / 2, h.max(), step)
    for _ in range(2):  # profile, refine the axis through the thin centres, profile again
        width, centre, inside = _profile(mesh, p0, a, heights, o.rays)
        thin = inside & (width < o.max_radius_mm)
        if thin.sum() < 3:
            break
        c = centre[thin]
        mean = c.mean(axis=0)
        # Principal direction of the centres; keep the scanner's axis where the spread is too short.
        if np.ptp(heights[thin]) > 2.0:
            d = np.linalg.svd(c - mean)[2][0]
            d = d if d @ a > 0 else -d
            if d @ a > np.cos(np.radians(10)):
                a = d / np.linalg.norm(d)
        p0 = mean - ((mean - p0) @ a) * a
    thin = inside & (width < o.max_radius_mm)
    wide = inside & ~thin
    # A reconstructed pin is a little wavy: where the axis grazes its side a cross-section reads as
    # outside. Short such gaps (never wide ones) are part of the pin.
    thin = _close_gaps(thin, wide, max(1, int(np.ceil(0.3 / step))))
    wide = _close_gaps(wide, thin, max(1, int(np.ceil(0.5 / step))))  # the body, likewise
    min_len = max(2, int(np.ceil(o.min_run_mm / step)))
    runs = [(s, e) for s, e in _runs(thin) if e - s >= min_len]
    if not runs or not wide.any():
        raise PinNotFoundError(
            f"no pin found: no thin tube (radius under {o.max_radius_mm} mm) along the axis through "
            f"{tuple(np.round(p0, 2))} enters the mesh; check the model is in the scan's frame or raise max_radius_mm")
    radius = float(np.nanmedian(width[np.concatenate([np.arange(s, e) for s, e in runs])]))
    # The body is the longest wide run; a pin head or a bead of glue is a short one.
    body = max(_runs(wide), key=lambda r: r[1] - r[0])
    gap = max(2, int(np.ceil(0.5 / step)))
    cuts = []
    for direction in (+1, -1):
        start = heights[body[1] - 1] if direction > 0 else heights[body[0]]
        cut = _flush_cut(mesh, p0, a, direction, float(start), radius, o)
        if cut is None:
            continue
        if cut.fillet_radius <= 1.15 * radius + 1e-6:
            # No fillet: the pin enters cleanly (a modelled solid), and where its cross-section
            # widens is where it meets the body, more exactly than a fitted surface says.
            junction = _junction_cut(mesh, p0, a, direction, heights, width, runs, body, gap, step, radius, o)
            cut = junction or cut
        cuts.append(cut)
    if not cuts:
        raise PinNotFoundError("no pin found: the thin tube along the axis does not enter the specimen's body")
    return PinModel(p0, a, radius, cuts, heights, np.where(wide, np.inf, width))


def _quadric_terms(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.c_[np.ones_like(x), x, y, x * x, x * y, y * y]


def _robust_surface(x: np.ndarray, y: np.ndarray, h: np.ndarray, rounds: int = 4):
    """h = c0 + c1 x + c2 y + c3 x² + c4 xy + c5 y² (a tangent plane and the curvatures), least squares
    with outliers (a leg, the fillet) trimmed."""
    A = _quadric_terms(x, y)
    keep = np.isfinite(h)
    coef = np.array([np.nanmedian(h) if keep.any() else 0.0, 0, 0, 0, 0, 0])
    for _ in range(rounds):
        if keep.sum() < 12:
            break
        coef = np.linalg.lstsq(A[keep], h[keep], rcond=None)[0]
        r = h - A @ coef
        mad = 1.4826 * float(np.median(np.abs(r[keep]))) + 1e-3
        new = np.isfinite(h) & (np.abs(np.nan_to_num(r, nan=np.inf)) < 2.5 * mad)
        if (new == keep).all():
            break
        keep = new
    return coef


def _flush_cut(mesh, p0: np.ndarray, a: np.ndarray, direction: int, start: float, shaft: float,
               o: PinOptions, angles: int = 48) -> PinCut | None:
    """The cut flush with the body where the pin leaves it on one side, or None without a pin there.

    Rays parallel to the axis come in from beyond the body on rings about the axis; their first hits
    are the outer surface there: pin, fillet or body. The body is fitted on rings clear of the
    fillet (a tangent plane plus a curvature, trimmed), the fillet's radius is where the hits lie
    back within ``fillet_tolerance_mm`` of that fit, and the cut is the fit's tangent plane at the
    axis. A reconstruction's fillet is the body inflated by the pin's silhouettes, so cutting there
    removes it with the pin.
    """
    s = float(direction)
    u, w = _basis(a)
    d = mesh.vertices - p0
    hv, xv, yv = d @ a, d @ u, d @ w
    rv = np.hypot(xv, yv)
    lead = 1.5  # rays start this far beyond the widest cross-section, past any fillet
    rings = np.arange(max(1.15 * shaft, 0.05), o.max_fillet_mm + 1.0 + 1e-9, 0.05)
    ang = np.linspace(0, 2 * np.pi, angles, endpoint=False)
    R, T = np.meshgrid(rings, ang, indexing="ij")
    x, y = (R * np.cos(T)).ravel(), (R * np.sin(T)).ravel()
    origins = p0 + np.outer(x, u) + np.outer(y, w) + np.outer(np.full(len(x), start + s * lead), a)
    dirs = np.tile(-s * a, (len(x), 1))
    loc, idx, _ = mesh.ray.intersects_location(origins, dirs, multiple_hits=False)
    h = np.full(len(x), np.nan)
    h[idx] = (loc - p0) @ a
    h[s * (start + s * lead - h) > lead + 6.0] = np.nan  # a hit far inside is not this side's surface
    h2 = h.reshape(R.shape)

    def fit(lo: float):
        band = (R.ravel() >= lo) & (R.ravel() <= lo + 0.6)  # near the pin: a quadric fits there
        return _robust_surface(x[band], y[band], h[band])

    def fillet(coef) -> float:
        pred = (_quadric_terms((R * np.cos(T)).ravel(), (R * np.sin(T)).ravel()) @ coef).reshape(R.shape)
        ok = ~(s * (h2 - pred) > o.fillet_tolerance_mm)  # a miss is off the body: not fillet either
        good = ok.mean(axis=1) >= 0.85
        for k in range(len(rings) - 2):  # the first ring from which three in a row lie on the body
            if good[k:k + 3].all():
                return float(min(rings[k], o.max_fillet_mm))
        return float(o.max_fillet_mm)

    coef = fit(max(3 * shaft, 0.6))
    rho = fillet(coef)
    coef = fit(rho)
    rho = fillet(coef)
    # Is there a pin on this side at all: anything near the axis standing off the fitted body?
    near = rv < max(2.0 * shaft, 0.3)
    off = s * (hv - _quadric_terms(xv, yv) @ coef)
    if np.count_nonzero(near & (off > o.min_pin_mm)) < 3:
        return None
    n = a - coef[1] * u - coef[2] * w
    n = s * n / np.linalg.norm(n)
    if n @ (s * a) < np.cos(np.radians(45)):  # a steep fit is a poor one: cut square to the axis
        n = s * a
    # Two rings more: a lobe of fillet on one side (up to 15 % of the ring) reaches a little further.
    return PinCut(height=float(coef[0]), direction=direction, radius=float(min(rho + 0.1, o.max_fillet_mm)),
                  normal=tuple(map(float, n)), body_height=float(coef[0]), fillet_radius=float(rho))


def _junction_cut(mesh, p0, a, direction, heights, width, runs, body, gap, step, radius, o) -> PinCut | None:
    """Where a cleanly entering pin's cross-section, walking away from the body, first falls back to
    the shaft's radius: the cut there, square to the axis, leaves a stub a fraction of a step long."""
    if direction > 0:
        nxt = [r for r in runs if body[1] <= r[0] <= body[1] + gap]
        idx = np.arange(nxt[0][0], nxt[0][1]) if nxt else None
    else:
        nxt = [r for r in runs if body[0] - gap <= r[1] <= body[0]]
        idx = np.arange(nxt[-1][1] - 1, nxt[-1][0] - 1, -1) if nxt else None
    if idx is None:
        return None
    free = np.flatnonzero(width[idx] < o.widen * radius)
    if len(free) == 0:
        return None
    k = idx[free[0]]
    shaft = width[idx[free[0]:]]
    shaft = shaft[np.isfinite(shaft) & (shaft < o.widen * radius)]
    fine = np.linspace(heights[k] - direction * step, heights[k], 9)
    fw, _, _ = _profile(mesh, p0, a, fine, o.rays)
    first = int(np.argmax(np.nan_to_num(fw, nan=np.inf) < o.widen * radius))
    r = 1.2 * float(np.percentile(shaft, 95))
    return PinCut(height=float(fine[first] - direction * step / 16), direction=direction, radius=r,
                  fillet_radius=r)


# --- The cut itself, on arrays -------------------------------------------------------------------
# The add-on used to cut with bmesh on Blender's main thread (seconds of frozen UI on a 10k-vertex
# scan); this is the same cut on a triangle mesh's arrays, so it runs on a worker thread and Blender
# only swaps the mesh's data in at the end. Every attribute the caller hands in is carried through:
# per-vertex and per-corner values are interpolated where an edge is split (nearest end for integers
# and flags), per-face values are copied to the pieces.


@dataclass
class MeshArrays:
    """A triangle mesh with attributes: ``point`` (n, ...), ``corner`` (m, 3, ...), ``face`` (m, ...)."""

    vertices: np.ndarray
    faces: np.ndarray
    point: dict = field(default_factory=dict)
    corner: dict = field(default_factory=dict)
    face: dict = field(default_factory=dict)
    source: np.ndarray | None = None  # per vertex: its index in the input mesh, -1 where the cut made it

    def __post_init__(self):
        self.vertices = np.asarray(self.vertices, float).reshape(-1, 3)
        self.faces = np.asarray(self.faces, np.int64).reshape(-1, 3)
        if self.source is None:
            self.source = np.arange(len(self.vertices))


@dataclass
class PinCutResult:
    mesh: MeshArrays
    removed_points: np.ndarray  # every deleted vertex (those the cut made included), mm
    removed_fragments: int
    holes_filled: int
    holes_left: list
    watertight: bool


def _mix(values: np.ndarray, a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """values[a] + t (values[b] - values[a]) for floats; the nearer end's value otherwise."""
    if np.issubdtype(values.dtype, np.floating):
        tt = t.reshape((-1,) + (1,) * (values.ndim - 1))
        return values[a] + tt * (values[b] - values[a])
    return np.where((t < 0.5).reshape((-1,) + (1,) * (values.ndim - 1)), values[a], values[b])


def _corner_mix(values: np.ndarray, face: np.ndarray, k0: np.ndarray, k1: np.ndarray, t: np.ndarray) -> np.ndarray:
    return _mix(values.reshape((-1,) + values.shape[2:]), face * 3 + k0, face * 3 + k1, t)


def _unique_edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sorted vertex pairs of the mesh's edges, and for each face corner k the edge (f[k], f[k+1])."""
    fe = np.sort(np.stack([faces, np.roll(faces, -1, axis=1)], axis=2).reshape(-1, 2), axis=1)
    n = int(faces.max()) + 1 if faces.size else 1
    keys, inverse = np.unique(fe[:, 0] * n + fe[:, 1], return_inverse=True)  # 1-D: far faster than axis=0
    return np.stack([keys // n, keys % n], axis=1), inverse.reshape(-1, 3)


def _split_edges(m: MeshArrays, split_t: np.ndarray, edges: np.ndarray, face_edges: np.ndarray) -> MeshArrays:
    """Split each edge with a finite ``split_t`` (from its lower vertex index) and retriangulate the
    faces round it: one split edge makes two triangles, two make three (bisect_plane, edge_split plus
    face_split in bmesh, with the quad triangulated)."""
    sel = np.flatnonzero(np.isfinite(split_t))
    if len(sel) == 0:
        return m
    n = len(m.vertices)
    new_id = np.full(len(edges), -1)
    new_id[sel] = n + np.arange(len(sel))
    a, b, t = edges[sel, 0], edges[sel, 1], split_t[sel]
    vertices = np.vstack([m.vertices, _mix(m.vertices, a, b, t)])
    point = {k: np.concatenate([v, _mix(v, a, b, t)]) for k, v in m.point.items()}
    source = np.concatenate([m.source, np.full(len(sel), -1)])
    mid = new_id[face_edges]  # (faces, 3): the vertex on edge k, or -1
    count = (mid >= 0).sum(axis=1)
    if (count > 2).any():
        raise ValueError("a triangle crossed three times: not a plane or a cylinder cut")
    keep = np.flatnonzero(count == 0)
    out_faces, out_src, out_corner = [m.faces[keep]], [keep], []
    # Each new corner as (corner k0, corner k1, t) of its source face, for corner attributes.
    ar3 = np.broadcast_to(np.arange(3), (len(keep), 3))
    out_corner.append((ar3, ar3, np.zeros((len(keep), 3))))

    def edge_t(f, k):  # the split's parameter from corner k towards corner k+1 of face f
        lo = m.faces[f, k] < m.faces[f, (k + 1) % 3]
        tt = split_t[face_edges[f, k]]
        return np.where(lo, tt, 1 - tt)

    one = np.flatnonzero(count == 1)
    if len(one):
        k = np.argmax(mid[one] >= 0, axis=1)
        c0, c1, c2 = k, (k + 1) % 3, (k + 2) % 3
        f = m.faces[one]
        v = lambda c: f[np.arange(len(one)), c]  # noqa: E731
        mv = mid[one, k]
        s = edge_t(one, k)
        z = np.zeros(len(one))
        for tri in ((c0, "m", c2), ("m", c1, c2)):
            out_faces.append(np.stack([mv if isinstance(c, str) else v(c) for c in tri], axis=1))
            out_src.append(one)
            out_corner.append((np.stack([c0 if isinstance(c, str) else c for c in tri], 1),
                               np.stack([c1 if isinstance(c, str) else c for c in tri], 1),
                               np.stack([s if isinstance(c, str) else z for c in tri], 1)))
    two = np.flatnonzero(count == 2)
    if len(two):
        # The corner between the two split edges is cut off: edges k-1 and k are split at corner k.
        unsplit = np.argmax(mid[two] < 0, axis=1)  # the edge that is not split: (k+1, k+2)
        k = (unsplit + 2) % 3
        c0, c1, c2 = (k + 1) % 3, (k + 2) % 3, k  # c0 -> c1 unsplit; c2 the lone corner
        f = m.faces[two]
        idx = np.arange(len(two))
        v = lambda c: f[idx, c]  # noqa: E731
        ma, mb = mid[two, (k + 2) % 3], mid[two, k]  # on edge c1 -> c2, and on edge c2 -> c0
        sa, sb = edge_t(two, (k + 2) % 3), edge_t(two, k)
        z = np.zeros(len(two))
        named = {"a": (ma, c1, c2, sa), "b": (mb, c2, c0, sb)}
        for tri in (("a", c2, "b"), (c0, c1, "a"), (c0, "a", "b")):
            out_faces.append(np.stack([named[c][0] if isinstance(c, str) else v(c) for c in tri], axis=1))
            out_src.append(two)
            out_corner.append((np.stack([named[c][1] if isinstance(c, str) else c for c in tri], 1),
                               np.stack([named[c][2] if isinstance(c, str) else c for c in tri], 1),
                               np.stack([named[c][3] if isinstance(c, str) else z for c in tri], 1)))
    src = np.concatenate(out_src)
    k0 = np.concatenate([c[0] for c in out_corner]).ravel()
    k1 = np.concatenate([c[1] for c in out_corner]).ravel()
    tt = np.concatenate([c[2] for c in out_corner]).ravel()
    fsrc = np.repeat(src, 3)
    corner = {key: _corner_mix(val, fsrc, k0, k1, tt).reshape((len(src), 3) + val.shape[2:])
              for key, val in m.corner.items()}
    face = {key: val[src] for key, val in m.face.items()}
    return MeshArrays(vertices, np.concatenate(out_faces), point, corner, face, source)


def _keep_faces(m: MeshArrays, keep: np.ndarray) -> MeshArrays:
    """The faces where ``keep``, without the vertices no face uses any more."""
    faces = m.faces[keep]
    used = np.zeros(len(m.vertices), bool)
    used[faces.ravel()] = True
    remap = np.cumsum(used) - 1
    return MeshArrays(m.vertices[used], remap[faces], {k: v[used] for k, v in m.point.items()},
                      {k: v[keep] for k, v in m.corner.items()}, {k: v[keep] for k, v in m.face.items()},
                      m.source[used])


def _edge_face_counts(faces: np.ndarray):
    edges, fe = _unique_edges(faces)
    return edges, fe, np.bincount(fe.ravel(), minlength=len(edges))


def _face_components(faces: np.ndarray) -> np.ndarray:
    """A label per face: faces connected through shared edges share it."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    if len(faces) == 0:
        return np.zeros(0, int)
    _, fe = _unique_edges(faces)
    e = fe.ravel()
    f = np.repeat(np.arange(len(faces)), 3)
    order = np.argsort(e, kind="stable")
    e, f = e[order], f[order]
    same = e[1:] == e[:-1]  # consecutive faces on one edge: a chain joins all of an edge's faces
    g = coo_matrix((np.ones(same.sum()), (f[:-1][same], f[1:][same])), shape=(len(faces), len(faces)))
    return connected_components(g, directed=False)[1]


def _boundary_cycles(faces: np.ndarray) -> list[list[int]]:
    """Each hole's boundary as simple vertex cycles, walked against the neighbouring faces' direction
    (a face on them continues the surface's winding); a pinch (two holes at one vertex) gives two."""
    _, fe, count = _edge_face_counts(faces)
    directed = np.stack([faces, np.roll(faces, -1, axis=1)], axis=2)  # corner k: f[k] -> f[k+1]
    on_boundary = count[fe] == 1
    out_edges: dict = {}
    starts = []
    for a, b in directed[on_boundary]:  # face runs a -> b; the closing face runs b -> a
        out_edges.setdefault(int(b), []).append(int(a))
        starts.append(int(a))
    loops = []
    for start in starts:
        if not out_edges.get(start):
            continue
        path, at, v = [start], {start: 0}, start
        while out_edges.get(v):
            nxt = out_edges[v].pop()
            if nxt in at:
                k = at[nxt]
                cycle = path[k:]
                for x in cycle[1:]:
                    del at[x]
                path = path[:k + 1]
                if len(cycle) >= 3:
                    loops.append(cycle)
                v = nxt
                if v == start and not out_edges.get(v):
                    break
                continue
            at[nxt] = len(path)
            path.append(nxt)
            v = nxt
    return loops


def _fill_cut(m: MeshArrays, pin: PinModel) -> tuple[MeshArrays, int, list]:
    """Close each hole near the axis with a fan about a centre on the nearest cut plane (flush with
    the body). The fan's faces take the neighbouring face's per-face values, and each boundary
    corner the corner values its neighbour has there (a texture continues to the rim)."""
    limit = 1.2 * max(c.radius for c in pin.cuts) + 0.2
    loops = [c for c in _boundary_cycles(m.faces) if (pin.radial(m.vertices[c]) < limit).all()]
    if not loops:
        return m, 0, []
    # The face and corner each boundary edge (a -> b, as its face runs) belongs to.
    directed = np.stack([m.faces, np.roll(m.faces, -1, axis=1)], axis=2).reshape(-1, 2)
    on_rim = np.zeros(len(m.vertices), bool)
    on_rim[np.concatenate(loops)] = True
    rim = np.flatnonzero(on_rim[directed].all(axis=1))
    edge_corner = {(int(a), int(b)): int(i) for i, (a, b) in zip(rim, directed[rim])}
    existing = {tuple(sorted(f)) for f in m.faces.tolist()} if any(len(c) == 3 for c in loops) else set()
    verts, cycles, faces, src_face, corner_ref, left = [m.vertices], [], [], [], [], []
    n = len(m.vertices)
    filled = 0
    for cycle in loops:
        if len(cycle) == 3 and tuple(sorted(cycle)) in existing:
            c = m.vertices[cycle].mean(axis=0)
            left.append(f"3-sided hole at ({c[0]:.2f}, {c[1]:.2f}, {c[2]:.2f}): a face on these vertices exists "
                        "already (a doubled surface); delete it and fill again")
            continue
        p = m.vertices[cycle].mean(axis=0)
        cut = min(pin.cuts, key=lambda c: abs(c.signed(pin, p[None])[0]))
        point, normal = pin.cut_plane(cut)
        verts.append((p - ((p - point) @ normal) * normal)[None])
        centre = n + filled
        cycles.append(cycle)
        ring = list(cycle)
        # The new face runs ring[i] -> ring[i+1]; the neighbour runs ring[i+1] -> ring[i] there.
        for i in range(len(ring)):
            a, b = ring[i], ring[(i + 1) % len(ring)]
            faces.append((a, b, centre))
            ci = edge_corner[(b, a)]  # corner at b of the neighbour; its next corner is at a
            fi = ci // 3
            nxt = fi * 3 + (ci % 3 + 1) % 3
            src_face.append(fi)
            corner_ref.append((nxt, ci))  # the neighbour's corners at a and at b
        filled += 1
    if not filled:
        return m, 0, left
    vertices = np.vstack(verts)
    point = {}
    for k, v in m.point.items():
        centre_vals = np.stack([v[c].mean(axis=0) if np.issubdtype(v.dtype, np.floating) else v[c[0]]
                                for c in cycles]).astype(v.dtype)
        point[k] = np.concatenate([v, centre_vals])
    src_face = np.array(src_face)
    ref = np.array(corner_ref)
    corner = {}
    for k, v in m.corner.items():
        flat = v.reshape((-1,) + v.shape[2:])
        at_a, at_b = flat[ref[:, 0]], flat[ref[:, 1]]
        # The centre's value: the mean over its cycle's rim (floats), the first rim value otherwise.
        sizes = [len(c) for c in cycles]
        owner = np.repeat(np.arange(len(cycles)), sizes)
        if np.issubdtype(v.dtype, np.floating):
            sums = np.zeros((len(cycles),) + v.shape[2:])
            np.add.at(sums, owner, at_a)
            mid = (sums / np.reshape(sizes, (-1,) + (1,) * (v.ndim - 2))).astype(v.dtype)[owner]
        else:
            mid = at_a[np.r_[0, np.cumsum(sizes)[:-1]]][owner]
        corner[k] = np.concatenate([v, np.stack([at_a, at_b, mid], axis=1)])
    face = {k: np.concatenate([v, v[src_face]]) for k, v in m.face.items()}
    source = np.concatenate([m.source, np.full(filled, -1)])
    return MeshArrays(vertices, np.vstack([m.faces, np.array(faces)]), point, corner, face, source), filled, left


def cut_pin_arrays(mesh: MeshArrays, pin: PinModel, fill: bool = True) -> PinCutResult:
    """Cut ``pin`` (:func:`find_pin`'s model of this mesh) flush with the body, delete all of it beyond
    the cuts, and (``fill``) close each cut with a fan flush with the body. Numpy only: runs on a worker.

    Per cut: split the faces the cut plane crosses near the axis, and the faces beyond it that the
    cut's cylinder crosses (so the faces deleted by their centres end at the cut's radius rather than
    at a long sliver's far edge); delete the faces beyond the cut within its radius; then every
    piece left wholly beyond a cut that lies on the axis or was cut loose by the deletion (the
    rest of the shaft, however it wanders, and the pin head)."""
    m = mesh
    for cut in pin.cuts:
        point, normal = pin.cut_plane(cut)
        edges, fe = _unique_edges(m.faces)
        near = pin.radial(m.vertices) < 1.5 * cut.radius + 0.2
        d = (m.vertices - point) @ normal
        da, db = d[edges[:, 0]], d[edges[:, 1]]
        crosses = near[edges].any(axis=1) & (((da > 1e-6) & (db < -1e-6)) | ((da < -1e-6) & (db > 1e-6)))
        with np.errstate(divide="ignore", invalid="ignore"):
            m = _split_edges(m, np.where(crosses, da / (da - db), np.inf), edges, fe)
        # Along the cut's cylinder, beyond it: |radial(p + t (q - p))| = R, one root in (0, 1) where
        # one end is inside and one outside.
        edges, fe = _unique_edges(m.faces)
        R, a = cut.radius, pin.axis_direction
        beyond = (cut.signed(pin, m.vertices) >= -1e-6)[edges].all(axis=1)
        p, q = m.vertices[edges[:, 0]] - pin.axis_point, m.vertices[edges[:, 1]] - pin.axis_point
        u, dd = p - np.outer(p @ a, a), q - p
        w = dd - np.outer(dd @ a, a)
        A, B, C = (w * w).sum(1), 2 * (u * w).sum(1), (u * u).sum(1) - R * R
        straddles = beyond & (A > 1e-18) & (C * (((u + w) ** 2).sum(1) - R * R) < 0)
        root = np.sqrt(np.maximum(B * B - 4 * A * C, 0.0))
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(C < 0, (-B + root) / (2 * A), (-B - root) / (2 * A))
        ok = straddles & (t > 1e-4) & (t < 1 - 1e-4)
        m = _split_edges(m, np.where(ok, t, np.inf), edges, fe)
    split_vertices = m.vertices
    centres = m.vertices[m.faces].mean(axis=1)
    doomed = pin.beyond_cut(centres)
    touched = np.zeros(len(m.vertices), bool)
    touched[m.faces[doomed].ravel()] = True
    keep = ~doomed
    # Pieces left wholly beyond a cut, judged by their corners (a vertex may join two pieces).
    faces = m.faces[keep]
    label = _face_components(faces)
    fragments = 0
    if len(faces):
        n_comp = label.max() + 1
        corner_label = np.repeat(label, 3)
        cv = faces.ravel()
        r = pin.radial(m.vertices)[cv]
        reach = max(2.0, 3.0 * max(c.radius for c in pin.cuts))
        close = 4.0 * pin.radius_mm

        def all_of(flags):
            bad = np.zeros(n_comp, bool)
            np.logical_or.at(bad, corner_label, ~flags)
            return ~bad

        near_axis = all_of(r < close)
        loose = all_of(r < reach) & ~all_of(~touched[cv])
        drop = np.zeros(n_comp, bool)
        for c in pin.cuts:
            drop |= all_of(c.signed(pin, m.vertices[cv]) > -1e-4) & (near_axis | loose)
        fragments = int(drop.sum())
        keep[np.flatnonzero(keep)[drop[label]]] = False
    m_kept = _keep_faces(m, keep)
    used = np.zeros(len(split_vertices), bool)
    used[m.faces[keep].ravel()] = True
    removed = split_vertices[~used]
    holes, left = 0, []
    if fill:
        m_kept, holes, left = _fill_cut(m_kept, pin)
    counts = _edge_face_counts(m_kept.faces)[2]
    watertight = len(counts) > 0 and bool((counts == 2).all())
    return PinCutResult(m_kept, removed, fragments, holes, left, watertight)
