"""Wing-plane geometry on arrays: where a wing's plane lies and the grid of rays that spans it.

A wing the reconstruction cannot hold is shown as a textured plane seen
from one view (the Blender add-on reads the mesh and makes the object).
The plane either faces the source camera at the wing's depth or is fitted
to the surface seen through the wing's pixels; its vertices are where the
rays through a grid over the wing's crop meet it, so seen from the source
camera it covers exactly the crop. Cameras are
:class:`scant_core.geometry.PinholeCamera` (world = specimen frame, mm).
"""

from __future__ import annotations

import numpy as np

from .measure import fit_plane

EDGE_ON_DEG = 80.0  # a ray meeting the plane this far from its normal sees it edge-on


def visible_points(cam, region: np.ndarray, crop, vertices: np.ndarray, faces: np.ndarray,
                   max_rays: int = 6000) -> np.ndarray:
    """The surface seen through the wing's pixels: first hits (Embree) of the rays through them.

    ``region`` is the wing's pixels (bool) inside ``crop`` (x0, y0, ...);
    ``vertices`` are world coordinates. At most ``max_rays`` pixels, a fixed
    random pick, are cast.
    """
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    rows, cols = np.nonzero(region)
    if len(rows) > max_rays:
        pick = np.random.default_rng(0).choice(len(rows), max_rays, replace=False)
        rows, cols = rows[pick], cols[pick]
    x0, y0 = crop[0], crop[1]
    dirs = cam.pixel_rays((rows + y0).astype(float), (cols + x0).astype(float))
    origins = np.broadcast_to(cam.center, dirs.shape)
    loc, _, _ = mesh.ray.intersects_location(origins, dirs, multiple_hits=False)
    return np.asarray(loc)


def view_depth(cam, seen: np.ndarray) -> float:
    """The wing's depth along the optical axis: the median of the surface seen behind it (three
    points or more), else the rotation centre's depth (the focus plane)."""
    if len(seen) >= 3:
        return float(np.median((seen - cam.center) @ cam.R[2]))
    return float(cam.t[2])


def place_plane(cam, seen: np.ndarray, orient: str = "view") -> tuple[float, np.ndarray, np.ndarray]:
    """The wing's depth, a point on its plane and the plane's unit normal (towards the camera).

    ``orient="view"``: perpendicular to the optical axis at :func:`view_depth`;
    ``"fit"``: the total least-squares plane through ``seen``.
    """
    if orient not in ("view", "fit"):
        raise ValueError(f"unknown wing-plane orientation {orient!r} (allowed: view, fit)")
    centre_cam = cam.center
    axis = cam.R[2]  # the optical axis in world coordinates
    depth = view_depth(cam, seen)
    point, normal = centre_cam + depth * axis, -axis
    if orient == "fit":
        if len(seen) < 3:
            raise ValueError(f"fitting a plane needs three points or more, not {len(seen)}")
        point, normal = fit_plane(seen, facing=centre_cam)
    return depth, point, normal


def grid_pixels(crop, grid: int) -> tuple[np.ndarray, np.ndarray]:
    """The pixel coordinates (columns, rows) of a ``grid`` x ``grid`` mesh over the crop's edges."""
    x0, y0, x1, y1 = crop
    return np.linspace(x0, x1, grid + 1), np.linspace(y0, y1, grid + 1)


def grid_rays(cam, crop, grid: int) -> np.ndarray:
    """Unit world-frame rays through the grid's pixel coordinates, row by row ((grid + 1)², 3)."""
    us, vs = grid_pixels(crop, grid)
    Kinv = np.linalg.inv(cam.K)
    rays = np.array([cam.R.T @ (Kinv @ np.array([u, v, 1.0])) for v in vs for u in us])
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    return rays


def seen_edge_on(rays: np.ndarray, normal: np.ndarray, max_deg: float = EDGE_ON_DEG) -> bool:
    """Whether some ray meets the plane more than ``max_deg`` from its normal."""
    return bool(np.abs(rays @ normal).min() < np.cos(np.radians(max_deg)))


