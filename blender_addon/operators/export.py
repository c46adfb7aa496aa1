"""File › Export › scant specimen: the active specimen as other tools open it (GLB in metres, STL / PLY /
OBJ in millimetres, a JSON sidecar), through the core's ``scant_core.meshio.export_specimen``."""

from pathlib import Path

import bpy

from ..postprocess import measure, mesh
from .base import ScantOperator


class SCANT_OT_export_specimen(ScantOperator, bpy.types.Operator):
    """Export the active specimen as posed and cleaned: GLB (metres), STL, PLY, OBJ (mm) and a JSON sidecar"""

    bl_idname = "scant.export_specimen"
    bl_label = "Export scant specimen"
    bl_options = {"REGISTER"}  # writes files, changes no data: nothing to undo

    directory: bpy.props.StringProperty(name="Folder", subtype="DIR_PATH")
    formats: bpy.props.EnumProperty(
        name="Formats", options={"ENUM_FLAG"}, default={"glb", "stl", "ply", "obj"},
        items=[("glb", "GLB", "glTF binary, metres (glTF's unit), Y-up"), ("stl", "STL", "millimetres"),
               ("ply", "PLY", "millimetres"), ("obj", "OBJ", "millimetres")])
    name: bpy.props.StringProperty(name="File name", default="", description="Stem of the files (default: the object's)")

    @classmethod
    def poll(cls, context):
        return context.active_object is not None and context.active_object.type == "MESH"

    def invoke(self, context, event):
        if not self.directory:
            s = context.scene.scant
            root = Path(bpy.path.abspath(s.project_dir)) if s.project_dir else Path(bpy.path.abspath("//"))
            self.directory = str(root / "export")
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def run(self, context, s):
        from scant_core.meshio import EXPORT_UNITS, export_specimen

        obj = mesh.require_mesh(context.active_object)
        project = obj.get("scant_project") or (bpy.path.abspath(s.project_dir) if s.project_dir else "")
        if not project:
            raise mesh.PostprocessError("no scan project for this object: set the project folder (Scanner setup) "
                                        "or import it with Import Scan")
        if not self.directory:
            raise mesh.PostprocessError("choose a folder to export to")
        v, f = measure.evaluated_arrays(obj)  # as the user sees it, in mm
        steps = [x for x in measure.steps(obj).split(";") if x]
        files = export_specimen(Path(project), sorted(self.formats), Path(bpy.path.abspath(self.directory)),
                                name=self.name or bpy.path.clean_name(obj.name), vertices=v, faces=f,
                                steps=[f"Blender: {x}" for x in steps])
        return "exported " + ", ".join(f"{p.name} ({EXPORT_UNITS.get(k, 'sidecar')})" for k, p in files.items())


def _menu(self, context):
    self.layout.operator(SCANT_OT_export_specimen.bl_idname, text="scant specimen (.glb, .stl, .ply, .obj)")


def menu_register():
    bpy.types.TOPBAR_MT_file_export.append(_menu)


def menu_unregister():
    bpy.types.TOPBAR_MT_file_export.remove(_menu)


CLASSES = [SCANT_OT_export_specimen]
