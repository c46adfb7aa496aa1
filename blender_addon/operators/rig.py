"""Automatic rigging of the active specimen from its own shape, and rebinding after a joint is moved."""

import bpy
import numpy as np

from ..postprocess import mesh, rig
from .base import ScantOperator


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


class SCANT_OT_auto_rig(ScantOperator, bpy.types.Operator):
    """Rig the active specimen from its shape: body bones along its axis, three per leg, two per antenna, every vertex bound to one"""

    bl_idname = "scant.auto_rig"
    bl_label = "Auto Rig"

    # An operator property (F9 adjusts it), declared through __annotations__ as Blender reads it
    # (pyflakes takes the strings of a written annotation for type names).
    __annotations__ = {"pitch_mm": bpy.props.FloatProperty(
        name="Voxel size (mm)", default=0.0, min=0.0, soft_max=0.5, precision=3,
        description="0: the specimen's longest extent / 280")}

    @classmethod
    def poll(cls, context):
        obj = context.active_object
        return obj is not None and obj.type == "MESH" and context.mode == "OBJECT"

    def run(self, context, s):
        from scant_core.postprocess.autorig import AutoRigError, auto_rig

        obj = mesh.require_mesh(context.active_object)
        v, f = mesh.mesh_arrays(obj)
        M = np.array(obj.matrix_world)
        world = v @ M[:3, :3].T + M[:3, 3]
        try:
            result = auto_rig(world, f, pitch_mm=self.pitch_mm or None)
        except AutoRigError as exc:
            raise mesh.PostprocessError(f"{obj.name}: {exc}") from None
        if obj.parent is not None and obj.parent.type == "ARMATURE" and obj.parent.name.startswith("specimen rig"):
            old, mw = obj.parent, obj.matrix_world.copy()
            obj.parent = None
            obj.matrix_world = mw
            bpy.data.objects.remove(old)  # re-rigging replaces the earlier automatic rig
        arm = rig.build_armature(result.bones)
        rig.bind_rigid(obj, arm, result.bones, result.vertex_bone)
        # Each triangle's part as a face attribute (only for all-triangle meshes, where faces are the triangles).
        if len(obj.data.polygons) == len(f):
            attr = obj.data.attributes.get("scant_part") or obj.data.attributes.new("scant_part", "INT", "FACE")
            attr.data.foreach_set("value", result.face_part.astype(np.int32))
            obj["scant_parts"] = result.part_names
        for o in context.view_layer.objects:
            o.select_set(False)
        obj.select_set(True)
        context.view_layer.objects.active = obj
        return (f"{arm.name}: {result.legs} of 6 legs, {result.antennae} of 2 antennae, {len(result.bones)} bones; "
                "move a joint in Edit Mode, then Rebind")


class SCANT_OT_rebind_rig(ScantOperator, bpy.types.Operator):
    """Bind the specimen again to its armature after joints were moved: every vertex to its nearest bone"""

    bl_idname = "scant.rebind_rig"
    bl_label = "Rebind"

    @classmethod
    def poll(cls, context):
        arm = _armature_of(context)
        return arm is not None and _specimen_of(context, arm) is not None and context.mode == "OBJECT"

    def run(self, context, s):
        arm = _armature_of(context)
        obj = _specimen_of(context, arm)
        counts = rig.bind_to_armature(mesh.require_mesh(obj), arm)
        return f"{obj.name} bound to {arm.name}: {len(counts)} bones, {sum(counts.values())} vertices"


CLASSES = [SCANT_OT_auto_rig, SCANT_OT_rebind_rig]
