"""Bring a scan project into Blender: the model in millimetres, the scan's cameras, their EDOF images.

Blender units are set to millimetres (1 unit = 1 mm, ``scale_length`` 0.001),
so the model's coordinates are the scan's specimen frame unchanged: the pin
along +Z through the origin. The OBJ is imported without axis conversion for
that reason (the GLB is in glTF's Y-up frame, and glTF readers take its
millimetre values for metres).
"""

from __future__ import annotations

import json
from pathlib import Path

import bpy
import numpy as np
from mathutils import Matrix

from scant_core.project import ProjectPaths

from .mesh import PostprocessError

CAMERA_COLLECTION = "scan cameras"


def use_millimetres(scene) -> None:
    us = scene.unit_settings
    us.system = "METRIC"
    us.length_unit = "MILLIMETERS"
    us.scale_length = 0.001


def blender_camera_matrix(R, C) -> Matrix:
    """OpenCV world-to-camera rotation and centre -> a Blender camera's world matrix (looks down -Z, Y up)."""
    M = np.eye(4)
    M[:3, :3] = np.asarray(R, float).T @ np.diag([1.0, -1.0, -1.0])
    M[:3, 3] = np.asarray(C, float)
    return Matrix([list(map(float, row)) for row in M])


def set_camera_intrinsics(cam_data, K, width: int, height: int, sensor_width_mm: float) -> None:
    """Focal length and principal point of a pinhole K as Blender lens, sensor and shift."""
    K = np.asarray(K, float)
    cam_data.sensor_fit = "HORIZONTAL"
    cam_data.sensor_width = sensor_width_mm
    cam_data.sensor_height = sensor_width_mm * height / width
    cam_data.lens = K[0, 0] * sensor_width_mm / width
    # Shifts are in units of the larger image side; a positive shift moves the frame right (up), so
    # the optical axis lands left of (below) the image centre. Image y runs down, Blender's up.
    side = max(width, height)
    cam_data.shift_x = (width / 2 - K[0, 2]) / side
    cam_data.shift_y = (K[1, 2] - height / 2) / side


def import_model(project: Path, name: str = "specimen"):
    """Import ``model/specimen.obj`` (texture and all) in mm; returns the mesh object."""
    project = Path(bpy.path.abspath(str(project)))
    obj_path = ProjectPaths(project).model_file("obj", name)
    if not obj_path.exists():
        raise PostprocessError(f"{obj_path}: no reconstructed model; run `scant reconstruct {project}` first")
    use_millimetres(bpy.context.scene)
    before = set(bpy.data.objects)
    bpy.ops.wm.obj_import(filepath=str(obj_path), forward_axis="Y", up_axis="Z")
    new = [o for o in bpy.data.objects if o not in before and o.type == "MESH"]
    if not new:
        raise PostprocessError(f"{obj_path}: the OBJ holds no mesh")
    obj = new[0]
    obj.name = name
    # OBJ splits vertices along UV seams; weld them (UVs live on face corners and survive), so the
    # mesh is one closed surface again for pin removal, hole filling and volume.
    import bmesh

    bm = bmesh.new()
    bm.from_mesh(obj.data)
    bmesh.ops.remove_doubles(bm, verts=bm.verts, dist=1e-5)
    bm.to_mesh(obj.data)
    bm.free()
    obj["scant_project"] = str(project)
    return obj


def import_cameras(project: Path, link_images: bool = True) -> list:
    """One Blender camera per scan view, in a 'scan cameras' collection, with its EDOF image linked.

    Each camera gets the view's focal length, sensor width, principal point
    and pose; the render resolution is set to the images' size. The EDOF
    image is the camera's background image (seen through the camera in the
    viewport) and is named in the camera's ``scant_image`` property.
    """
    from scant_core.poses import load_cameras_json
    from scant_core.project import ProjectPaths

    project = Path(bpy.path.abspath(str(project)))
    path = ProjectPaths(project).cameras_json
    if not path.exists():
        raise PostprocessError(f"{path}: no scan cameras; run `scant poses {project}` first")
    cams = load_cameras_json(path)  # validates; the raw file adds the sensor and the image paths
    data = json.loads(path.read_text())
    scene = bpy.context.scene
    use_millimetres(scene)
    coll = bpy.data.collections.get(CAMERA_COLLECTION) or bpy.data.collections.new(CAMERA_COLLECTION)
    if coll.name not in scene.collection.children:
        scene.collection.children.link(coll)
    sensor_w = float(data["sensor"]["width_mm"])
    made = []
    for v in data["views"]:
        name = f"cam {v['view']}"
        old = bpy.data.objects.get(name)
        if old is not None:
            bpy.data.objects.remove(old)
        pc = cams[v["view"]]
        cam = bpy.data.cameras.new(name)
        set_camera_intrinsics(cam, pc.K, pc.width, pc.height, sensor_w)
        dist = float(np.linalg.norm(pc.center))
        cam.clip_start, cam.clip_end = max(0.1, dist * 0.05), dist * 10
        obj = bpy.data.objects.new(name, cam)
        obj.matrix_world = blender_camera_matrix(pc.R, pc.center)
        obj["scant_view"] = v["view"]
        obj["scant_image"] = str(project / v["image"])
        coll.objects.link(obj)
        if link_images and (project / v["image"]).exists():
            img = bpy.data.images.load(str(project / v["image"]), check_existing=True)
            bg = cam.background_images.new()
            bg.image = img
            cam.show_background_images = True
        made.append(obj)
    if made:
        first = data["views"][0]
        scene.render.resolution_x, scene.render.resolution_y = first["width"], first["height"]
        scene.render.resolution_percentage = 100
        scene.camera = made[0]
    return made


def scan_camera(view: str):
    """The imported camera of a view, or a clear error."""
    obj = bpy.data.objects.get(f"cam {view}")
    if obj is None:
        cams = [o for o in bpy.data.objects if "scant_view" in o]
        if not cams:
            raise PostprocessError("no scan cameras in the scene; import the scan's cameras first")
        raise PostprocessError(f"no scan camera for view {view!r} (have {len(cams)}, e.g. {cams[0]['scant_view']})")
    return obj


def world_arrays(obj) -> tuple[np.ndarray, np.ndarray]:
    """World-space vertices and triangles of a mesh object."""
    from .mesh import mesh_arrays

    v, f = mesh_arrays(obj)
    M = np.array(obj.matrix_world)
    return v @ M[:3, :3].T + M[:3, 3], f
