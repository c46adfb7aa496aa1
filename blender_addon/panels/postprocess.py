"""The model panels: import, clean-up, wing planes, rigging, measurement, lighting and renders."""

import bpy

from .scanner import _ScantPanel


class VIEW3D_PT_scant_model(_ScantPanel, bpy.types.Panel):
    bl_label = "Model"
    bl_order = 6

    def draw(self, context):
        s = context.scene.scant
        layout = self.layout
        layout.operator("scant.import_scan", icon="IMPORT")
        box = layout.box()
        box.label(text="Clean-up")
        box.prop(s, "pin_max_radius")
        box.prop(s, "fill_mode")
        row = box.row(align=True)
        row.operator("scant.remove_pin")
        row.operator("scant.fill_holes")
        box.prop(s, "smooth_method")
        row = box.row(align=True)
        row.prop(s, "smooth_iterations")
        row.prop(s, "smooth_factor")
        box.prop(s, "smooth_selected")
        box.operator("scant.smooth")
        box = layout.box()
        box.label(text="Wing plane")
        box.prop(s, "view")
        box.prop(s, "wing_crop")
        box.prop(s, "wing_orient")
        box.prop(s, "wing_remove")
        box.operator("scant.wing_plane")
        box = layout.box()
        box.label(text="Rig")
        # The checkbox says what it is for: a real scan has no truth (Rig Specimen then rigs from the shape).
        box.prop(s, "use_ground_truth", text="Synthetic ground truth (tests, benchmarks)")
        box.operator("scant.rig_specimen")
        row = box.row(align=True)
        row.prop(s, "bone", text="")
        row.operator("scant.straighten")


class VIEW3D_PT_scant_measure(_ScantPanel, bpy.types.Panel):
    bl_label = "Measure"
    bl_order = 7

    def draw(self, context):
        s = context.scene.scant
        layout = self.layout
        layout.operator("scant.measure", icon="DRIVER_DISTANCE")
        col = layout.column(align=True)
        vol = "not watertight" if s.volume_mm3 < 0 else f"{s.volume_mm3:.3f} mm³"
        col.label(text=f"area {s.area_mm2:.3f} mm²   volume {vol}")
        if s.distance_mm:
            col.label(text=f"distance {s.distance_mm:.4f} mm")
        layout.prop(s, "gauge_nominal")
        layout.prop(s, "use_ground_truth")
        layout.operator("scant.gauge_table")


class VIEW3D_PT_scant_render(_ScantPanel, bpy.types.Panel):
    bl_label = "Scanner Lighting"
    bl_order = 8

    def draw(self, context):
        s = context.scene.scant
        layout = self.layout
        layout.prop(s, "view")
        layout.operator("scant.scanner_lighting", icon="LIGHT_AREA")
        row = layout.row(align=True)
        row.prop(s, "render_samples")
        row.prop(s, "render_path", text="")
        layout.operator("scant.render_inspection", icon="RENDER_STILL")
        row = layout.row(align=True)
        row.prop(s, "turntable_frames")
        row.operator("scant.turntable", icon="FILE_REFRESH")


CLASSES = [VIEW3D_PT_scant_model, VIEW3D_PT_scant_measure, VIEW3D_PT_scant_render]
