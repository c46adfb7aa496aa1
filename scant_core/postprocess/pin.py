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
too (:func:`~scant_core.postprocess.pin_cut.cut_pin_arrays`), so the Blender add-on runs it on a worker thread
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
