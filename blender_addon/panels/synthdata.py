"""The synthetic-data panel: labelled training images of the rigged specimen."""

import bpy

from .scanner import _ScantPanel


class VIEW3D_PT_scant_synthdata(_ScantPanel, bpy.types.Panel):
    bl_label = "Synthetic Training Data"
    bl_order = 10
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        layout = self.layout
        col = layout.column(align=True)
        col.label(text="Poses, scenes and exact labels")
        col.label(text="(COCO, YOLO, DeepLabCut) of the rig")
        layout.operator("scant.synth_data", icon="RENDER_STILL")


CLASSES = [VIEW3D_PT_scant_synthdata]
