"""The turntable panel: render a turn (or a camera orbit) of the selection; undo it and the lighting."""

import bpy

from .scanner import _ScantPanel


class VIEW3D_PT_scant_turntable(_ScantPanel, bpy.types.Panel):
    bl_label = "Turntable"
    bl_order = 9

    def draw(self, context):
        layout = self.layout
        row = layout.row(align=True)
        row.operator("scant.render_turntable", text="Turn", icon="RENDER_ANIMATION").orbit = False
        row.operator("scant.render_turntable", text="Orbit", icon="CAMERA_DATA").orbit = True
        row = layout.row(align=True)
        row.operator("scant.remove_turntable", icon="X")
        row.operator("scant.remove_scanner_lighting", icon="LIGHT_AREA")


CLASSES = [VIEW3D_PT_scant_turntable]
