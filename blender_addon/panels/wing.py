"""The wing panel: a wing plane from clicks in the Image Editor, the view picked from a list, or from
masking's membrane mask where it found a transparent wing."""

import bpy

from .scanner import _ScantPanel


class VIEW3D_PT_scant_wing(_ScantPanel, bpy.types.Panel):
    bl_label = "Wing Planes"
    bl_order = 7

    def draw(self, context):
        layout = self.layout
        layout.label(text="Click the wing in an Image Editor; Shift-click: not wing")
        layout.operator_menu_enum("scant.mark_wing", "view", text="Mark Wing in View", icon="RESTRICT_SELECT_OFF")
        layout.operator_menu_enum("scant.wing_from_membrane", "view", text="Wing from Membrane Mask",
                                  icon="MOD_MASK")


CLASSES = [VIEW3D_PT_scant_wing]
