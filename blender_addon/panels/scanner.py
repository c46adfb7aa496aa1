"""The scanner panels, in the reference GUI's order: camera, live view, steppers, set-up, info."""

import bpy


class _ScantPanel:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "scant"


class VIEW3D_PT_scant_camera(_ScantPanel, bpy.types.Panel):
    bl_label = "Camera"
    bl_order = 1

    def draw(self, context):
        s = context.scene.scant
        col = self.layout.column(align=True)
        col.prop(s, "backend")
        row = col.row(align=True)
        row.operator("scant.connect", icon="PLUGIN")
        row.operator("scant.disconnect", icon="CANCEL", text="")
        col.separator()
        col.prop(s, "exposure_us")
        col.prop(s, "gain_db")
        row = col.row(align=True)
        row.prop(s, "wb_red")
        row.prop(s, "wb_blue")
        row = col.row(align=True)
        row.operator("scant.apply_camera", icon="CHECKMARK")
        row.operator("scant.auto_exposure", icon="LIGHT_SUN")


class VIEW3D_PT_scant_live_view(_ScantPanel, bpy.types.Panel):
    bl_label = "Live View"
    bl_order = 2

    def draw(self, context):
        s = context.scene.scant
        layout = self.layout
        row = layout.row(align=True)
        row.operator("scant.live_view", icon="PAUSE" if s.live else "PLAY", text="Stop" if s.live else "Live View")
        row.operator("scant.snapshot", icon="IMAGE_DATA", text="")
        layout.prop(s, "live_interval")
        layout.prop(s, "highlight_overexposed")
        for name in ("scant live view", "scant histogram"):
            img = bpy.data.images.get(name)
            if img is not None and img.preview is not None:
                layout.template_icon(icon_value=img.preview.icon_id, scale=8 if name.endswith("view") else 3)
        col = layout.column(align=True)
        col.label(text=f"focus score {s.focus_score:.1f}")
        col.label(text=f"overexposed {100 * s.overexposed_fraction:.2f} %")


class VIEW3D_PT_scant_steppers(_ScantPanel, bpy.types.Panel):
    bl_label = "Stepper Control"
    bl_order = 3

    def draw(self, context):
        s = context.scene.scant
        col = self.layout.column(align=True)
        for axis in ("x", "y", "z"):
            row = col.row(align=True)
            row.prop(s, f"target_{axis}")
            row.operator("scant.move_axis", text="Move").axis = axis
        row = col.row(align=True)
        row.operator("scant.home", icon="HOME")
        row.operator("scant.zero_y")
        col.label(text=f"at X {s.pos_x:.3f}°  Y {s.pos_y:.3f}°  Z {s.pos_z:.3f} mm"
                  + ("" if s.homed else "  (not homed)"))


class VIEW3D_PT_scant_setup(_ScantPanel, bpy.types.Panel):
    bl_label = "Scanner Setup"
    bl_order = 4

    def draw(self, context):
        s = context.scene.scant
        layout = self.layout
        layout.prop(s, "project_dir")
        row = layout.row(align=True)
        row.prop(s, "preset_path", text="")
        row.operator("scant.load_preset", text="", icon="IMPORT")
        row.operator("scant.save_preset", text="", icon="EXPORT")
        grid = layout.grid_flow(columns=3, align=True)
        for axis in ("x", "y", "z"):
            for part in ("min", "max", "step"):
                grid.prop(s, f"{axis}_{part}")
        col = layout.column(align=True)
        col.prop(s, "stack")
        col.prop(s, "drop_blurred")
        col.prop(s, "mask")
        if s.scanning:
            layout.progress(factor=s.progress / 100.0, type="BAR", text=f"{s.progress:.0f} %")
            layout.operator("scant.abort_scan", icon="CANCEL")
        else:
            layout.operator("scant.start_scan", icon="REC")


class VIEW3D_PT_scant_info(_ScantPanel, bpy.types.Panel):
    bl_label = "Info"
    bl_order = 5
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        s = context.scene.scant
        col = self.layout.column(align=True)
        if s.status:
            col.label(text=s.status)
        for line in s.log.splitlines():
            col.label(text=line)


CLASSES = [VIEW3D_PT_scant_camera, VIEW3D_PT_scant_live_view, VIEW3D_PT_scant_steppers, VIEW3D_PT_scant_setup,
           VIEW3D_PT_scant_info]
