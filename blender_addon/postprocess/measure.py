"""Morphometric and gauge-block measurements on Blender meshes, in millimetres whatever the unit scale."""

from __future__ import annotations

import json
from pathlib import Path

import bmesh
import bpy
import numpy as np

from scant_core.project import ProjectPaths

from .mesh import PostprocessError, require_mesh
from .scene import world_arrays


def mm_per_unit(scene) -> float:
    """Millimetres per Blender unit: the scene's unit scale (1 unit = scale_length metres)."""
    return float(scene.unit_settings.scale_length) * 1000.0


def add_step(obj, step: str) -> None:
    """Note a clean-up step on the object (``scant_steps``), for the measurement rows."""
    done = [x for x in str(obj.get("scant_steps", "")).split(";") if x]
    if not done or done[-1] != step:  # pressing a button twice is one step
        done.append(step)
    obj["scant_steps"] = ";".join(done)


def steps(obj) -> str:
    return str(obj.get("scant_steps", ""))


def evaluated_arrays(obj, scene=None) -> tuple[np.ndarray, np.ndarray]:
    """World-space vertices (mm) and triangles of the mesh as the user sees it: the pose, the
    modifiers and the object's transform applied (``obj.evaluated_get(depsgraph)``)."""
    require_mesh(obj)
    dg = bpy.context.evaluated_depsgraph_get()
    ev = obj.evaluated_get(dg)
    me = ev.to_mesh()
    try:
        v = np.empty(len(me.vertices) * 3)
        me.vertices.foreach_get("co", v)
        me.calc_loop_triangles()
        t = np.empty(len(me.loop_triangles) * 3, dtype=np.int64)
        me.loop_triangles.foreach_get("vertices", t)
    finally:
        ev.to_mesh_clear()
    M = np.array(ev.matrix_world)
    v = v.reshape(-1, 3) @ M[:3, :3].T + M[:3, 3]
    return v * mm_per_unit(scene or bpy.context.scene), t.reshape(-1, 3)


def group_vertices(obj, count: int | None = None) -> dict[str, np.ndarray]:
    """Vertex indices (weight over 0.5) of each vertex group. Taken from the mesh's own data, which
    numbers vertices as the evaluated mesh does while the modifiers only deform (an armature); none
    when a modifier changed the vertex count."""
    me = obj.data
    if count is not None and count != len(me.vertices):
        return {}
    members: dict[int, list[int]] = {g.index: [] for g in obj.vertex_groups}
    for vert in me.vertices:
        for ge in vert.groups:
            if ge.group in members and ge.weight > 0.5:
                members[ge.group].append(vert.index)
    return {g.name: np.array(members[g.index], np.int64) for g in obj.vertex_groups}


def area_and_volume(obj, scene=None) -> tuple[float, float | None]:
    """Surface area (mm²) and enclosed volume (mm³; None unless the mesh is watertight) as posed."""
    from scant_core.postprocess.measure import enclosed_volume, is_closed, is_oriented, surface_area

    v, f = evaluated_arrays(obj, scene)
    if not len(f):
        raise PostprocessError(f"{obj.name}: the mesh has no faces to measure")
    return surface_area(v, f), (enclosed_volume(v, f) if is_closed(f) and is_oriented(f) else None)


def selected_indices(obj) -> np.ndarray:
    require_mesh(obj)
    bm = bmesh.new()
    bm.from_mesh(obj.data)
    idx = np.array([v.index for v in bm.verts if v.select], np.int64)
    bm.free()
    return idx


def selected_points(obj, scene=None) -> np.ndarray:
    """Positions (mm, as posed) of the selected vertices."""
    idx = selected_indices(obj)
    v, _ = evaluated_arrays(obj, scene)
    if len(v) != len(obj.data.vertices):  # a modifier changed the topology: the rest positions
        M = np.array(obj.matrix_world)
        co = np.array([obj.data.vertices[i].co for i in idx]).reshape(-1, 3)
        return (co @ M[:3, :3].T + M[:3, 3]) * mm_per_unit(scene or bpy.context.scene)
    return v[idx]


def distance_mm(a, b, scene=None) -> float:
    """Distance between two points already in mm (``selected_points``)."""
    return float(np.linalg.norm(np.asarray(a, float) - np.asarray(b, float)))


def picked_distance(obj, scene=None) -> float:
    """Distance between the two selected vertices of a mesh, in mm, as posed."""
    pts = selected_points(obj, scene)
    if len(pts) != 2:
        raise PostprocessError(f"select exactly two vertices to measure between (selected: {len(pts)})")
    return distance_mm(pts[0], pts[1])