def intersect_plane(origin: np.ndarray, rays: np.ndarray, point: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """Where the rays from ``origin`` meet the plane through ``point`` with ``normal``."""
    t = ((point - origin) @ normal) / (rays @ normal)
    return origin + rays * t[:, None]


def grid_quads(grid: int) -> list[tuple[int, int, int, int]]:
    """The grid's quads as vertex indices (row-major vertices, as :func:`grid_rays`)."""
    return [(j * (grid + 1) + i, j * (grid + 1) + i + 1, (j + 1) * (grid + 1) + i + 1, (j + 1) * (grid + 1) + i)
            for j in range(grid) for i in range(grid)]


def grid_uvs(crop, grid: int) -> list[tuple[float, float]]:
    """Texture coordinates of the grid's vertices in the crop's image; image row 0 is the texture's top."""
    x0, y0, x1, y1 = crop
    us, vs = grid_pixels(crop, grid)
    return [((u - x0) / (x1 - x0), 1.0 - (v - y0) / (y1 - y0)) for v in vs for u in us]


def vertices_behind(world: np.ndarray, cam, region: np.ndarray, crop, point: np.ndarray, normal: np.ndarray,
                    band_fraction: float = 0.04) -> np.ndarray:
    """Indices of the (world) vertices that project into the wing's pixels within a thin band around
    its plane: the band is ``band_fraction`` of the crop's size at the plane's depth, plus 0.05 mm."""
    uv, z = cam.project(world)
    x0, y0, x1, y1 = crop
    c, r = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    inside = (c >= x0) & (c < x1) & (r >= y0) & (r < y1)
    inside[inside] &= region[r[inside] - y0, c[inside] - x0]
    depth = float((point - cam.center) @ cam.R[2])
    band = band_fraction * depth * max(x1 - x0, y1 - y0) / cam.K[0, 0] + 0.05
    return np.flatnonzero(inside & (np.abs((world - point) @ normal) < band))


def wing_from_clicks(image: np.ndarray, specimen: np.ndarray, wing_points, body_points=(), lasso=None,
                     radius_px: float | None = None, iterations: int = 5) -> np.ndarray:
    """The wing's pixels (bool) in a view from a few clicks, refined by the cut-out: what the user marks
    in the Image Editor instead of typing a crop.

    ``image`` is the view's RGB (or RGBA) EDOF, ``specimen`` its mask (the cut-out's alpha > 0);
    ``wing_points`` are clicks on the wing and ``body_points`` optional clicks on what is not wing
    (the body, a leg), as (x, y) pixels. GrabCut separates the two by colour inside the specimen:
    everything off the specimen is surely not wing, a disc round each click surely what it says,
    the rest of the specimen possibly not wing. A ``lasso`` (polygon of (x, y)) limits the wing to
    its inside instead. The result is the part of GrabCut's wing connected to the wing clicks.
    """
    import cv2

    spec = np.asarray(specimen, bool)
    H, W = spec.shape
    pts = np.asarray(list(wing_points), float).reshape(-1, 2)
    if not len(pts):
        raise ValueError("mark the wing: at least one click on it")
    outside = [tuple(p) for p in pts if not (0 <= p[0] < W and 0 <= p[1] < H)]
    if outside:
        raise ValueError(f"click {outside[0]} lies outside the {W} x {H} image")
    off = [tuple(p) for p in pts if not spec[int(p[1]), int(p[0])]]
    if off:
        raise ValueError(f"click {off[0]} is off the specimen's cut-out: click on the wing itself")
    allowed = spec.copy()
    if lasso is not None:
        poly = np.round(np.asarray(lasso, float).reshape(-1, 2)).astype(np.int32)
        if len(poly) < 3:
            raise ValueError("a lasso needs at least three points")
        inside = np.zeros((H, W), np.uint8)
        cv2.fillPoly(inside, [poly], 1)
        allowed &= inside > 0
    r = int(round(radius_px if radius_px is not None else max(2.0, 0.006 * max(H, W))))
    gc = np.where(allowed, cv2.GC_PR_BGD, cv2.GC_BGD).astype(np.uint8)
    fg = np.zeros((H, W), np.uint8)
    for x, y in pts:
        cv2.circle(fg, (int(x), int(y)), r, 1, -1)
    bg = np.zeros((H, W), np.uint8)
    for x, y in np.asarray(list(body_points), float).reshape(-1, 2):
        cv2.circle(bg, (int(x), int(y)), r, 1, -1)
    gc[(bg > 0) & allowed] = cv2.GC_BGD
    gc[(fg > 0) & allowed] = cv2.GC_FGD
    # GrabCut on the specimen's box only (plus a margin): the dome is settled and costs time.
    rows, cols = np.nonzero(allowed)
    m = 8
    y0, y1, x0, x1 = max(rows.min() - m, 0), min(rows.max() + m + 1, H), max(cols.min() - m, 0), min(cols.max() + m + 1, W)
    rgb = np.asarray(image)[y0:y1, x0:x1, :3]
    if rgb.dtype != np.uint8:
        rgb = (rgb.astype(np.float32) / 257.0 + 0.5).astype(np.uint8)
    sub = np.ascontiguousarray(gc[y0:y1, x0:x1])
    if (sub == cv2.GC_PR_BGD).any():
        bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
        cv2.grabCut(np.ascontiguousarray(rgb[:, :, ::-1]), sub, None, bgd, fgd, iterations, cv2.GC_INIT_WITH_MASK)
    wing = np.zeros((H, W), bool)
    wing[y0:y1, x0:x1] = (sub == cv2.GC_FGD) | (sub == cv2.GC_PR_FGD)
    wing &= allowed
    # Only the parts the wing clicks are in: GrabCut may also take look-alike patches elsewhere.
    n, lab = cv2.connectedComponents(wing.astype(np.uint8), connectivity=8)
    keep = {int(lab[int(y), int(x)]) for x, y in pts} - {0}
    return np.isin(lab, list(keep)) if keep else wing & (fg > 0)


def membrane_region(membrane: np.ndarray, near=None, min_px: int = 20) -> np.ndarray:
    """The wing's pixels (bool) from masking's membrane label (``masks/<view>.membrane.png``): its
    largest region, or the one nearest ``near`` (an (x, y) click), so a view that shows both wings
    gives one plane per wing. Regions are the label's pixels joined across the veins (a 5 x 5
    closing: the veins are not membrane, but they are the wing's), holes filled."""
    import cv2

    m = (np.asarray(membrane) > 0).astype(np.uint8)
    if m.ndim != 2 or not m.any():
        raise ValueError("the membrane mask is empty: masking found no transparent membrane in this view")
    closed = cv2.morphologyEx(m, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5)))
    n, lab, stats, _ = cv2.connectedComponentsWithStats(closed, connectivity=8)
    areas = stats[1:, cv2.CC_STAT_AREA]
    candidates = [i + 1 for i in np.flatnonzero(areas >= min_px)] or [1 + int(np.argmax(areas))]
    if near is None:
        pick = max(candidates, key=lambda i: stats[i, cv2.CC_STAT_AREA])
    else:
        x, y = float(near[0]), float(near[1])
        H, W = m.shape
        if not (0 <= x < W and 0 <= y < H):
            raise ValueError(f"click ({x}, {y}) lies outside the {W} x {H} image")
        dist = {}
        for i in candidates:
            ys, xs = np.nonzero(lab == i)
            dist[i] = float(np.min((xs - x) ** 2 + (ys - y) ** 2))
        pick = min(dist, key=dist.get)
    region = (lab == pick).astype(np.uint8)
    # Holes (a vein crossing, a leg over the wing) filled: everything the region's outline encloses.
    cnts, _ = cv2.findContours(region, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(region, cnts, -1, 1, -1)
    return region > 0
