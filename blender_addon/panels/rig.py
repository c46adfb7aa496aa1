"""The rigging panel: rig the specimen from its shape, then correct a joint and rebind."""

import bpy

from .scanner import _ScantPanel


class VIEW3D_PT_scant_rig(_ScantPanel, bpy.types.Panel):
    bl_label = "Rig"
    bl_order = 7

    def draw(self, context):
        layout = self.layout
        layout.operator("scant.auto_rig", icon="ARMATURE_DATA")
        col = layout.column(align=True)
        col.label(text="Correct a joint: move its bone in Edit Mode, then")
        col.operator("scant.rebind_rig", icon="GROUP_BONE")


CLASSES = [VIEW3D_PT_scant_rig]