def measurement_rows(obj, scene=None, distance_name: str = "distance") -> tuple[list[dict], list[str]]:
    """Rows for the posed mesh (``scant_core.postprocess.measure.morphometry``) and notes on what
    was not measured (no volume for an open mesh)."""
    from scant_core.postprocess.measure import morphometry

    v, f = evaluated_arrays(obj, scene)
    if not len(f):
        raise PostprocessError(f"{obj.name}: the mesh has no faces to measure")
    groups = group_vertices(obj, len(v))
    pts = selected_points(obj, scene)
    named = {distance_name or "distance": (pts[0], pts[1])} if len(pts) == 2 else {}
    return morphometry(v, f, groups, named)


def export_measurements(obj, path: Path, specimen: str | None = None, scene=None, distance_name: str = "distance"):
    """Write the object's measurements to a CSV, one row each, replacing the specimen's earlier
    rows for the same quantities; returns (path, rows, notes)."""
    from scant_core.postprocess.measure import write_measurements_csv

    name = specimen or obj.get("scant_specimen") or obj.name
    rows, notes = measurement_rows(obj, scene, distance_name)
    out = write_measurements_csv(Path(bpy.path.abspath(str(path))), name, rows, steps=steps(obj))
    return out, rows, notes


def gauge_inputs(obj, project: Path | None = None, nominal_mm: list[float] | None = None, scene=None,
                 use_ground_truth: bool = False):
    """What Gauge Steps needs from Blender, read on the main thread: ``(v, tops, truth, nominal_mm)``,
    the world vertices (mm), the tread tops' points (or None) and, for the ground truth's treads,
    ``(truth mesh path, world vertex normals)``. :func:`gauge_rows` does the rest without ``bpy``.

    The tread top faces come from vertex groups ``gauge_0`` (the lowest, the
    reference), ``gauge_1``, ... (marked by hand on a real scan). Only with
    ``use_ground_truth`` (benchmarks and tests) do they come from the synthetic
    project's ``ground_truth/`` when the mesh has no such groups.
    """
    from scant_core.postprocess.measure import natural_sorted

    require_mesh(obj)
    v = world_arrays(obj)[0] * mm_per_unit(scene or bpy.context.scene)
    by_name = {g.name: g for g in obj.vertex_groups if g.name.startswith("gauge_")}
    groups = [by_name[n] for n in natural_sorted(by_name)]  # gauge_2 before gauge_10
    if groups:
        if not nominal_mm or len(nominal_mm) != len(groups) - 1:
            raise PostprocessError(f"{len(groups)} gauge groups need {len(groups) - 1} nominal step heights")
        members = {g.index: [] for g in groups}
        for vert in obj.data.vertices:
            for ge in vert.groups:
                if ge.group in members and ge.weight > 0.5:
                    members[ge.group].append(vert.index)
        return v, [v[members[g.index]] for g in groups], None, list(nominal_mm)
    if project is None or not use_ground_truth:
        raise PostprocessError("mark the tread tops as vertex groups gauge_0, gauge_1, ... (a synthetic project's "
                               "true treads: 'Synthetic ground truth', for benchmarks and tests only)")
    spec = ProjectPaths(project).gt_specimen
    info = json.loads(spec.read_text()) if spec.exists() else {}
    if info.get("kind") != "gauge_blocks":
        raise PostprocessError(f"{spec}: not a gauge-block scene; mark the tread tops as vertex groups gauge_0, ...")
    truth = (ProjectPaths(project).gt_mesh, _vertex_normals_world(obj))
    return v, None, truth, list(nominal_mm or info["steps_mm"])


def gauge_rows(v, tops, truth, nominal_mm):
    """Step heights from :func:`gauge_inputs` (numpy only: Gauge Steps runs it on a worker thread);
    returns (rows, text table)."""
    from scant_core.meshio import read_labelled_ply
    from scant_core.postprocess.measure import (
        format_gauge_table, gauge_regions_from_truth, measure_steps, region_points)

    if truth is not None:
        gv, gf, gl, names = read_labelled_ply(truth[0])
        tops = [region_points(v, truth[1], r) for r in gauge_regions_from_truth(gv, gf, gl, names)]
    rows = measure_steps(tops, list(nominal_mm))
    return rows, format_gauge_table(rows)


def gauge_table(obj, project: Path | None = None, nominal_mm: list[float] | None = None, scene=None,
                use_ground_truth: bool = False):
    """Step heights of a gauge-block model; returns (rows, text table) (:func:`gauge_inputs`)."""
    return gauge_rows(*gauge_inputs(obj, project, nominal_mm, scene, use_ground_truth))


def _vertex_normals_world(obj) -> np.ndarray:
    me = obj.data
    n = np.empty(len(me.vertices) * 3)
    me.vertices.foreach_get("normal", n)
    n = n.reshape(-1, 3) @ np.array(obj.matrix_world)[:3, :3].T
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
