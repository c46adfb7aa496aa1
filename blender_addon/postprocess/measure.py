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


def area_and_volume(obj, scene=None) -> tuple[float, float]:
    """Surface area (mm²) and enclosed volume (mm³) of a mesh object in world space."""
    from scant_core.postprocess.measure import enclosed_volume, surface_area

    require_mesh(obj)
    s = mm_per_unit(scene or bpy.context.scene)
    v, f = world_arrays(obj)
    if not len(f):
        raise PostprocessError(f"{obj.name}: the mesh has no faces to measure")
    return surface_area(v, f) * s * s, enclosed_volume(v, f) * s ** 3


def selected_points(obj) -> np.ndarray:
    """World positions of the selected vertices (in edit mode or as stored)."""
    require_mesh(obj)
    bm = bmesh.new()
    bm.from_mesh(obj.data)
    M = np.array(obj.matrix_world)
    pts = np.array([v.co for v in bm.verts if v.select]).reshape(-1, 3)
    bm.free()
    return pts @ M[:3, :3].T + M[:3, 3]


def distance_mm(a, b, scene=None) -> float:
    return float(np.linalg.norm(np.asarray(a, float) - np.asarray(b, float))) * mm_per_unit(scene or bpy.context.scene)


def picked_distance(obj, scene=None) -> float:
    """Distance between the two selected vertices of a mesh, in mm."""
    pts = selected_points(obj)
    if len(pts) != 2:
        raise PostprocessError(f"select exactly two vertices to measure between (selected: {len(pts)})")
    return distance_mm(pts[0], pts[1], scene)


def measurement_rows(obj, scene=None) -> list[dict]:
    area, volume = area_and_volume(obj, scene)
    rows = [{"quantity": "surface_area", "value": f"{area:.4f}", "unit": "mm^2"},
            {"quantity": "volume", "value": f"{volume:.4f}", "unit": "mm^3"}]
    pts = selected_points(obj)
    if len(pts) == 2:
        rows.append({"quantity": "distance", "value": f"{distance_mm(pts[0], pts[1], scene):.4f}", "unit": "mm",
                     "detail": "between the two selected vertices"})
    return rows


def export_measurements(obj, path: Path, specimen: str | None = None, scene=None) -> Path:
    """Append area, volume (and a picked distance) for the object to a CSV named for the specimen."""
    from scant_core.postprocess.measure import write_measurements_csv

    name = specimen or obj.get("scant_specimen") or obj.name
    return write_measurements_csv(Path(bpy.path.abspath(str(path))), name, measurement_rows(obj, scene))


def gauge_table(obj, project: Path | None = None, nominal_mm: list[float] | None = None, scene=None,
                use_ground_truth: bool = False):
    """Step heights of a gauge-block model; returns (rows, text table).

    The tread top faces come from vertex groups ``gauge_0`` (the lowest, the
    reference), ``gauge_1``, ... (marked by hand on a real scan). Only with
    ``use_ground_truth`` (benchmarks and tests) do they come from the synthetic
    project's ``ground_truth/`` when the mesh has no such groups.
    """
    from scant_core.meshio import read_labelled_ply
    from scant_core.postprocess.measure import (
        format_gauge_table, gauge_regions_from_truth, measure_steps, region_points)

    require_mesh(obj)
    s = mm_per_unit(scene or bpy.context.scene)
    v, _ = world_arrays(obj)
    v = v * s
    groups = sorted((g for g in obj.vertex_groups if g.name.startswith("gauge_")), key=lambda g: g.name)
    if groups:
        if not nominal_mm or len(nominal_mm) != len(groups) - 1:
            raise PostprocessError(f"{len(groups)} gauge groups need {len(groups) - 1} nominal step heights")
        members = {g.index: [] for g in groups}
        for vert in obj.data.vertices:
            for ge in vert.groups:
                if ge.group in members and ge.weight > 0.5:
                    members[ge.group].append(vert.index)
        tops = [v[members[g.index]] for g in groups]
    else:
        if project is None or not use_ground_truth:
            raise PostprocessError("mark the tread tops as vertex groups gauge_0, gauge_1, ... (a synthetic project's "
                                   "true treads: 'Synthetic ground truth', for benchmarks and tests only)")
        spec = ProjectPaths(project).gt_specimen
        info = json.loads(spec.read_text()) if spec.exists() else {}
        if info.get("kind") != "gauge_blocks":
            raise PostprocessError(f"{spec}: not a gauge-block scene; mark the tread tops as vertex groups gauge_0, ...")
        gv, gf, gl, names = read_labelled_ply(ProjectPaths(project).gt_mesh)
        regions = gauge_regions_from_truth(gv, gf, gl, names)
        normals = _vertex_normals_world(obj)
        tops = [region_points(v, normals, r) for r in regions]
        nominal_mm = nominal_mm or info["steps_mm"]
    rows = measure_steps(tops, list(nominal_mm))
    return rows, format_gauge_table(rows)


def _vertex_normals_world(obj) -> np.ndarray:
    me = obj.data
    n = np.empty(len(me.vertices) * 3)
    me.vertices.foreach_get("normal", n)
    n = n.reshape(-1, 3) @ np.array(obj.matrix_world)[:3, :3].T
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
