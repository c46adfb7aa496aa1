"""Rigid-segment rigging: an armature from joint positions, every vertex bound to one bone."""

from __future__ import annotations

import json
from pathlib import Path

import bpy
import numpy as np
from mathutils import Vector

from scant_core.project import ProjectPaths

from .mesh import PostprocessError, mesh_arrays, require_mesh


def build_armature(bones, name: str = "specimen rig"):
    """An armature object from ``scant_core.postprocess.rig.Bone`` records (local = world coordinates)."""
    arm = bpy.data.armatures.new(name)
    obj = bpy.data.objects.new(name, arm)
    bpy.context.scene.collection.objects.link(obj)
    view_layer = bpy.context.view_layer
    view_layer.objects.active = obj
    bpy.ops.object.mode_set(mode="EDIT")
    made = {}
    for b in bones:
        eb = arm.edit_bones.new(b.name)
        eb.head, eb.tail = Vector(b.head), Vector(b.tail)
        made[b.name] = eb
    for b in bones:
        if b.parent:
            made[b.name].parent = made[b.parent]
            # Connected only where the child starts at the parent's tail (a leg's knee, not the coxa).
            made[b.name].use_connect = (made[b.parent].tail - made[b.name].head).length < 1e-6
    bpy.ops.object.mode_set(mode="OBJECT")
    return obj


def bind_rigid(mesh_obj, armature_obj, bones, bone_index: np.ndarray) -> dict[str, int]:
    """One vertex group per bone, weight 1 for its vertices, and an Armature modifier; returns counts."""
    require_mesh(mesh_obj)
    for vg in list(mesh_obj.vertex_groups):
        if vg.name in {b.name for b in bones}:
            mesh_obj.vertex_groups.remove(vg)
    counts = {}
    for i, b in enumerate(bones):
        idx = np.flatnonzero(bone_index == i).tolist()
        vg = mesh_obj.vertex_groups.new(name=b.name)
        if idx:
            vg.add(idx, 1.0, "REPLACE")
        counts[b.name] = len(idx)
    mod = next((m for m in mesh_obj.modifiers if m.type == "ARMATURE"), None) or mesh_obj.modifiers.new("rig", "ARMATURE")
    mod.object = armature_obj
    mod.use_vertex_groups = True
    mesh_obj.parent = armature_obj
    return counts


def drop_automatic_rig(mesh_obj) -> None:
    """Remove the automatic rig (an armature named "specimen rig...") ``mesh_obj`` hangs from, keeping the
    mesh where it is, before rigging it again; an armature the user made and named is left alone."""
    parent = mesh_obj.parent
    if parent is not None and parent.type == "ARMATURE" and parent.name.startswith("specimen rig"):
        mw = mesh_obj.matrix_world.copy()
        mesh_obj.parent = None
        mesh_obj.matrix_world = mw
        bpy.data.objects.remove(parent)


def has_ground_truth(project) -> bool:
    """Whether ``project`` is a synthetic scan with true joints (``ground_truth/specimen.json``): a real
    scan has none, and its rig comes from the mesh's shape (Auto Rig, ``scant rig``)."""
    return project is not None and ProjectPaths(Path(project)).gt_specimen.exists()


def world_vertices(mesh_obj) -> np.ndarray:
    """The mesh's vertices in world coordinates (the armature's frame), N x 3."""
    v, _ = mesh_arrays(mesh_obj)
    M = np.array(mesh_obj.matrix_world)
    return v @ M[:3, :3].T + M[:3, 3]


def truth_rig_inputs(project: Path):
    """A synthetic project's true joints and labelled mesh (read on the main thread, so a missing file
    is refused before any work): (joints, (vertices, faces, labels, names))."""
    from scant_core.meshio import read_labelled_ply

    paths = ProjectPaths(Path(project))
    spec = paths.gt_specimen
    if not spec.exists():
        raise PostprocessError(f"{project}: no ground truth (a real scan, not a synthetic one): untick 'Synthetic "
                               "ground truth' to rig the specimen from its shape (Auto Rig)")
    joints = json.loads(spec.read_text()).get("joints")
    if not joints:
        raise PostprocessError(f"{spec}: holds no joints (the scene is not an arthropod)")
    return joints, read_labelled_ply(paths.gt_mesh)


def rig_bones(vertices: np.ndarray, joints: dict, labels: list[str] | None = None, truth=None):
    """The bones from joints and the bone of each vertex (world coordinates, mm); numpy only, for a
    worker thread. With ``truth`` (a labelled mesh), each vertex takes the label of the nearest true
    surface; without labels, each vertex goes to the nearest bone."""
    from scant_core.postprocess.rig import assign_bones, labels_from_truth, skeleton_from_joints

    if truth is not None:
        labels = labels_from_truth(vertices, *truth)
    bones = skeleton_from_joints(joints)
    index = assign_bones(vertices, bones, labels)
    if (index < 0).any() and labels is not None:
        # Vertices whose nearest truth is the pin (a stub left after pin removal): nearest bone.
        rest = np.flatnonzero(index < 0)
        index[rest] = assign_bones(vertices[rest], bones)
    return bones, index


