"""Mesh clean-up on Blender objects: remove the pin (cut on the mesh's arrays, swapped back in:
:func:`read_mesh_arrays`, :func:`write_mesh_arrays`), fill holes and smooth (bmesh).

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
    holes_left: list = field(default_factory=list)  # why each hole near the cut that stayed open did
    watertight: bool = False


def remove_pin(obj, options=None, fill: str | None = "centre") -> PinRemoval:
    """Cut the pin flush with the body, delete all of it outside the body, close the cut.

    Each cut (``scant_core.postprocess.pin.find_pin``) is the body's tangent plane where the pin
    leaves it; the faces beyond it within its radius (the shaft and the fillet the reconstruction
    grew round it) are deleted, and then every piece the deletion cut loose that lies wholly beyond
    the cut: the rest of the shaft however it wanders off the axis or breaks up, and the pin head.
    Nothing on the body side of a cut goes. ``fill`` closes the cut: "centre" (a fan from the
    centre), "fill" (one face, triangulated) or None.
    """
    from scant_core.postprocess.pin import PinOptions, find_pin
    from scant_core.postprocess.pin_cut import cut_pin_arrays

    require_mesh(obj)
    if obj.data.shape_keys:  # the arrays carry no shape keys: cut those meshes with bmesh
        v, f = mesh_arrays(obj)
        return cut_pin(obj, find_pin(v, f, options or PinOptions()), fill)
    arrays = read_mesh_arrays(obj)
    pin = find_pin(arrays.vertices, arrays.faces, options or PinOptions())
    return cut_pin_result(obj, cut_pin_arrays(arrays, pin, fill=bool(fill)), pin)


def cut_pin(obj, pin, fill: str | None = "centre") -> PinRemoval:
    """:func:`remove_pin`'s cut with bmesh on the main thread (seconds on a 10k-vertex scan): the way
    for a mesh with shape keys, which the arrays of :func:`read_mesh_arrays` do not carry, and the
    reference the array cut (``scant_core.postprocess.pin_cut.cut_pin_arrays``) is tested against."""
    bm = bmesh.new()
    bm.from_mesh(obj.data)
    for cut in pin.cuts:
        point, normal = pin.cut_plane(cut)
        co = np.array([x.co for x in bm.verts])
        near = pin.radial(co) < 1.5 * cut.radius + 0.2
        verts = [x for x, n in zip(bm.verts, near) if n]
        geom = list({e for x in verts for e in x.link_edges}) + list({g for x in verts for g in x.link_faces}) + verts
        bmesh.ops.bisect_plane(bm, geom=geom, dist=1e-6, plane_co=tuple(point), plane_no=tuple(normal))
        _split_at_radius(bm, pin, cut)
    # bmesh operators reuse element indices as scratch space: tag the vertices in a layer instead.
    tag = bm.verts.layers.int.new("scant_orig")
    for i, x in enumerate(bm.verts):
        x[tag] = i
    before = np.array([x.co for x in bm.verts])
    bm.faces.ensure_lookup_table()
    centres = np.array([x.calc_center_median() for x in bm.faces]) if len(bm.faces) else np.zeros((0, 3))
    doomed_faces = [bm.faces[i] for i in np.flatnonzero(pin.beyond_cut(centres))]
    touched = {x for g in doomed_faces for x in g.verts}
    bmesh.ops.delete(bm, geom=doomed_faces, context="FACES_ONLY")
    # Pieces left wholly beyond a cut: the shaft's rest (cut loose by the deletion, wherever it
    # wanders) and fragments near the axis (a pin head or shaft end the reconstruction split off).
    reach = max(2.0, 3.0 * max(c.radius for c in pin.cuts))
    close = 4.0 * pin.radius_mm
    fragments = 0
    doomed = []
    for comp in _components(list(bm.faces)):
        cverts = {x for g in comp for x in g.verts}
        pts = np.array([x.co for x in cverts])
        r = pin.radial(pts)
        for c in pin.cuts:
            if not (c.signed(pin, pts) > -1e-4).all():
                continue
            if (r < close).all() or ((r < reach).all() and not touched.isdisjoint(cverts)):
                doomed.extend(comp)
                fragments += 1
                break
    bmesh.ops.delete(bm, geom=doomed, context="FACES_ONLY")
    loose = [x for x in bm.verts if not x.link_faces]
    bmesh.ops.delete(bm, geom=loose, context="VERTS")
    loose_e = [e for e in bm.edges if not e.link_faces]
    bmesh.ops.delete(bm, geom=loose_e, context="EDGES")
    kept = np.zeros(len(before), bool)
    kept[[x[tag] for x in bm.verts]] = True
    bm.verts.layers.int.remove(tag)
    holes, left = 0, []
    if fill:
        limit = 1.2 * max(c.radius for c in pin.cuts) + 0.2

        def onto_cut(v):  # the fan's centre on the cut plane, so the patch is flush with the body
            p = np.array(v.co)
            cut = min(pin.cuts, key=lambda c: abs(c.signed(pin, p[None])[0]))
            point, normal = pin.cut_plane(cut)
            v.co = p - ((p - point) @ normal) * normal

        holes, left = _fill_boundaries(bm, fill, near=lambda pts: pin.radial(pts) < limit, place_centre=onto_cut)
    watertight = _bm_watertight(bm)
    bm.to_mesh(obj.data)
    bm.free()
    obj.data.update()
    removed = before[~kept]
    return PinRemoval(pin=pin, removed_vertices=len(removed), removed_fragments=fragments,
                      removed_points=removed, holes_filled=holes, holes_left=left, watertight=watertight)


# Attribute data types: the foreach key, the values per element, the numpy type.
_ATTRIBUTE_LAYOUT = {
    "FLOAT": ("value", 1, np.float32), "INT": ("value", 1, np.int32), "BOOLEAN": ("value", 1, bool),
    "INT8": ("value", 1, np.int8), "FLOAT_VECTOR": ("vector", 3, np.float32), "FLOAT2": ("vector", 2, np.float32),
    "FLOAT_COLOR": ("color", 4, np.float32), "BYTE_COLOR": ("color", 4, np.float32),
    "INT32_2D": ("value", 2, np.int32), "QUATERNION": ("value", 4, np.float32),
    "INT16_2D": ("value", 2, np.int16),
}


def read_mesh_arrays(obj):
    """The mesh as :class:`scant_core.postprocess.pin_cut.MeshArrays` (triangles: n-gons fanned), with its
    attributes on points, face corners and faces, and its vertex groups' weights as point values; on
    the main thread, fast (``foreach_get``), so the long work on them can run on a worker."""
    from scant_core.postprocess.pin_cut import MeshArrays

    me = obj.data
    v, _ = mesh_arrays(obj)
    nt = len(me.loop_triangles)
    tri = np.empty(nt * 3, dtype=np.int64)
    me.loop_triangles.foreach_get("vertices", tri)
    loops = np.empty(nt * 3, dtype=np.int64)
    me.loop_triangles.foreach_get("loops", loops)
    poly = np.empty(nt, dtype=np.int64)
    me.loop_triangles.foreach_get("polygon_index", poly)
    domains = {"POINT": ({}, None), "CORNER": ({}, loops), "FACE": ({}, poly)}
    for a in me.attributes:
        if a.name.startswith(".") or a.name == "position" or a.domain not in domains or a.data_type not in _ATTRIBUTE_LAYOUT:
            continue
        key, width, dtype = _ATTRIBUTE_LAYOUT[a.data_type]
        values = np.empty(len(a.data) * width, dtype=dtype)
        a.data.foreach_get(key, values)
        values = values.reshape((len(a.data), width) if width > 1 else -1)
        store, index = domains[a.domain]
        store[(a.name, a.data_type)] = values if index is None else values[index]
    point, corner, face = (domains[d][0] for d in ("POINT", "CORNER", "FACE"))
    corner = {k: x.reshape((nt, 3) + x.shape[1:]) for k, x in corner.items()}
    if obj.vertex_groups:
        weights = np.zeros((len(v), len(obj.vertex_groups)), np.float32)
        member = np.zeros((len(v), len(obj.vertex_groups)), bool)
        for vert in me.vertices:
            for g in vert.groups:
                weights[vert.index, g.group], member[vert.index, g.group] = g.weight, True
        point[("vertex groups", "WEIGHTS")], point[("vertex groups", "MEMBER")] = weights, member
    return MeshArrays(v, tri.reshape(-1, 3), point, corner, face)


def write_mesh_arrays(obj, arrays) -> None:
    """Replace the object's mesh data by ``arrays`` (from :func:`read_mesh_arrays`, changed on a worker)
    in one step: its attributes, UV maps (the active and render ones kept), vertex groups and
    materials come back; edges are rebuilt, and the edge flags (sharp, seam) of the edges that were
    there before are kept."""
    me = obj.data
    uv = me.uv_layers
    active_uv = uv.active.name if uv.active else None
    render_uv = next((u.name for u in uv if u.active_render), None)
    active_colour = me.color_attributes.active_color_name if me.color_attributes.active_color else None
    edge_flags = {}
    old_edges = np.empty(len(me.edges) * 2, dtype=np.int64)
    me.edges.foreach_get("vertices", old_edges)
    old_edges = np.sort(old_edges.reshape(-1, 2), axis=1)
    for a in me.attributes:
        if a.domain == "EDGE" and not a.name.startswith(".") and a.data_type == "BOOLEAN":
            values = np.empty(len(a.data), bool)
            a.data.foreach_get("value", values)
            if values.any():
                edge_flags[a.name] = values
    n_before = len(me.vertices)
    groups = [(g.name, g.lock_weight) for g in obj.vertex_groups]
    active_group = obj.vertex_groups.active_index
    me.clear_geometry()
    n, m = len(arrays.vertices), len(arrays.faces)
    me.vertices.add(n)
    me.vertices.foreach_set("co", arrays.vertices.astype(np.float32).ravel())
    me.loops.add(3 * m)
    me.loops.foreach_set("vertex_index", arrays.faces.astype(np.int32).ravel())
    me.polygons.add(m)
    me.polygons.foreach_set("loop_start", np.arange(0, 3 * m, 3, dtype=np.int32))
    me.update(calc_edges=True)
    domains = {"POINT": arrays.point, "CORNER": {k: x.reshape((3 * m,) + x.shape[2:]) for k, x in arrays.corner.items()},
               "FACE": arrays.face}
    for domain, store in domains.items():
        for (name, data_type), values in store.items():
            if data_type not in _ATTRIBUTE_LAYOUT:
                continue
            key, _, dtype = _ATTRIBUTE_LAYOUT[data_type]
            a = me.attributes.get(name) or me.attributes.new(name, data_type, domain)
            a.data.foreach_set(key, np.ascontiguousarray(values, dtype=dtype).ravel())
    if active_uv and active_uv in uv:
        uv.active = uv[active_uv]
    if render_uv and render_uv in uv:
        uv[render_uv].active_render = True
    if active_colour and active_colour in me.color_attributes:
        me.color_attributes.active_color = me.color_attributes[active_colour]
    if edge_flags:
        # An edge between two vertices that were joined before keeps its flags; new edges get none.
        new_edges = np.empty(len(me.edges) * 2, dtype=np.int64)
        me.edges.foreach_get("vertices", new_edges)
        ends = arrays.source[new_edges.reshape(-1, 2)]
        ends.sort(axis=1)
        n_old = n_before + 1  # keys of (old vertex, old vertex) pairs; -1 for a vertex the cut made
        old_key, new_key = old_edges[:, 0] * n_old + old_edges[:, 1], ends[:, 0] * n_old + ends[:, 1]
        order = np.argsort(old_key)
        pos = np.clip(np.searchsorted(old_key[order], new_key), 0, max(len(order) - 1, 0))
        match = (ends >= 0).all(axis=1) & (old_key[order][pos] == new_key) if len(order) else np.zeros(len(new_key), bool)
        for name, values in edge_flags.items():
            a = me.attributes.get(name) or me.attributes.new(name, "BOOLEAN", "EDGE")
            a.data.foreach_set("value", np.where(match, values[order][pos], False))
    if groups:
        weights = arrays.point[("vertex groups", "WEIGHTS")]
        member = arrays.point[("vertex groups", "MEMBER")]
        for j, (name, locked) in enumerate(groups):
            g = obj.vertex_groups.new(name=name)
            g.lock_weight = locked
            idx = np.flatnonzero(member[:, j])
            for w in np.unique(weights[idx, j]):  # one call per weight: a rigid bind has one
                g.add(idx[weights[idx, j] == w].tolist(), float(w), "REPLACE")
        obj.vertex_groups.active_index = active_group
    me.update()


def cut_pin_result(obj, res, pin) -> PinRemoval:
    """Write :func:`scant_core.postprocess.pin_cut.cut_pin_arrays`'s result into ``obj`` (main thread)."""
    write_mesh_arrays(obj, res.mesh)
    return PinRemoval(pin=pin, removed_vertices=len(res.removed_points), removed_fragments=res.removed_fragments,
                      removed_points=res.removed_points, holes_filled=res.holes_filled, holes_left=res.holes_left,
                      watertight=res.watertight)


