"""Landmarks in Blender: empties on the surface from a template, carried by the rig's bones; exports; a scale bar.

Each landmark is an empty parented to its bone, so posing the rig (straightening a leg for
measurement) carries it, and the user can move any of them by hand before exporting. Placement
and the file formats are ``scant_core.landmarks``; this module only turns them into objects and
back.
"""

from __future__ import annotations

from pathlib import Path

import bpy
import numpy as np
from mathutils import Matrix, Vector

from .mesh import PostprocessError

COLLECTION = "scant landmarks"


def armature_of(obj):
    """The armature moving ``obj`` (its parent or its armature modifier's), or ``obj`` if it is one."""
    if obj is None:
        return None
    if obj.type == "ARMATURE":
        return obj
    if obj.parent is not None and obj.parent.type == "ARMATURE":
        return obj.parent
    for m in getattr(obj, "modifiers", []):
        if m.type == "ARMATURE" and m.object is not None:
            return m.object
    return None


def posed_bones(arm) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Every bone's head and tail in world coordinates (mm), as posed now."""
    M = arm.matrix_world
    return {pb.name: (np.array(M @ pb.head), np.array(M @ pb.tail)) for pb in arm.pose.bones}


def _collection(scene):
    col = bpy.data.collections.get(COLLECTION)
    if col is None:
        col = bpy.data.collections.new(COLLECTION)
    if col.name not in scene.collection.children:
        scene.collection.children.link(col)
    return col


def place_landmarks(mesh_obj, template: str | Path = "insect", size_mm: float = 0.25) -> list:
    """Empties for every landmark of ``template`` on the mesh as it is now (posed), each parented to its bone.

    Placing again replaces the landmarks of the same specimen instead of adding more."""
    import trimesh

    from scant_core.landmarks import load_template
    from scant_core.landmarks import place_landmarks as place

    from .rig import posed_vertices

    if mesh_obj is None or mesh_obj.type != "MESH":
        raise PostprocessError("select the specimen's mesh to place landmarks on")
    arm = armature_of(mesh_obj)
    if arm is None:
        raise PostprocessError(f"{mesh_obj.name}: not rigged; landmarks are found from the rig's bones (rig it first)")
    tpl = load_template(template)
    v = posed_vertices(mesh_obj)
    f = np.array([p.vertices[:] for p in mesh_obj.data.polygons if len(p.vertices) == 3], dtype=np.int64)
    if len(f) != len(mesh_obj.data.polygons):  # quads and n-gons: Blender's own triangulation
        mesh_obj.data.calc_loop_triangles()
        f = np.array([t.vertices[:] for t in mesh_obj.data.loop_triangles], dtype=np.int64)
    landmarks = place(tpl, posed_bones(arm), trimesh.Trimesh(v, f, process=False))
    remove_landmarks(mesh_obj)
    col = _collection(bpy.context.scene)
    bpy.context.view_layer.update()
    out = []
    for lm in landmarks:
        e = bpy.data.objects.new(f"{mesh_obj.name}: {lm.name}", None)
        e.empty_display_type = "SPHERE"
        e.empty_display_size = size_mm
        e["scant_landmark"] = lm.name
        e["scant_template"] = tpl.name
        e["scant_specimen"] = mesh_obj.name
        e["scant_order"] = len(out)
        if lm.note:
            e["scant_note"] = lm.note
        col.objects.link(e)
        e.parent = arm
        e.parent_type = "BONE"
        e.parent_bone = lm.bone
        bpy.context.view_layer.update()
        e.matrix_world = Matrix.Translation(Vector(lm.position.tolist()))
        out.append(e)
    bpy.context.view_layer.update()
    return out


def landmark_objects(mesh_obj) -> list:
    col = bpy.data.collections.get(COLLECTION)
    if col is None:
        return []
    own = [o for o in col.objects if o.get("scant_specimen") == mesh_obj.name]
    return sorted(own, key=lambda o: o.get("scant_order", 0))


def remove_landmarks(mesh_obj) -> int:
    gone = landmark_objects(mesh_obj)
    for o in gone:
        bpy.data.objects.remove(o, do_unlink=True)
    return len(gone)


def current_landmarks(mesh_obj):
    """The placed landmarks where they are now (posed, or moved by hand), as ``scant_core`` Landmarks."""
    from scant_core.landmarks import Landmark

    bpy.context.view_layer.update()
    objs = landmark_objects(mesh_obj)
    if not objs:
        raise PostprocessError(f"{mesh_obj.name}: no landmarks placed yet (Place Landmarks first)")
    return [Landmark(o["scant_landmark"], np.array(o.matrix_world.translation), o.parent_bone,
                     o.get("scant_note", "")) for o in objs], objs[0]["scant_template"]


def export_landmarks(mesh_obj, folder: Path, specimen: str | None = None, template: str | Path | None = None) -> dict:
    """landmarks.csv, .mrk.json, .tps and distances.csv of the landmarks as they are now."""
    from scant_core.landmarks import load_template, write_landmark_files

    landmarks, name = current_landmarks(mesh_obj)
    tpl = load_template(template or name)
    return write_landmark_files(landmarks, Path(folder), specimen or mesh_obj.name, tpl)


def add_scale_bar(length_mm: float = 5.0, location=(0.0, 0.0, 0.0), name: str = "scale bar"):
    """A bar ``length_mm`` long with its length written under it, for renders (1 unit = 1 mm)."""
    if length_mm <= 0:
        raise PostprocessError(f"scale bar length {length_mm} mm: give a positive length")
    col = bpy.data.collections.get("scant scale bar") or bpy.data.collections.new("scant scale bar")
    if col.name not in bpy.context.scene.collection.children:
        bpy.context.scene.collection.children.link(col)
    for o in list(col.objects):
        if o.get("scant_scale_bar"):
            bpy.data.objects.remove(o, do_unlink=True)
    w = length_mm / 25.0
    me = bpy.data.meshes.new(name)
    x0, x1 = 0.0, length_mm
    verts = [(x, y, z) for x in (x0, x1) for y in (-w / 2, w / 2) for z in (0.0, w)]
    faces = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    me.from_pydata(verts, [], faces)
    bar = bpy.data.objects.new(name, me)
    bar["scant_scale_bar"] = True
    bar["scant_length_mm"] = float(length_mm)
    bar.location = Vector(location)
    col.objects.link(bar)
    curve = bpy.data.curves.new(f"{name} label", type="FONT")
    curve.body = f"{length_mm:g} mm"
    curve.size = length_mm / 5.0
    curve.align_x = "CENTER"
    label = bpy.data.objects.new(f"{name} label", curve)
    label["scant_scale_bar"] = True
    label.parent = bar
    label.location = (length_mm / 2, -w - curve.size, 0.0)
    col.objects.link(label)
    return bar