def rig_specimen(mesh_obj, joints: dict | None = None, project: Path | None = None, labels: list[str] | None = None,
                 use_ground_truth: bool = False):
    """Rig a specimen from joints (``specimen.json`` style) and bind every vertex to one bone.

    Without ``joints``, and only with ``use_ground_truth`` (benchmarks, tests, the docs' figures),
    joints and segment labels come from a synthetic project's ground truth. A real scan has neither:
    its rig comes from the mesh's shape (``operators.rig.auto_rig_job``, *Rig Specimen*'s default).
    """
    require_mesh(mesh_obj)
    truth = None
    if joints is None:
        if project is None or not use_ground_truth:
            raise PostprocessError("rigging from joints needs joint positions: use Auto Rig (the mesh's shape), or "
                                   "select an armature placed on the joints with the mesh ('Synthetic ground "
                                   "truth': a synthetic project's true joints, for benchmarks and tests only)")
        joints, truth = truth_rig_inputs(project)
    bones, index = rig_bones(world_vertices(mesh_obj), joints, labels, truth)
    arm = build_armature(bones)
    counts = bind_rigid(mesh_obj, arm, bones, index)
    return arm, counts


def armature_bones(armature_obj) -> list:
    """An armature's bones as ``scant_core.postprocess.rig.Bone`` records in world coordinates."""
    from scant_core.postprocess.rig import Bone

    if armature_obj is None or armature_obj.type != "ARMATURE":
        raise PostprocessError("select the specimen mesh and an armature (placed on the joints) to bind")
    M = np.array(armature_obj.matrix_world)
    bones = []
    for b in armature_obj.data.bones:
        h = M[:3, :3] @ np.array(b.head_local) + M[:3, 3]
        t = M[:3, :3] @ np.array(b.tail_local) + M[:3, 3]
        bones.append(Bone(b.name, tuple(h), tuple(t), b.parent.name if b.parent else None))
    if not bones:
        raise PostprocessError(f"armature {armature_obj.name!r} has no bones")
    return bones


def bind_to_armature(mesh_obj, armature_obj) -> dict[str, int]:
    """Bind a mesh rigidly to a user-placed armature: each vertex to its nearest bone."""
    from scant_core.postprocess.rig import assign_bones

    bones = armature_bones(armature_obj)
    return bind_rigid(mesh_obj, armature_obj, bones, assign_bones(world_vertices(require_mesh(mesh_obj)), bones))


def straighten(armature_obj, bone_name: str):
    """Pose a bone so that it continues its parent's axis (a curled abdomen laid straight).

    A bone that starts at its parent's tail continues the parent's direction;
    one that starts at the parent's head (the abdomen on the thorax, which
    points forward) is laid along the parent's axis backwards. A root bone has
    nothing to continue: that is an error.
    """
    if armature_obj is None or armature_obj.type != "ARMATURE":
        raise PostprocessError("select the specimen's armature")
    pb = armature_obj.pose.bones.get(bone_name)
    if pb is None:
        raise PostprocessError(f"armature {armature_obj.name!r} has no bone {bone_name!r}")
    bone = pb.bone
    if bone.parent is None:
        raise PostprocessError(f"bone {bone_name!r} has no parent to straighten along")
    parent_dir = (bone.parent.tail_local - bone.parent.head_local).normalized()
    if (bone.head_local - bone.parent.head_local).length < (bone.head_local - bone.parent.tail_local).length:
        parent_dir = -parent_dir  # attached at the parent's head: straight is backwards (abdomen)
    own = (bone.tail_local - bone.head_local).normalized()
    # The rotation that takes the bone's rest direction onto the target, in the bone's own frame.
    q_arm = own.rotation_difference(parent_dir)
    rest = bone.matrix_local.to_3x3()
    q_local = (rest.inverted() @ q_arm.to_matrix() @ rest).to_quaternion()
    pb.rotation_mode = "QUATERNION"
    pb.rotation_quaternion = q_local
    bpy.context.view_layer.update()
    return q_local


def posed_vertices(mesh_obj) -> np.ndarray:
    """World-space vertex positions with modifiers (the armature) applied."""
    dg = bpy.context.evaluated_depsgraph_get()
    ev = mesh_obj.evaluated_get(dg)
    me = ev.to_mesh()
    v = np.empty(len(me.vertices) * 3)
    me.vertices.foreach_get("co", v)
    ev.to_mesh_clear()
    M = np.array(mesh_obj.matrix_world)
    return v.reshape(-1, 3) @ M[:3, :3].T + M[:3, 3]
