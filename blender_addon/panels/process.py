"""The Process panel: from a finished scan to a model in the scene, without leaving Blender."""

import bpy

from .scanner import _ScantPanel


class VIEW3D_PT_scant_process(_ScantPanel, bpy.types.Panel):
    bl_label = "Process"
    bl_order = 6

    def draw(self, context):
        layout = self.layout
        layout.label(text="Stack, mask, poses, reconstruct: what is missing")
        row = layout.row(align=True)
        row.operator("scant.process_project", text="Process and Import", icon="PLAY").poses = "refine"
        layout.label(text="Esc stops; pressing again resumes", icon="INFO")


CLASSES = [VIEW3D_PT_scant_process]
