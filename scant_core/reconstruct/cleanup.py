"""Mesh clean-up with pymeshlab: fragments, non-manifold edges, holes, Taubin smoothing, decimation.

pymeshlab's filters are the well-kept C++ ones MeshLab uses; each step is
named in the result so a report can say what changed. (pymeshlab and bpy
both ship Embree: in a process that also imports bpy, import bpy first.)
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np


@dataclass
class CleanupOptions:
    min_component_fraction: float = 0.01  # drop pieces whose diameter is below this fraction of the whole's
    # (mask specks make blobs of a voxel or two; a tarsus cut off by a narrow joint is far larger)
    max_hole_edges: int = 200  # close holes up to this many boundary edges
    taubin_steps: int = 10  # Taubin λ|μ smoothing: removes the voxel staircase without shrinking
    taubin_lambda: float = 0.5
    taubin_mu: float = -0.53
    target_faces: int = 60_000  # decimate to this many faces (0: keep); xatlas time grows with faces
    # Pin fragments: a separate piece lying wholly within this distance of the pin axis (the frame's Z
    # axis, x = y = 0), with less than ``pin_fragment_fraction`` of the largest piece's area, is a bit
    # of the pin the frame or the photo step cut off (its head above the body, a stub below) and is
    # removed. Pieces off the axis (a cut-off tarsus) are kept whatever their size. 0: keep them all.
    pin_fragment_radius_mm: float = 1.5
    pin_fragment_fraction: float = 0.05
    # Decimation refuses collapses that would change the topology. Without that, a thin part's tube
    # (a tarsus a few voxels across) was collapsed to a line, the repairs removed its non-manifold
    # edges and the tip came off: 3 of 8 legs cut on the demo, 2-6 across poses a hair apart. The
    # carving's voxel-sized tunnels, which topology-changing collapses used to close, are closed in
    # the carving instead (carve.py, ``CarveOptions.close_voxels``).
    preserve_topology: bool = True


@dataclass
class CleanupResult:
    vertices: np.ndarray
    faces: np.ndarray
    steps: list[dict] = field(default_factory=list)
    watertight: bool = False
    seconds: float = 0.0


def clean_mesh(vertices: np.ndarray, faces: np.ndarray, options: CleanupOptions | None = None) -> CleanupResult:
    import pymeshlab
    import trimesh

    opt = options or CleanupOptions()
    t0 = time.perf_counter()
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=np.asarray(vertices, np.float64),
                               face_matrix=np.asarray(faces, np.int32)))
    steps = []

    def step(name, fn, **kw):
        before = ms.current_mesh().face_number()
        fn(**kw)
        steps.append({"step": name, "faces_before": before, "faces_after": ms.current_mesh().face_number()})

    step("merge close vertices", ms.meshing_merge_close_vertices)
    step("remove duplicate faces", ms.meshing_remove_duplicate_faces)
    step("remove small components", ms.meshing_remove_connected_component_by_diameter,
         mincomponentdiag=pymeshlab.PercentageValue(opt.min_component_fraction * 100), removeunref=True)
    step("repair non-manifold edges", ms.meshing_repair_non_manifold_edges)
    step("repair non-manifold vertices", ms.meshing_repair_non_manifold_vertices)
    step("close holes", ms.meshing_close_holes, maxholesize=opt.max_hole_edges, newfaceselected=False)
    if opt.taubin_steps:
        step("Taubin smoothing", ms.apply_coord_taubin_smoothing, lambda_=opt.taubin_lambda, mu=opt.taubin_mu,
             stepsmoothnum=opt.taubin_steps)
    if opt.target_faces and ms.current_mesh().face_number() > opt.target_faces:
        ms.set_selection_none()  # with any face selected the decimation silently does nothing
        step("quadric decimation", ms.meshing_decimation_quadric_edge_collapse, targetfacenum=opt.target_faces,
             preservenormal=True, qualitythr=0.5, planarquadric=True, preservetopology=opt.preserve_topology)
    # Decimation (and a hull's pinched spots) can leave non-manifold edges; removing them opens holes,
    # and a hole whose fill would self-intersect is left open by default. Repeat until closed.
    # A hole whose rim touches itself is never closed as it is: after the first attempt, the faces
    # round any rim left are removed too, so the next fill sees a simple loop.
    repaired = False
    for attempt in range(6):
        topo = ms.get_topological_measures()
        twisted = _misoriented(ms.current_mesh().face_matrix())
        if topo["non_two_manifold_edges"] == 0 and topo["non_two_manifold_vertices"] == 0 \
                and topo["boundary_edges"] == 0 and not twisted.any():
            break
        if twisted.any():
            # A patch whose faces run against their neighbours (a hole filled across a rim that
            # touched itself): no flip orients it, so it goes with a ring round it and the hole it
            # leaves is closed at once. On the demo: 74 faces at 12 spots, and the model's winding was
            # inconsistent (trimesh's is_volume false).
            m = ms.current_mesh()
            v_, f_ = m.vertex_matrix(), m.face_matrix()
            ring = np.zeros(len(v_), bool)
            ring[f_[twisted].ravel()] = True
            drop = ring[f_].any(axis=1)
            ms.clear()
            ms.add_mesh(pymeshlab.Mesh(vertex_matrix=v_, face_matrix=f_[~drop]))
            steps.append({"step": f"remove misoriented patches ({attempt + 1})", "faces_before": len(f_),
                          "faces_after": int((~drop).sum())})
            step(f"remove unreferenced vertices ({attempt + 1})", ms.meshing_remove_unreferenced_vertices)
            step(f"close holes ({attempt + 1})", ms.meshing_close_holes, maxholesize=opt.max_hole_edges,
                 newfaceselected=False, selfintersection=False)
            repaired = True
            continue
        if attempt and topo["boundary_edges"]:
            ms.compute_selection_from_mesh_border()
            ms.apply_selection_dilatation()
            step(f"open stubborn hole rims ({attempt + 1})", ms.meshing_remove_selected_faces)
            ms.set_selection_none()
        step(f"repair non-manifold edges ({attempt + 1})", ms.meshing_repair_non_manifold_edges)
        step(f"repair non-manifold vertices ({attempt + 1})", ms.meshing_repair_non_manifold_vertices)
        step(f"close holes ({attempt + 1})", ms.meshing_close_holes, maxholesize=opt.max_hole_edges * (attempt + 1),
             newfaceselected=False, selfintersection=attempt == 0)
        step(f"remove unreferenced vertices ({attempt + 1})", ms.meshing_remove_unreferenced_vertices)
        repaired = True
    if repaired:  # repairs leave slivers behind
        step("remove small components (after repairs)", ms.meshing_remove_connected_component_by_diameter,
             mincomponentdiag=pymeshlab.PercentageValue(opt.min_component_fraction * 100), removeunref=True)
    m = ms.current_mesh()
    v, f = m.vertex_matrix().copy(), m.face_matrix().astype(np.int64).copy()
    if opt.pin_fragment_radius_mm > 0 and len(f):
        keep = _not_pin_fragments(v, f, opt.pin_fragment_radius_mm, opt.pin_fragment_fraction)
        steps.append({"step": "remove pin fragments", "faces_before": len(f), "faces_after": int(keep.sum())})
        if not keep.all():
            used = np.unique(f[keep])
            remap = np.full(len(v), -1, np.int64)
            remap[used] = np.arange(len(used))
            v, f = v[used], remap[f[keep]]
    tm = trimesh.Trimesh(v, f, process=False)
    if not tm.is_watertight:  # tiny holes pymeshlab leaves (e.g. three edges round a pinched vertex)
        tm = trimesh.Trimesh(v, f, process=True)
        trimesh.repair.fill_holes(tm)
        steps.append({"step": "fill remaining holes (trimesh)", "faces_before": len(f), "faces_after": len(tm.faces)})
        v, f = np.asarray(tm.vertices), np.asarray(tm.faces, np.int64)
    if tm.is_watertight and tm.volume < 0:
        f = f[:, ::-1].copy()
        tm = trimesh.Trimesh(v, f, process=False)
    return CleanupResult(v, f, steps, bool(tm.is_watertight), time.perf_counter() - t0)


def _misoriented(f: np.ndarray) -> np.ndarray:
    """Faces that traverse an edge in the same direction as another face does (a consistently
    oriented closed surface traverses each edge once each way)."""
    f = np.asarray(f, np.int64)
    if not len(f):
        return np.zeros(0, bool)
    d = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    key = d[:, 0] * (int(f.max()) + 1) + d[:, 1]
    _, inv, count = np.unique(key, return_inverse=True, return_counts=True)
    twice = count[inv] > 1
    return twice.reshape(3, -1).any(axis=0)


def _not_pin_fragments(v: np.ndarray, f: np.ndarray, radius_mm: float, fraction: float) -> np.ndarray:
    """Faces to keep: all but those of separate pieces (sharing no vertex with the rest) that lie
    wholly within ``radius_mm`` of the Z axis and have under ``fraction`` of the largest piece's area."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = len(v)
    g = coo_matrix((np.ones(2 * len(f)), (np.r_[f[:, 0], f[:, 1]], np.r_[f[:, 1], f[:, 2]])), shape=(n, n))
    _, comp = connected_components(g, directed=False)
    fc = comp[f[:, 0]]
    tri = v[f]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    piece_area = np.bincount(fc, weights=area, minlength=comp.max() + 1)
    r = np.hypot(v[:, 0], v[:, 1])
    piece_r = np.zeros(comp.max() + 1)
    np.maximum.at(piece_r, comp, r)
    fragment = (piece_r <= radius_mm) & (piece_area < fraction * piece_area.max())
    return ~fragment[fc]
