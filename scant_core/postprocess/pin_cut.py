"""The pin's cut on a triangle mesh's arrays (:func:`cut_pin_arrays`), after :func:`~scant_core.postprocess.pin.find_pin`.

The add-on used to cut with bmesh on Blender's main thread (seconds of frozen UI on a 10k-vertex
scan); this is the same cut on a triangle mesh's arrays, so it runs on a worker thread and Blender
only swaps the mesh's data in at the end. Every attribute the caller hands in is carried through:
per-vertex and per-corner values are interpolated where an edge is split (nearest end for integers
and flags), per-face values are copied to the pieces.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .pin import PinModel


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


def simple_cycles(out_edges: dict, starts) -> list[list]:
    """Boundary edges (``out_edges``: vertex -> the vertices its edges lead to, consumed) walked into
    simple cycles of three or more, from each of ``starts`` in turn: where a walk meets its own path
    (a pinch, or its start) the cycle is cut off it. Vertices are any hashable (indices, bmesh verts):
    the add-on's hole filling walks its holes with this too."""
    loops = []
    for start in starts:
        if not out_edges.get(start):
            continue
        path, at, v = [start], {start: 0}, start
        while out_edges.get(v):
            nxt = out_edges[v].pop()
            if nxt in at:  # a cycle closes: cut it off the path (a pinch, or the start again)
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
    return simple_cycles(out_edges, starts)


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


def cylinder_crossings(vertices: np.ndarray, edges: np.ndarray, pin, cut) -> tuple[np.ndarray, np.ndarray]:
    """For each edge (E x 2 vertex indices) wholly beyond ``cut``: whether it crosses the cut's cylinder
    round the pin's axis, and where (the fraction t from its first vertex). |radial(p + t (q - p))| = R
    is a quadratic in t on the components across the axis; an edge with one end inside the cylinder
    and one outside has exactly one root in (0, 1) (the larger when the first end is inside). The array
    cut and the add-on's bmesh cut both split there."""
    R, a = cut.radius, pin.axis_direction
    beyond = (cut.signed(pin, vertices) >= -1e-6)[edges].all(axis=1)
    p, q = vertices[edges[:, 0]] - pin.axis_point, vertices[edges[:, 1]] - pin.axis_point
    u, d = p - np.outer(p @ a, a), q - p
    w = d - np.outer(d @ a, a)
    A, B, C = (w * w).sum(1), 2 * (u * w).sum(1), (u * u).sum(1) - R * R
    straddles = beyond & (A > 1e-18) & (C * (((u + w) ** 2).sum(1) - R * R) < 0)
    root = np.sqrt(np.maximum(B * B - 4 * A * C, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(C < 0, (-B + root) / (2 * A), (-B - root) / (2 * A))
    return straddles & (t > 1e-4) & (t < 1 - 1e-4), t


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
        ok, t = cylinder_crossings(m.vertices, edges, pin, cut)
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
