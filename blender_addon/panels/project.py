"""The project panel: the folder, what it holds, and the progress of a long operation under way."""

import bpy


class VIEW3D_PT_scant_project(bpy.types.Panel):
    bl_label = "Scan Project"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "scant"
    bl_order = 0

    def draw(self, context):
        settings = context.scene.scant
        layout = self.layout
        layout.prop(settings, "project_dir")
        layout.operator("scant.open_project", icon="FILE_FOLDER")
        if settings.project_name:
            col = layout.column(align=True)
            col.label(text=settings.project_name)
            col.label(text=f"{settings.views} views x {settings.slices} slices")
            col.label(text=settings.status)
        runtime = context.window_manager.scant_runtime
        if runtime.job:  # a long operation under way (a render, a pin search, rigging, processing)
            layout.progress(factor=runtime.progress / 100.0, type="BAR", text=runtime.job)
            layout.label(text="Esc cancels", icon="INFO")


CLASSES = [VIEW3D_PT_scant_project]
