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


def _boundary_loops(bm) -> list[list]:
    """Closed chains of boundary edges (edges with one face)."""
    boundary = {e for e in bm.edges if e.is_boundary}
    loops = []
    while boundary:
        e = boundary.pop()
        loop, stack = [e], [e]
        while stack:
            cur = stack.pop()
            for vert in cur.verts:
                for nxt in vert.link_edges:
                    if nxt in boundary:
                        boundary.discard(nxt)
                        loop.append(nxt)
                        stack.append(nxt)
        loops.append(loop)
    return loops


def _fill_boundaries(bm, mode: str, near=None, max_sides: int = 0) -> int:
    filled = 0
    for loop in _boundary_loops(bm):
        if max_sides and len(loop) > max_sides:
            continue
        if near is not None:
            pts = np.array([v.co for e in loop for v in e.verts])
            if not near(pts).all():
                continue
        res = bmesh.ops.holes_fill(bm, edges=loop, sides=0)
        new_faces = res["faces"]
        if not new_faces:
            continue
        if mode == "centre":
            bmesh.ops.poke(bm, faces=new_faces, center_mode="MEAN")
        else:
            tri = bmesh.ops.triangulate(bm, faces=new_faces, quad_method="BEAUTY", ngon_method="BEAUTY")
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
    of plain Laplacian smoothing. Boundary vertices stay where they are.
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
        bm.verts.index_update()
        idx = np.array([v.index for v in verts])
        ends = np.array([(e.verts[0].index, e.verts[1].index) for e in bm.edges]).reshape(-1, 2)
        i, j = np.r_[ends[:, 0], ends[:, 1]], np.r_[ends[:, 1], ends[:, 0]]
        deg = np.maximum(np.bincount(i, minlength=len(bm.verts)), 1)[:, None]
        co = np.array([v.co for v in bm.verts])
        lam, mu = factor, -factor / (1.0 - 0.1 * factor)  # pass band k_PB = 0.1
        for _ in range(iterations):
            for w in (lam, mu):
                total = np.stack([np.bincount(i, co[j, k], len(co)) for k in range(3)], axis=1)
                co[idx] += w * (total[idx] / deg[idx] - co[idx])
        for v, c in zip(verts, co[idx]):
            v.co = c
    else:
        bm.free()
        raise PostprocessError(f"unknown smoothing method {method!r} (allowed: laplacian, taubin)")
    bm.to_mesh(obj.data)
    bm.free()
    obj.data.update()
    return len(verts)
