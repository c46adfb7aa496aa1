"""Find the mounting pin on a reconstructed specimen from the scanner's geometry.

The pin is mounted along the gimbal's yaw axis, which in the model frame is
+Z through the origin (the rotation centre; see ``ground_truth/cameras.json``).
Walking along that axis, a point on it is either outside the mesh, inside a
thin tube (the pin: every horizontal ray from it leaves the surface within a
pin radius), or inside something wide (the body). The pin's free lengths are
the thin runs; each run that touches the body is cut where its width, walking
away from the body, first falls back to the shaft radius, so the fillet the
reconstruction leaves where the pin enters is not mistaken for pin and no
body surface outside the pin's radius is touched. The axis is refined by a
line fit through the centres of the thin cross-sections, so a pin a little
off-axis or tilted is still followed.

Everything here is geometry on arrays (trimesh, Embree ray casts); the
Blender add-on does the cutting, deleting and filling with bmesh.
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
    min_run_mm: float = 0.3  # shorter thin runs are not a pin (a leg crossing the axis)


@dataclass
class PinCut:
    height: float  # along the axis from axis_point, mm
    direction: int  # +1: the pin is at greater heights than the cut (above the body); -1: below
    radius: float  # faces nearer the axis than this, beyond the cut, are pin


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
        r, h = self.radial(points), self.height(points)
        out = np.zeros(len(r), bool)
        for c in self.cuts:
            out |= (r < (c.radius if margin is None else margin)) & ((h - c.height) * c.direction > 0)
        return out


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
        if direction > 0:
            nxt = [r for r in runs if body[1] <= r[0] <= body[1] + gap]
            idx = np.arange(nxt[0][0], nxt[0][1]) if nxt else None
        else:
            nxt = [r for r in runs if body[0] - gap <= r[1] <= body[0]]
            idx = np.arange(nxt[-1][1] - 1, nxt[-1][0] - 1, -1) if nxt else None
        if idx is None:
            continue
        # Walk away from the body to where the fillet ends and the shaft begins.
        free = np.flatnonzero(width[idx] < o.widen * radius)
        if len(free) == 0:
            continue
        k = idx[free[0]]
        shaft = width[idx[free[0]:]]
        shaft = shaft[np.isfinite(shaft) & (shaft < o.widen * radius)]
        # Refine between the last wide cross-section and the first free one, so the stub left on
        # the body is a fraction of a step long.
        fine = np.linspace(heights[k] - direction * step, heights[k], 9)
        fw, _, _ = _profile(mesh, p0, a, fine, o.rays)
        first = int(np.argmax(np.nan_to_num(fw, nan=np.inf) < o.widen * radius))
        cuts.append(PinCut(height=float(fine[first] - direction * step / 16), direction=direction,
                           radius=1.2 * float(np.percentile(shaft, 95))))
    if not cuts:
        raise PinNotFoundError("no pin found: the thin tube along the axis does not enter the specimen's body")
    return PinModel(p0, a, radius, cuts, heights, np.where(wide, np.inf, width))
