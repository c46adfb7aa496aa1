"""Mesh clean-up on Blender objects with bmesh: remove the pin, fill holes, smooth.

Plain functions (the operators and the tests call the same ones). They work
in the object's local coordinates, which for an imported scan model are the
scan's specimen frame in millimetres (the pin along +Z through the origin).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import bmesh
import bpy
import numpy as np


class PostprocessError(RuntimeError):
    """A one-line, user-facing reason why a post-processing step cannot run."""


def require_mesh(obj) -> bpy.types.Object:
    if obj is None or obj.type != "MESH":
        raise PostprocessError("select a mesh object first (the imported specimen)")
    if obj.mode != "OBJECT":
        bpy.ops.object.mode_set(mode="OBJECT")
    return obj


def mesh_arrays(obj) -> tuple[np.ndarray, np.ndarray]:
    """Local vertex coordinates and triangles (n-gons fanned) of a mesh object."""
    me = obj.data
    v = np.empty(len(me.vertices) * 3)
    me.vertices.foreach_get("co", v)
    me.calc_loop_triangles()
    t = np.empty(len(me.loop_triangles) * 3, dtype=np.int64)
    me.loop_triangles.foreach_get("vertices", t)
    return v.reshape(-1, 3), t.reshape(-1, 3)


def _components(faces) -> list[list]:
    """Face sets connected through shared edges."""
    seen, out = set(), []
    for f in faces:
        if f.index in seen:
            continue
        stack, comp = [f], []
        seen.add(f.index)
        while stack:
            g = stack.pop()
            comp.append(g)
            for e in g.edges:
                for h in e.link_faces:
                    if h.index not in seen:
                        seen.add(h.index)
                        stack.append(h)
        out.append(comp)
    return out


@dataclass
class PinRemoval:
    pin: object  # scant_core.postprocess.pin.PinModel
    removed_vertices: int
    removed_fragments: int
    removed_points: np.ndarray = field(repr=False)  # local coordinates of every deleted vertex
    holes_filled: int = 0


def remove_pin(obj, options=None, fill: str | None = "centre") -> PinRemoval:
    """Cut the pin where it enters the body, delete it and its floating fragments, close the cut.

    Only faces within the pin's radius beyond each cut are deleted, and then
    only components that lie wholly beyond a cut near the axis (the rest of
    the shaft, the pin head); nothing of the specimen outside the pin's radius
    goes. ``fill`` closes the cut: "centre" (collapse to the centre), "fill"
    (one face, triangulated) or None.
    """
    from scant_core.postprocess.pin import PinOptions, find_pin

    require_mesh(obj)
    o = options or PinOptions()
    v, f = mesh_arrays(obj)
    pin = find_pin(v, f, o)
    bm = bmesh.new()
    bm.from_mesh(obj.data)
    a, p0 = pin.axis_direction, pin.axis_point
    for cut in pin.cuts:
        co = np.array([x.co for x in bm.verts])
        near = pin.radial(co) < 2.0 * cut.radius
        verts = [x for x, n in zip(bm.verts, near) if n]
        geom = list({e for x in verts for e in x.link_edges}) + list({g for x in verts for g in x.link_faces}) + verts
        bmesh.ops.bisect_plane(bm, geom=geom, dist=1e-6, plane_co=tuple(p0 + a * cut.height), plane_no=tuple(a))
        _split_at_radius(bm, pin, cut)
    # bmesh operators reuse element indices as scratch space: tag the vertices in a layer instead.
    tag = bm.verts.layers.int.new("scant_orig")
    for i, x in enumerate(bm.verts):
        x[tag] = i
    before = np.array([x.co for x in bm.verts])
    bm.faces.ensure_lookup_table()
    centres = np.array([x.calc_center_median() for x in bm.faces]) if len(bm.faces) else np.zeros((0, 3))
    doomed_faces = set(np.flatnonzero(pin.beyond_cut(centres)))
    bmesh.ops.delete(bm, geom=[bm.faces[i] for i in doomed_faces], context="FACES_ONLY")
    # Floating fragments: components wholly beyond a cut, near the axis (shaft ends, the pin head).
    margin = 4.0 * max(c.radius for c in pin.cuts)
    fragments = 0
    doomed = []
    for comp in _components(list(bm.faces)):
        pts = np.array([x.co for g in comp for x in g.verts])
        if pin.beyond_cut(pts, margin).all():
            doomed.extend(comp)
            fragments += 1
    bmesh.ops.delete(bm, geom=doomed, context="FACES_ONLY")
    loose = [x for x in bm.verts if not x.link_faces]
    bmesh.ops.delete(bm, geom=loose, context="VERTS")
    loose_e = [e for e in bm.edges if not e.link_faces]
    bmesh.ops.delete(bm, geom=loose_e, context="EDGES")
    kept = np.zeros(len(before), bool)
    kept[[x[tag] for x in bm.verts]] = True
    bm.verts.layers.int.remove(tag)
    holes = 0
    if fill:
        holes = _fill_boundaries(bm, fill, near=lambda pts: pin.radial(pts) < 2.0 * max(c.radius for c in pin.cuts))
    bm.to_mesh(obj.data)
    bm.free()
    obj.data.update()
    removed = before[~kept]
    return PinRemoval(pin=pin, removed_vertices=len(removed), removed_fragments=fragments,
                      removed_points=removed, holes_filled=holes)


def _split_at_radius(bm, pin, cut) -> int:
    """Split the faces beyond ``cut`` that straddle the pin's cylinder along it, so the faces
    deleted by their centres end at the cut's radius rather than at whichever triangle edge lies
    beyond it: a long sliver reaching out of the cylinder would otherwise take body surface with
    it (12 µm of the synthetic thorax with manifold3d 4's triangulation). Returns faces split."""
    R, a = cut.radius, pin.axis_direction
    bm.verts.index_update()
    edges = list(bm.edges)
    if not edges:
        return 0
    co = np.array([v.co for v in bm.verts])
    ends = np.array([(e.verts[0].index, e.verts[1].index) for e in edges])
    beyond = ((pin.height(co) - cut.height) * cut.direction >= -1e-6)[ends].all(axis=1)
    # |radial(p + t (q - p))| = R, a quadratic in t on the components across the axis; an edge with
    # one end inside the cylinder and one outside has exactly one root in (0, 1).
    p, q = co[ends[:, 0]] - pin.axis_point, co[ends[:, 1]] - pin.axis_point
    u, d = p - np.outer(p @ a, a), q - p
    w = d - np.outer(d @ a, a)
    A, B, C = (w * w).sum(1), 2 * (u * w).sum(1), (u * u).sum(1) - R * R
    straddles = beyond & (A > 1e-18) & (C * (((u + w) ** 2).sum(1) - R * R) < 0)
    root = np.sqrt(np.maximum(B * B - 4 * A * C, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(C < 0, (-B + root) / (2 * A), (-B - root) / (2 * A))  # inside end first: the larger root
    keep = straddles & (t > 1e-4) & (t < 1 - 1e-4)
    crossing = [(edges[i], float(t[i])) for i in np.flatnonzero(keep)]
    touched: dict = {}
    for e, t in crossing:
        faces = list(e.link_faces)
        _, v = bmesh.utils.edge_split(e, e.verts[0], t)
        for f in faces:
            touched.setdefault(f, []).append(v)
    split = 0
    for f, new in touched.items():
        if len(new) == 2 and f.is_valid:
            bmesh.ops.connect_verts(bm, verts=new)
            split += 1
    return split


def _boundary_loops(bm) -> list[list]:
    """Each closed chain of boundary edges (edges with one face) as its vertices in order, walked
    against the direction the neighbouring faces use, so a face made from them continues the
    surface's winding. Pinched chains (a vertex on four boundary edges) are left out."""
    boundary = [e for e in bm.edges if e.is_boundary]  # index order: the same loops every run
    # A boundary edge's one face runs a -> b; the face that closes it must run b -> a.
    step = {}
    for e in boundary:
        loop = e.link_loops[0]
        a, b = loop.vert, loop.link_loop_next.vert
        if b in step:
            step[b] = None  # a pinch: two boundary chains meet here
        else:
            step[b] = a
    loops, seen = [], set()
    for e in boundary:
        start = e.link_loops[0].link_loop_next.vert
        if start in seen:
            continue
        chain, v = [], start
        while v is not None and v not in seen:
            seen.add(v)
            chain.append(v)
            v = step.get(v)
        if v is start and len(chain) >= 3:
            loops.append(chain)
    return loops


def _fill_boundaries(bm, mode: str, near=None, max_sides: int = 0) -> int:
    """Close boundary loops with one face each, then fan it from its centre ("centre") or
    triangulate it ("fill"). The face is made directly rather than with bmesh's holes_fill, which
    silently makes nothing for a loop with a chord (an inner edge between two of its vertices), as
    a cut through a thin sliver of triangles leaves (manifold3d 4's unions have them where the pin
    enters the body). Triangulating such a loop could reuse the chord, so it is fanned instead."""
    filled = 0
    for verts in _boundary_loops(bm):
        if max_sides and len(verts) > max_sides:
            continue
        if near is not None and not near(np.array([v.co for v in verts])).all():
            continue
        on_loop = set(verts)
        chord = any(not e.is_boundary and e.other_vert(v) in on_loop for v in verts for e in v.link_edges)
        # The neighbouring face lends its material and smooth flag, as holes_fill would.
        face = bm.faces.new(verts, bm.edges.get(verts[:2]).link_faces[0])
        if mode == "centre" or chord:
            bmesh.ops.poke(bm, faces=[face], center_mode="MEAN")
        else:
            tri = bmesh.ops.triangulate(bm, faces=[face], quad_method="BEAUTY", ngon_method="BEAUTY")
            bmesh.ops.beautify_fill(bm, faces=tri["faces"], edges=tri["edges"])
        filled += 1
    return filled


def fill_holes(obj, mode: str = "fill", max_sides: int = 0) -> int:
    """Close every hole (boundary loop) with at most ``max_sides`` edges (0: any); returns how many."""
    require_mesh(obj)
    bm = bmesh.new()
    bm.from_mesh(obj.data)
    n = _fill_boundaries(bm, mode, max_sides=max_sides)
    bmesh.ops.recalc_face_normals(bm, faces=bm.faces)
    bm.to_mesh(obj.data)
    bm.free()
    obj.data.update()
    return n


def is_watertight(obj) -> bool:
    """Every edge has exactly two faces (closed, manifold)."""
    bm = bmesh.new()
    bm.from_mesh(obj.data)
    ok = len(bm.edges) > 0 and all(len(e.link_faces) == 2 for e in bm.edges)
    bm.free()
    return ok


def smooth(obj, method: str = "taubin", iterations: int = 10, factor: float = 0.5,
           selected_only: bool = False) -> int:
    """Laplacian (volume-preserving, bmesh) or Taubin (lambda/mu) smoothing; returns vertices moved.

    Taubin alternates a shrinking step (lambda) with an inflating one (mu,
    slightly larger in magnitude), which removes noise without the shrinkage
    of plain Laplacian smoothing (``scant_core.postprocess.smooth.taubin_smooth``
    on the vertex array). Boundary vertices stay where they are.
    """
    require_mesh(obj)
    bm = bmesh.new()
    bm.from_mesh(obj.data)
    verts = [v for v in bm.verts if (v.select or not selected_only) and not v.is_boundary]
    if not verts:
        bm.free()
        raise PostprocessError("nothing to smooth: no vertices selected" if selected_only else "the mesh is empty")
    if method == "laplacian":
        for _ in range(iterations):
            bmesh.ops.smooth_laplacian_vert(bm, verts=verts, lambda_factor=factor, lambda_border=0.0,
                                            use_x=True, use_y=True, use_z=True, preserve_volume=True)
    elif method == "taubin":
        from scant_core.postprocess.smooth import taubin_smooth

        bm.verts.index_update()
        idx = np.array([v.index for v in verts])
        ends = np.array([(e.verts[0].index, e.verts[1].index) for e in bm.edges]).reshape(-1, 2)
        co = taubin_smooth(np.array([v.co for v in bm.verts]), ends, idx, iterations, factor)
        for v, c in zip(verts, co[idx]):
            v.co = c
    else:
        bm.free()
        raise PostprocessError(f"unknown smoothing method {method!r} (allowed: laplacian, taubin)")
    bm.to_mesh(obj.data)
    bm.free()
    obj.data.update()
    return len(verts)
