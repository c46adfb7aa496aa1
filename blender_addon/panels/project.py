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


CLASSES = [VIEW3D_PT_scant_project]
