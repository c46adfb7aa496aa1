"""The voxel and graph geometry under :mod:`scant_core.postprocess.autorig`: the filled voxel grid,
the body's opening, flat (wing) voxels, the limbs' centre lines (minimal paths through a distance
field), cutting a centre line into straight bones, and the body profile's narrowings."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage


@dataclass
class Branch:
    """A piece off the body: its centre line (base to tip, mm) and what it was taken for."""

    kind: str  # leg, antenna, wing, pin, crumb
    path: np.ndarray  # (N, 3) centre line, base first
    radius: np.ndarray  # (N,) local radius (mm) along the path
    voxels: np.ndarray  # (M, 3) voxel indices
    name: str = ""
    joints: list[np.ndarray] = field(default_factory=list)  # base, joint(s), tip

    @property
    def length_mm(self) -> float:
        return float(np.linalg.norm(np.diff(self.path, axis=0), axis=1).sum()) if len(self.path) > 1 else 0.0


def voxelise(vertices: np.ndarray, faces: np.ndarray, pitch: float) -> tuple[np.ndarray, np.ndarray]:
    """A filled occupancy grid (bool) of the mesh and the grid's origin (mm, centre of voxel 0).

    Inside by parity along Z (one ray per column; a voxel is inside where an odd number of the
    surface's crossings lie below its centre), united with the voxels the surface passes through
    so that tubes thinner than a voxel stay connected."""
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    lo = vertices.min(axis=0) - 2 * pitch
    shape = np.floor((vertices.max(axis=0) - lo) / pitch).astype(np.int64) + 3
    grid = np.zeros(shape, bool)
    n = int(np.clip(mesh.area / (pitch * pitch) * 4, 20_000, 4_000_000))
    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=0)
    idx = np.floor((np.vstack([pts, vertices]) - lo) / pitch).astype(np.int64)
    grid[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    # Rays a hair off the voxel centres' grid so that none runs exactly along an edge.
    i, j = np.meshgrid(np.arange(shape[0]), np.arange(shape[1]), indexing="ij")
    xy = lo[:2] + (np.c_[i.ravel(), j.ravel()] + 0.5 + np.array([1.3e-3, 2.9e-3])) * pitch
    origins = np.c_[xy, np.full(len(xy), lo[2] - pitch)]
    dirs = np.tile([0.0, 0.0, 1.0], (len(xy), 1))
    loc, ray, _ = mesh.ray.intersects_location(origins, dirs, multiple_hits=True)
    crossings = np.zeros(shape, np.int32)
    k = np.clip(np.ceil((loc[:, 2] - lo[2]) / pitch - 0.5).astype(np.int64), 0, shape[2] - 1)
    np.add.at(crossings, (i.ravel()[ray], j.ravel()[ray], k), 1)
    inside = (np.cumsum(crossings, axis=2) % 2) == 1
    # A ray that grazes an edge counts a crossing once too often or too few: its column is then
    # inside all the way up (a one-voxel spike out of the model that a limb's tip can run into).
    # On a closed surface every column crosses it an even number of times; an odd column takes the
    # majority of its neighbour columns instead.
    odd = (crossings.sum(axis=2) % 2) == 1
    if odd.any():
        ring = np.ones((3, 3, 1), np.int32)
        ring[1, 1, 0] = 0
        good = np.broadcast_to(~odd[:, :, None], shape)
        votes = ndimage.convolve((inside & good).astype(np.int32), ring, mode="constant")
        voters = ndimage.convolve(good.astype(np.int32), ring, mode="constant")
        inside[odd] = (2 * votes >= np.maximum(voters, 1))[odd]
    grid |= inside
    return grid, lo + 0.5 * pitch


def opening(edt_vox: np.ndarray, radius_vox: float) -> np.ndarray:
    """Morphological opening by a ball: every voxel a ball of ``radius_vox`` inside the solid reaches
    (``edt_vox``: the solid's distance transform, in voxels)."""
    core = edt_vox >= radius_vox
    if not core.any():
        return core
    return ndimage.distance_transform_edt(~core) <= radius_vox


def smooth_path(path: np.ndarray, k: int = 2) -> np.ndarray:
    if len(path) < 2 * k + 2:
        return path
    out = ndimage.uniform_filter1d(path, 2 * k + 1, axis=0, mode="nearest")
    out[0], out[-1] = path[0], path[-1]
    return out


def breakpoints(path: np.ndarray, radius: np.ndarray, n_segments: int) -> list[int]:
    """Indices that cut ``path`` into ``n_segments`` straight pieces: the least squared distance of
    the path to the polyline through them, with a small reward where the thickness steps (a thin
    tarsus after a stout tibia)."""
    n = len(path)
    if n < n_segments + 1:
        return list(np.linspace(0, n - 1, n_segments + 1).round().astype(int))
    # cost[i, j]: squared distances of points i..j to the line through both, from prefix sums of
    # the points and their outer products (every pair at once).
    s0 = np.arange(n + 1, dtype=float)
    s1 = np.vstack([np.zeros(3), np.cumsum(path, axis=0)])
    s2 = np.concatenate([np.zeros((1, 3, 3)), np.cumsum(path[:, :, None] * path[:, None, :], axis=0)])
    i, j = np.triu_indices(n, 1)
    cnt, S1, S2 = s0[j + 1] - s0[i], s1[j + 1] - s1[i], s2[j + 1] - s2[i]
    a = path[i]
    u = path[j] - a
    u /= np.linalg.norm(u, axis=1, keepdims=True) + 1e-12
    # sum |q - a|^2 - ((q - a) . u)^2, expanded
    tot = np.trace(S2, axis1=1, axis2=2) - 2 * np.einsum("pk,pk->p", a, S1) + cnt * np.einsum("pk,pk->p", a, a)
    M = S2 - np.einsum("pk,pl->pkl", a, S1) - np.einsum("pk,pl->pkl", S1, a) + cnt[:, None, None] * np.einsum(
        "pk,pl->pkl", a, a)
    cost = np.full((n, n), np.inf)
    cost[i, j] = np.maximum(tot - np.einsum("pk,pkl,pl->p", u, M, u), 0.0)
    # Thickness step at each index: a joint is where the radius before and after differ.
    w = max(2, n // 10)
    step = np.zeros(n)
    for i in range(w, n - w):
        step[i] = abs(np.median(radius[i - w:i]) - np.median(radius[i:i + w]))
    scale = float(np.median(cost[np.isfinite(cost)])) + 1e-9
    bonus = step / (step.max() + 1e-9) * scale * 0.5
    lo = max(1, n // 8)  # no piece shorter than an eighth of the branch
    best, cuts = np.inf, None
    if n_segments == 2:
        for i in range(lo, n - lo):
            c = cost[0, i] + cost[i, n - 1] - bonus[i]
            if c < best:
                best, cuts = c, [i]
    else:
        for i in range(lo, n - 2 * lo):
            for j in range(i + lo, n - lo):
                c = cost[0, i] + cost[i, j] + cost[j, n - 1] - bonus[i] - bonus[j]
                if c < best:
                    best, cuts = c, [i, j]
    return [0, *cuts, n - 1]


# --------------------------------------------------------------------------- rigging


def components(mask: np.ndarray) -> list[np.ndarray]:
    lab, n = ndimage.label(mask, structure=np.ones((3, 3, 3)))
    if n == 0:
        return []
    vox = np.argwhere(lab > 0)
    order = np.argsort(lab[tuple(vox.T)], kind="stable")
    vox = vox[order]
    cuts = np.flatnonzero(np.diff(lab[tuple(vox.T)])) + 1
    return np.split(vox, cuts)


def plate_voxels(mask: np.ndarray, w: int) -> np.ndarray:
    """Voxels of ``mask`` whose neighbours within a (2w+1) cube lie in a plane: the two largest
    spreads alike and the third small (a wing), where a tube has one large spread."""
    out = np.zeros(mask.shape, bool)
    if not mask.any():
        return out
    lo = np.maximum(np.argwhere(mask).min(axis=0) - w, 0)
    hi = np.argwhere(mask).max(axis=0) + w + 1
    sub = mask[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]].astype(np.float32)
    size = 2 * w + 1
    # float32 on coordinates about the middle: half the time, and spreads of a few voxels squared
    # stay well above the rounding of squares of at most a few hundred.
    g = (np.indices(sub.shape) - (np.array(sub.shape)[:, None, None, None] // 2)).astype(np.float32)
    m0 = ndimage.uniform_filter(sub, size, mode="constant")
    pts = np.argwhere(sub > 0)
    n0 = m0[tuple(pts.T)]
    m1 = [ndimage.uniform_filter(sub * g[a], size, mode="constant")[tuple(pts.T)] / n0 for a in range(3)]
    cov = np.empty((len(pts), 3, 3), np.float64)
    for a in range(3):
        for b in range(a, 3):
            m2 = ndimage.uniform_filter(sub * g[a] * g[b], size, mode="constant")[tuple(pts.T)] / n0
            cov[:, a, b] = cov[:, b, a] = m2 - m1[a] * m1[b]
    ev = np.linalg.eigvalsh(cov)  # ascending
    flat = (ev[:, 1] > 0.25 * ev[:, 2]) & (ev[:, 0] < 0.3 * ev[:, 1]) & (n0 * size ** 3 > size * size)
    out[tuple((pts[flat] + lo).T)] = True
    return out


def extend_over_gaps(b: Branch, pieces: list[np.ndarray], mm, h: float, reach_mm: float) -> None:
    """Append to ``b`` the loose pieces that lie ahead of its tip, nearest first: within ``reach_mm``
    of the tip and inside a narrow cone about the direction of its last millimetre."""
    while pieces:
        tip = b.path[-1]
        back = b.path[max(0, len(b.path) - 1 - max(3, int(1.0 / h)))]
        d = tip - back
        if np.linalg.norm(d) < 1e-9:
            return
        d = d / np.linalg.norm(d)
        best, pick = reach_mm, None
        for i, vox in enumerate(pieces):
            q = mm(vox) - tip
            along = q @ d
            gap = np.linalg.norm(q, axis=1)
            j = int(gap.argmin())
            off = np.linalg.norm(q[j] - along[j] * d)
            if gap[j] < best and along[j] > -h and off < 0.35 * gap[j] + 2 * h:
                best, pick = float(gap[j]), i
        if pick is None:
            return
        vox = pieces.pop(pick)
        q = mm(vox)
        order = np.argsort((q - tip) @ d)
        # One point per voxel step along the piece: its voxels binned by their distance ahead.
        ahead = ((q - tip) @ d)[order]
        bins = np.floor(ahead / h).astype(int)
        _, first = np.unique(bins, return_index=True)
        line = np.array([q[order][bins == bins[k]].mean(axis=0) for k in first])
        b.path = np.vstack([b.path, line])
        b.radius = np.concatenate([b.radius, np.full(len(line), h)])
        b.voxels = np.vstack([b.voxels, vox])


def trace_limbs(solid, body, sources, plate, edt, h, mm, min_len: float, avoid=None) -> list[Branch]:
    """Legs, antennae and the pin as the longest paths out of the body (TEASAR-like centre lines).

    One shortest-path search from the ``sources`` voxels of the body through the solid, each step's cost raised near
    the surface so that paths keep to the middle of a limb (and raised on wings, which a path may
    cross but should not follow). The farthest voxel is a tip; its path back to the body is a
    branch; the voxels around that path are claimed, and the next farthest unclaimed voxel is the
    next tip. A path that runs into a branch already found, or is short, is a bump, not a branch.
    Unlike thinning, this still finds a leg that the reconstruction has fused to the body or a wing
    along part of its length. ``avoid``: voxels a path may cross only at a high price (the abdomen,
    once the waist is known: a hind leg fused to its flank would otherwise leave the body there, far
    from its root on the thorax)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra
    from scipy.spatial import cKDTree

    ijk = np.argwhere(solid)
    n = len(ijk)
    lut = -np.ones(solid.shape, np.int64)
    lut[tuple(ijk.T)] = np.arange(n)
    r = edt[tuple(ijk.T)]
    penalty = 1.0 + 2.0 * h / np.maximum(r, h) + 2.0 * plate[tuple(ijk.T)]
    if avoid is not None:
        penalty = penalty + 8.0 * avoid[tuple(ijk.T)]
    rows, cols, wts = [], [], []
    for off in np.argwhere(np.ones((3, 3, 3))) - 1:
        if tuple(off) <= (0, 0, 0):  # each neighbour pair once
            continue
        q = ijk + off
        ok = np.all(q < solid.shape, axis=1) & np.all(q >= 0, axis=1)
        j = np.full(n, -1)
        j[ok] = lut[tuple(q[ok].T)]
        k = np.flatnonzero(j >= 0)
        rows.append(k)
        cols.append(j[k])
        wts.append(np.linalg.norm(off) * h * 0.5 * (penalty[k] + penalty[j[k]]))
    g = coo_matrix((np.concatenate(wts), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)).tocsr()
    src = np.flatnonzero(sources[tuple(ijk.T)])
    dist, pred, _ = dijkstra(g, directed=False, indices=src, return_predecessors=True, min_only=True)
    free = np.isfinite(dist) & ~body[tuple(ijk.T)]
    claimed = ~free
    owner = -np.ones(n, np.int64)  # which branch claimed a voxel
    outside = np.flatnonzero(free)
    on_plate = plate[tuple(ijk.T)]
    tree = cKDTree(mm(ijk[outside])) if len(outside) else None
    branches: list[Branch] = []
    for _ in range(400):
        cand = np.where(claimed | on_plate, -1.0, dist)  # a wing's rim is no limb's tip
        t = int(cand.argmax())
        if cand[t] < 0.5 * min_len:  # nothing left that could hold a branch
            break
        path = [t]
        while pred[path[-1]] >= 0 and not body[tuple(ijk[path[-1]])] and owner[path[-1]] < 0:
            path.append(int(pred[path[-1]]))
        path = np.array(path[::-1])  # base first
        pts = mm(ijk[path])
        length = float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())
        reach = 2.5 * float(np.median(r[path])) + 2 * h
        near = np.unique(np.concatenate([outside[j] for j in tree.query_ball_point(pts, reach)])) \
            if tree is not None else np.zeros(0, np.int64)
        near = near[~claimed[near]]
        grown = owner[path[0]] >= 0  # ran into a branch already found: a bump on it
        claimed[path] = True
        claimed[near] = True
        if length < min_len or grown:
            if grown:
                owner[near] = owner[path[0]]
            continue
        near = near[~on_plate[near]]  # a wing the limb passes stays wing
        owner[path] = owner[near] = len(branches)
        branches.append(Branch("limb", pts, r[path], ijk[np.union1d(path, near)]))
    return branches


def tube_owner(points: np.ndarray, heads: np.ndarray, tails: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """For each point, the segment (``heads[k]`` to ``tails[k]``) whose tube of ``radii[k]`` holds it,
    the one it lies deepest in (least distance over radius) where tubes overlap; -1 in none."""
    best = np.full(len(points), np.inf)
    owner = -np.ones(len(points), np.int64)
    for k, (a, b, r) in enumerate(zip(heads, tails, radii)):
        ab = b - a
        t = np.clip((points - a) @ ab / max(float(ab @ ab), 1e-12), 0.0, 1.0)
        depth = np.linalg.norm(points - a - t[:, None] * ab, axis=1) / r
        take = (depth <= 1.0) & (depth < best)
        best[take], owner[take] = depth[take], k
    return owner


def deepest_narrowing(profile: np.ndarray, t: np.ndarray, lo: float, hi: float) -> float:
    """The deepest constriction of the body's cross-section profile between ``lo`` and ``hi``."""
    best, at = -np.inf, 0.5 * (lo + hi)
    for i in np.flatnonzero((t > lo) & (t < hi)):
        depth = min(profile[:i + 1].max(), profile[i:].max()) - profile[i]
        if depth > best:
            best, at = depth, float(t[i])
    return at


def knee_along_tibia(path: np.ndarray, radius: np.ndarray, cuts: list[int], solid: np.ndarray,
                     origin: np.ndarray, h: float) -> np.ndarray:
    """The knee where the tibia's own straight line leaves the solid, or the traced knee.

    A reconstruction fills the angle between a femur and its tibia with a web (what no camera
    saw between them), and the centre line cuts across the web, well below the knee. The tibia's
    far part is free of it: its line, fitted on the distal 60 % of the traced tibia and walked back
    from the ankle through the solid, runs up the tibia to the knee and leaves the model at the knee's
    outer surface; the knee is a tibia radius inside that. Kept only where it lies beyond the traced
    knee and at most one traced tibia further (a gap in the model along the line, or a line that runs
    on into a wing, is no knee). A leg traced wrongly (on a visual-hull-like model that fuses a hind
    leg with the abdomen) has no tibia to follow, and its knee stays wrong."""
    tibia = path[cuts[1]:cuts[2] + 1]
    traced = path[cuts[1]]
    if len(tibia) < 5:
        return traced
    far = tibia[int(0.4 * len(tibia)):]
    mid = far.mean(axis=0)
    u = np.linalg.svd(far - mid, full_matrices=False)[2][0]
    ankle = path[cuts[2]]
    if u @ (traced - ankle) < 0:
        u = -u  # from the ankle towards the knee
    start = mid + ((ankle - mid) @ u) * u
    reach = float((traced - start) @ u)
    if reach <= 2 * h:
        return traced
    steps = np.arange(0.0, 2 * reach + 3 * h, 0.5 * h)
    ijk = np.round((start + steps[:, None] * u - origin) / h).astype(np.int64)
    ok = np.all((ijk >= 0) & (ijk < solid.shape), axis=1)
    inside = np.zeros(len(steps), bool)
    inside[ok] = solid[tuple(ijk[ok].T)]
    # The first gap longer than two voxels past half the traced tibia ends the walk.
    last, out = 0.0, 0
    for s, is_in in zip(steps, inside):
        if is_in:
            last, out = s, 0
        elif s > 0.5 * reach:
            out += 1
            if out * 0.5 * h > 2 * h:
                break
    knee = last - float(np.median(radius[cuts[1]:cuts[2] + 1]))
    if knee < reach or knee > 2 * reach:
        return traced
    return start + knee * u
