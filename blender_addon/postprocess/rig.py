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


def rig_specimen(mesh_obj, joints: dict | None = None, project: Path | None = None, labels: list[str] | None = None,
                 use_ground_truth: bool = False):
    """Rig a specimen from joints (``specimen.json`` style) and bind every vertex to one bone.

    Without ``joints``, and only with ``use_ground_truth`` (benchmarks, tests, the docs' figures),
    joints and segment labels come from a synthetic project's ground truth: each vertex takes the
    label of the nearest true surface. Without labels, each vertex goes to the nearest bone.
    """
    from scant_core.meshio import read_labelled_ply
    from scant_core.postprocess.rig import assign_bones, labels_from_truth, skeleton_from_joints

    require_mesh(mesh_obj)
    v, _ = mesh_arrays(mesh_obj)
    if joints is None:
        if project is None or not use_ground_truth:
            raise PostprocessError("rigging needs joint positions: place an armature on the joints and select it with "
                                   "the mesh (a synthetic project's true joints: 'Synthetic ground truth', for "
                                   "benchmarks and tests only)")
        spec = ProjectPaths(project).gt_specimen
        if not spec.exists():
            raise PostprocessError(f"{spec}: no joint positions (not a synthetic project); place an armature instead")
        joints = json.loads(spec.read_text()).get("joints")
        if not joints:
            raise PostprocessError(f"{spec}: holds no joints (the scene is not an arthropod)")
        gv, gf, gl, names = read_labelled_ply(ProjectPaths(project).gt_mesh)
        M = np.array(mesh_obj.matrix_world)
        labels = labels_from_truth(v @ M[:3, :3].T + M[:3, 3], gv, gf, gl, names)
    bones = skeleton_from_joints(joints)
    index = assign_bones(v, bones, labels)
    if (index < 0).any() and labels is not None:
        # Vertices whose nearest truth is the pin (a stub left after pin removal): nearest bone.
        rest = np.flatnonzero(index < 0)
        index[rest] = assign_bones(v[rest], bones)
    arm = build_armature(bones)
    counts = bind_rigid(mesh_obj, arm, bones, index)
    return arm, counts


def bind_to_armature(mesh_obj, armature_obj) -> dict[str, int]:
    """Bind a mesh rigidly to a user-placed armature: each vertex to its nearest bone."""
    from scant_core.postprocess.rig import Bone, assign_bones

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
    v, _ = mesh_arrays(mesh_obj)
    Mm = np.array(mesh_obj.matrix_world)
    return bind_rigid(mesh_obj, armature_obj, bones, assign_bones(v @ Mm[:3, :3].T + Mm[:3, 3], bones))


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
