"""Bring a scan project into Blender: the model in millimetres, the scan's cameras, their EDOF images;
and turn what was brought in on a turntable (or orbit a camera about it) for outreach renders.

Blender units are set to millimetres (1 unit = 1 mm, ``scale_length`` 0.001),
so the model's coordinates are the scan's specimen frame unchanged: the pin
along +Z through the origin. The OBJ is imported without axis conversion for
that reason (the GLB is in glTF's Y-up frame, and glTF readers take its
millimetre values for metres).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import bpy
import numpy as np
from mathutils import Matrix, Vector

from scant_core.project import ProjectPaths

from .mesh import PostprocessError

CAMERA_COLLECTION = "scan cameras"


def select_only(obj, view_layer=None) -> None:
    """Make ``obj`` the one selected and active object (what an operator leaves after making it)."""
    view_layer = view_layer or bpy.context.view_layer
    for o in view_layer.objects:
        o.select_set(False)
    obj.select_set(True)
    view_layer.objects.active = obj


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


# --- Turntables: the specimen turning in front of a still camera, or a camera orbiting a still specimen.

TURNTABLE = "turntable"
TURNTABLE_CAMERA = "scant turntable camera"


def turntable_roots(objects) -> list:
    """The objects to turn for a selection: each selected object's top parent (a rigged mesh's
    armature, a wing plane's rig), once each; scanner lighting, scan cameras and the turntable's own
    pivot and camera are left out."""
    roots = []
    for ob in objects:
        top = ob
        while top.parent is not None and not top.parent.get("scant_turntable"):
            top = top.parent
        if top.get("scant_lighting") or top.get("scant_turntable") or "scant_view" in top:
            continue
        if top not in roots:
            roots.append(top)
    return roots


def world_bounds(objects) -> tuple[Vector, Vector]:
    """World-space bounding box (evaluated: posed, modifiers applied) of the objects and their children."""
    dg = bpy.context.evaluated_depsgraph_get()
    pts = []
    every = {o for ob in objects for o in (ob, *ob.children_recursive)}
    for ob in every:
        if ob.type in {"MESH", "CURVE", "SURFACE", "META", "FONT"}:
            ev = ob.evaluated_get(dg)
            pts += [ev.matrix_world @ Vector(c) for c in ev.bound_box]
    if not pts:  # empties, armatures without a mesh: their origins
        pts = [ob.matrix_world.translation.copy() for ob in every]
    P = np.array([tuple(p) for p in pts])
    return Vector(P.min(axis=0)), Vector(P.max(axis=0))


def remove_turntable(name: str = TURNTABLE) -> int:
    """Undo a turntable: its pivot, animation and camera go, the turned objects stay where they stood at
    rest (frame 1). Returns the number of objects released (0: there was no turntable)."""
    pivot = bpy.data.objects.get(name)
    if pivot is None:
        return 0
    if pivot.animation_data is not None:
        act = pivot.animation_data.action
        pivot.animation_data_clear()
        if act is not None and act.users == 0:
            bpy.data.actions.remove(act)
    pivot.rotation_euler = (0.0, 0.0, 0.0)
    bpy.context.view_layer.update()
    cam = bpy.data.objects.get(TURNTABLE_CAMERA)
    if cam is not None:
        data = cam.data
        bpy.data.objects.remove(cam)
        if data is not None and data.users == 0:
            bpy.data.cameras.remove(data)
    released = 0
    for ch in list(pivot.children):
        mw = ch.matrix_world.copy()
        ch.parent = None
        ch.matrix_world = mw
        released += 1
    bpy.data.objects.remove(pivot)
    return released


def turntable_camera(centre, size: float, elevation_deg: float = 20.0, lens: float = 50.0,
                     azimuth_deg: float = -90.0):
    """A camera that frames a sphere of diameter ``size`` about ``centre``, aimed at it from
    ``elevation_deg`` above the horizon (replaces the previous turntable camera)."""
    scene = bpy.context.scene
    old = bpy.data.objects.get(TURNTABLE_CAMERA)
    if old is not None:
        data = old.data
        bpy.data.objects.remove(old)
        if data.users == 0:
            bpy.data.cameras.remove(data)
    cam = bpy.data.objects.new(TURNTABLE_CAMERA, bpy.data.cameras.new(TURNTABLE_CAMERA))
    scene.collection.objects.link(cam)
    cam.data.lens = lens
    r = scene.render
    aspect = min(1.0, r.resolution_y / max(1, r.resolution_x))
    half_fov = math.atan(0.5 * cam.data.sensor_width * aspect / lens)
    dist = 0.6 * size / math.tan(half_fov)  # the sphere with a margin in the narrower side
    cam.data.clip_start, cam.data.clip_end = dist * 0.01, dist * 20
    el, az = math.radians(elevation_deg), math.radians(azimuth_deg)
    centre = Vector(centre)
    cam.location = centre + dist * Vector((math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)))
    # Pointed at the centre once, not by a constraint: parented to an orbiting pivot it then keeps
    # looking in, and nothing is left tracking after the turntable is removed.
    cam.rotation_euler = (centre - cam.location).to_track_quat("-Z", "Y").to_euler()
    cam["scant_turntable"] = True
    return cam


def setup_turntable(objects, frames: int = 120, name: str = TURNTABLE, orbit: bool = False, camera=None,
                    new_camera: bool = False, elevation_deg: float = 20.0) -> bpy.types.Object:
    """One steady turn over ``frames`` about a vertical axis through the selection's centre.

    The pivot is an empty at the centre of the selection's bounding box. Without ``orbit`` the
    selection's top parents are parented to it and turn (a rigged specimen turns with its armature;
    the mesh keeps its parent, so the pose is kept); with ``orbit`` the selection stays still and the
    camera (``camera``, or a new one framing the selection) is parented to the pivot and circles it.
    ``new_camera``: a turntable camera framing the selection (``TURNTABLE_CAMERA``) becomes the
    scene's camera in either mode.
    The two keyframes are linear on the keyframes themselves; frame ``frames + 1`` would equal frame 1,
    so the scene's range 1..``frames`` loops seamlessly. A previous turntable is removed first.
    """
    if frames < 1:
        raise PostprocessError(f"turntable of {frames} frames: give at least one frame")
    remove_turntable(name)
    roots = turntable_roots(objects)
    if not roots:
        raise PostprocessError("select the specimen (its mesh or its armature) to turn")
    scene = bpy.context.scene
    lo, hi = world_bounds(roots)
    centre, size = (lo + hi) / 2, max((hi - lo).length, 1e-6)
    pivot = bpy.data.objects.new(name, None)
    scene.collection.objects.link(pivot)
    pivot.empty_display_type, pivot.empty_display_size = "PLAIN_AXES", 0.3 * size
    pivot.location = centre
    pivot["scant_turntable"] = True
    bpy.context.view_layer.update()
    if camera is None and (orbit or new_camera):
        camera = turntable_camera(centre, size, elevation_deg)
    turned = [camera] if orbit else roots
    inv = pivot.matrix_world.inverted()
    for ob in turned:
        ob.parent = pivot
        ob.matrix_parent_inverse = inv  # the world transform unchanged at rest
    if camera is not None:
        scene.camera = camera
    pivot.rotation_mode = "XYZ"
    pivot.rotation_euler = (0.0, 0.0, 0.0)
    pivot.keyframe_insert("rotation_euler", index=2, frame=1)
    pivot.rotation_euler = (0.0, 0.0, 2 * math.pi)
    pivot.keyframe_insert("rotation_euler", index=2, frame=frames + 1)
    from .animate import action_fcurves

    for fc in action_fcurves(pivot):
        for kp in fc.keyframe_points:
            kp.interpolation = "LINEAR"  # a steady turn: no ease in or out
    scene.frame_start, scene.frame_end = 1, frames
    scene.frame_set(1)
    return pivot


def render_turntable(mp4: Path | None, gif: Path | None, width: int, height: int, engine: str = "cycles",
                     samples: int = 16, threads: int = 0) -> list[Path]:
    """Render the scene's frame range through its camera to an MP4 (Blender's FFmpeg) and/or a GIF."""
    from .animate import render_animation

    if bpy.data.objects.get(TURNTABLE) is None:
        raise PostprocessError("no turntable in the scene: set one up first (select the specimen, Turntable)")
    if bpy.context.scene.camera is None:
        raise PostprocessError("the scene has no camera: use the turntable's own camera or make one active")
    return render_animation(mp4, gif, width, height, engine, samples, threads)
