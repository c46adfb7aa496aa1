"""Automatic rigging of the active specimen from its own shape, and rebinding after a joint is moved.

Pressed in the panel, Auto Rig segments the mesh on a worker thread (``scant_core``'s ``auto_rig`` on
numpy arrays, no Blender data) with a progress bar and Esc; the armature is built and bound when it
is done, on the main thread. Cancelled, the specimen stays as it was.
"""

import bpy
import numpy as np

from .. import jobs
from ..postprocess import mesh, rig, scene
from .base import BackgroundOperator, ScantOperator, disabled, poll_mesh, poll_no_job


def _armature_of(context):
    """The armature to rebind to: a selected one, else the active mesh's parent."""
    arm = next((o for o in context.selected_objects if o.type == "ARMATURE"), None)
    obj = context.active_object
    if arm is None and obj is not None:
        arm = obj if obj.type == "ARMATURE" else (obj.parent if obj.parent and obj.parent.type == "ARMATURE" else None)
    return arm


def _specimen_of(context, arm):
    obj = context.active_object
    if obj is not None and obj.type == "MESH":
        return obj
    return next((o for o in arm.children if o.type == "MESH"), None) if arm is not None else None


def auto_rig_job(obj, pitch_mm: float = 0.0) -> jobs.ThreadJob:
    """Auto Rig as a job: the world-space mesh read here, ``auto_rig`` on a worker thread, the armature
    built and bound on the main thread when the job finishes."""
    from scant_core.postprocess.autorig import AutoRigError, auto_rig

    obj = mesh.require_mesh(obj)
    v, f = mesh.mesh_arrays(obj)
    M = np.array(obj.matrix_world)
    world = v @ M[:3, :3].T + M[:3, 3]
    name, n_verts = obj.name, len(v)

    def work():
        try:
            return auto_rig(world, f, pitch_mm=pitch_mm or None)
        except AutoRigError as exc:
            raise mesh.PostprocessError(f"{name}: {exc}") from None

    def apply(result):
        target = bpy.data.objects.get(name)
        if target is None or target.type != "MESH" or len(target.data.vertices) != n_verts:
            raise mesh.PostprocessError(f"{name} changed while it was being rigged: run Auto Rig again")
        return apply_auto_rig(mesh.require_mesh(target), result, len(f))

    return jobs.ThreadJob(f"rigging {name}", work, apply)


def apply_auto_rig(obj, result, n_triangles: int) -> str:
    """Replace an earlier automatic rig, build the armature and bind ``obj`` to it rigidly."""
    rig.drop_automatic_rig(obj)  # re-rigging replaces the earlier automatic rig
    arm = rig.build_armature(result.bones)
    rig.bind_rigid(obj, arm, result.bones, result.vertex_bone)
    # Each triangle's part as a face attribute (only for all-triangle meshes, where faces are the triangles).
    if len(obj.data.polygons) == n_triangles:
        attr = obj.data.attributes.get("scant_part") or obj.data.attributes.new("scant_part", "INT", "FACE")
        attr.data.foreach_set("value", result.face_part.astype(np.int32))
        obj["scant_parts"] = result.part_names
    scene.select_only(obj)
    return (f"{arm.name}: {result.legs} of 6 legs, {result.antennae} of 2 antennae, {len(result.bones)} bones; "
            "move a joint in Edit Mode, then Rebind")


class SCANT_OT_auto_rig(BackgroundOperator, bpy.types.Operator):
    """Rig the active specimen from its shape: body bones along its axis, three per leg, two per antenna, every vertex bound to one (Esc cancels)"""

    bl_idname = "scant.auto_rig"
    bl_label = "Auto Rig"

    # An operator property (F9 adjusts it), declared through __annotations__ as Blender reads it
    # (pyflakes takes the strings of a written annotation for type names).
    __annotations__ = {"pitch_mm": bpy.props.FloatProperty(
        name="Voxel size (mm)", default=0.0, min=0.0, soft_max=0.5, precision=3,
        description="0: the specimen's longest extent / 280")}

    @classmethod
    def poll(cls, context):
        return poll_mesh(cls, context) and poll_no_job(cls, context)

    def start_job(self, context, s):
        return auto_rig_job(context.active_object, self.pitch_mm)


class SCANT_OT_rebind_rig(ScantOperator, bpy.types.Operator):
    """Bind the specimen again to its armature after joints were moved: every vertex to its nearest bone"""

    bl_idname = "scant.rebind_rig"
    bl_label = "Rebind"

    @classmethod
    def poll(cls, context):
        if context.mode != "OBJECT":
            return disabled(cls, "switch to Object Mode (after moving the joints in Edit Mode)")
        arm = _armature_of(context)
        if arm is None:
            return disabled(cls, "select the rigged specimen or its armature (Auto Rig first)")
        return _specimen_of(context, arm) is not None or disabled(cls, f"{arm.name} carries no mesh to bind")

    def run(self, context, s):
        arm = _armature_of(context)
        obj = _specimen_of(context, arm)
        counts = rig.bind_to_armature(mesh.require_mesh(obj), arm)
        return f"{obj.name} bound to {arm.name}: {len(counts)} bones, {sum(counts.values())} vertices"


CLASSES = [SCANT_OT_auto_rig, SCANT_OT_rebind_rig]