def _split_at_radius(bm, pin, cut) -> int:
    """Split the faces beyond ``cut`` that straddle the pin's cylinder along it, so the faces
    deleted by their centres end at the cut's radius rather than at whichever triangle edge lies
    beyond it: a long sliver reaching out of the cylinder would otherwise take body surface with
    it (12 µm of the synthetic thorax with manifold3d 4's triangulation). Returns faces split."""
    bm.verts.index_update()
    edges = list(bm.edges)
    if not edges:
        return 0
    from scant_core.postprocess.pin_cut import cylinder_crossings

    co = np.array([v.co for v in bm.verts])
    ends = np.array([(e.verts[0].index, e.verts[1].index) for e in edges])
    keep, t = cylinder_crossings(co, ends, pin, cut)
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
            # face_split, not bmesh.ops.connect_verts: an operator call sets up flags on the whole
            # mesh (60 ms each on 10k vertices, 9 of Remove Pin's 15 s there), a split touches one face.
            try:
                bmesh.utils.face_split(f, new[0], new[1])
            except ValueError:  # already joined by an edge: nothing to split, as connect_verts skips it
                continue
            split += 1
    return split


def _boundary_loops(bm) -> list[list]:
    """Each hole's boundary as simple cycles of vertices in order, walked against the direction the
    neighbouring faces use, so a face made from them continues the surface's winding. Where two
    holes touch at a vertex (a pinch: four boundary edges there) the walk splits them into one
    simple cycle each, so a pinched hole is closed like any other."""
    boundary = [e for e in bm.edges if e.is_boundary]  # index order: the same loops every run
    # A boundary edge's one face runs a -> b; the face that closes it must run b -> a.
    out_edges: dict = {}
    for e in boundary:
        loop = e.link_loops[0]
        a, b = loop.vert, loop.link_loop_next.vert
        out_edges.setdefault(b, []).append(a)
    from scant_core.postprocess.pin_cut import simple_cycles

    return simple_cycles(out_edges, [e.link_loops[0].link_loop_next.vert for e in boundary])


