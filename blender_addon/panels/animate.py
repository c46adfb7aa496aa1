"""The animation panel: key the rig from a gait or a recording, render it, export it."""

import bpy

from .scanner import _ScantPanel


class VIEW3D_PT_scant_animate(_ScantPanel, bpy.types.Panel):
    bl_label = "Animate"
    bl_order = 9

    def draw(self, context):
        layout = self.layout
        row = layout.row(align=True)
        row.operator("scant.animate_motion", text="Tripod gait").source = "TRIPOD"
        row.operator("scant.animate_motion", text="Wave gait").source = "WAVE"
        row = layout.row(align=True)
        row.operator("scant.animate_motion", text="Joint angles…", icon="FILE").source = "ANGLES"
        row.operator("scant.animate_motion", text="Keypoints…", icon="FILE").source = "KEYPOINTS"
        # A recording made on another specimen: its rig goes in the file browser's options (or F9),
        # and the motion is retargeted by segment lengths.
        layout.label(text="Another specimen's recording: set 'Recorded on rig'", icon="ARMATURE_DATA")
        layout.operator("scant.render_animation", icon="RENDER_ANIMATION")
        layout.operator("scant.export_animation_gltf", icon="EXPORT")


CLASSES = [VIEW3D_PT_scant_animate]
