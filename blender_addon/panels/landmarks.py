"""The landmarks panel: place a template's landmarks on the rigged specimen, export them, add a scale bar."""

import bpy

from .scanner import _ScantPanel


class VIEW3D_PT_scant_landmarks(_ScantPanel, bpy.types.Panel):
    bl_label = "Landmarks"
    bl_order = 8

    def draw(self, context):
        layout = self.layout
        layout.operator_menu_enum("scant.place_landmarks", "template", text="Place Landmarks", icon="EMPTY_AXIS")
        layout.operator("scant.export_landmarks", icon="EXPORT")
        layout.operator("scant.add_scale_bar", icon="DRIVER_DISTANCE")


CLASSES = [VIEW3D_PT_scant_landmarks]