@dataclass
class HoleFilling:
    filled: int
    left: list = field(default_factory=list)  # one line per hole left open: where it is and why
    watertight: bool = False

    def summary(self) -> str:
        msg = f"{self.filled} hole(s) filled; watertight: {'yes' if self.watertight else 'no'}"
        if self.left:
            msg += f"; {len(self.left)} left open: " + "; ".join(self.left[:3]) + (" ..." if len(self.left) > 3 else "")
        return msg


def _where(verts) -> str:
    c = np.mean([tuple(v.co) for v in verts], axis=0)
    return f"({c[0]:.2f}, {c[1]:.2f}, {c[2]:.2f})"


def _fill_boundaries(bm, mode: str, near=None, max_sides: int = 0, place_centre=None) -> tuple[int, list]:
    """Close boundary loops with one face each, then fan it from its centre ("centre") or
    triangulate it ("fill"); returns how many were closed and why each other one was not. The face
    is made directly rather than with bmesh's holes_fill, which silently makes nothing for a loop
    with a chord (an inner edge between two of its vertices), as a cut through a thin sliver of
    triangles leaves (manifold3d 4's unions have them where the pin enters the body). Triangulating
    such a loop could reuse the chord, so it is fanned instead."""
    filled, left = 0, []
    for verts in _boundary_loops(bm):
        if near is not None and not near(np.array([v.co for v in verts])).all():
            continue
        if max_sides and len(verts) > max_sides:
            left.append(f"{len(verts)}-sided hole at {_where(verts)}: more sides than the limit {max_sides}")
            continue
        on_loop = set(verts)
        chord = any(not e.is_boundary and e.other_vert(v) in on_loop for v in verts for e in v.link_edges)
        # The neighbouring face lends its material and smooth flag, as holes_fill would.
        edge = bm.edges.get(verts[:2])
        try:
            face = bm.faces.new(verts, edge.link_faces[0] if edge and edge.link_faces else None)
        except ValueError:
            left.append(f"{len(verts)}-sided hole at {_where(verts)}: a face on these vertices exists already "
                        "(a doubled surface); delete it and fill again")
            continue
        if mode == "centre" or chord or place_centre is not None:
            poked = bmesh.ops.poke(bm, faces=[face], center_mode="MEAN")
            if place_centre is not None:
                for v in poked["verts"]:
                    place_centre(v)
        else:
            tri = bmesh.ops.triangulate(bm, faces=[face], quad_method="BEAUTY", ngon_method="BEAUTY")
            bmesh.ops.beautify_fill(bm, faces=tri["faces"], edges=tri["edges"])
        filled += 1
    return filled, left


def _bm_watertight(bm) -> bool:
    return len(bm.edges) > 0 and all(len(e.link_faces) == 2 for e in bm.edges)


def fill_holes_report(obj, mode: str = "fill", max_sides: int = 0) -> HoleFilling:
    """Close every hole (boundary loop) with at most ``max_sides`` edges (0: any); say why any stayed
    open, and name what else keeps the mesh from being watertight (edges with three or more faces)."""
    require_mesh(obj)
    bm = bmesh.new()
    bm.from_mesh(obj.data)
    # No normal recalculation: each patch already follows its neighbours' winding, and recalculating
    # a reconstruction's several bodies turned one inside out (seed 4242: 214 mm³ became -53).
    n, left = _fill_boundaries(bm, mode, max_sides=max_sides)
    open_edges = [e for e in bm.edges if e.is_boundary]
    if open_edges and not left:
        left.append(f"{len(open_edges)} boundary edge(s) near {_where([v for e in open_edges for v in e.verts])} "
                    "form no closed loop")
    many = [e for e in bm.edges if len(e.link_faces) > 2]
    if many:
        left.append(f"{len(many)} edge(s) with three or more faces near {_where([v for e in many for v in e.verts])} "
                    "(non-manifold, not a hole): Mesh > Clean Up > Split Non-Manifold or remesh")
    watertight = _bm_watertight(bm)
    bm.to_mesh(obj.data)
    bm.free()
    obj.data.update()
    return HoleFilling(n, left, watertight)


def fill_holes(obj, mode: str = "fill", max_sides: int = 0) -> int:
    """Close every hole (boundary loop) with at most ``max_sides`` edges (0: any); returns how many."""
    return fill_holes_report(obj, mode, max_sides).filled


def is_watertight(obj) -> bool:
    """Every edge has exactly two faces (closed, manifold)."""
    bm = bmesh.new()
    bm.from_mesh(obj.data)
    ok = _bm_watertight(bm)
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
