"""File › Import › scant project: a project folder (or its scan.yaml) opened as *Open Scan Project* does
and its textured model and scan cameras brought in as *Import Scan* does, through the same functions."""

from pathlib import Path

import bpy

from ..postprocess import mesh, scene
from .base import ScantOperator, disabled, poll_no_scan
from .project import summarise_project


def project_root(path: str) -> Path:
    """The project folder of a chosen folder or file inside it (its scan.yaml); a clear error otherwise."""
    from scant_core.project import ProjectPaths

    p = Path(bpy.path.abspath(path)) if path else Path()
    root = p.parent if p.is_file() else p
    if not path or not ProjectPaths(root).config.exists():
        raise mesh.PostprocessError(f"{p}: not a scan project (no scan.yaml); choose the project folder or "
                                    "its scan.yaml")
    return root


# Properties as module constants: pyflakes reads the strings inside annotations as names.
FILEPATH = bpy.props.StringProperty(name="Project", subtype="FILE_PATH",
                                    description="The project folder or its scan.yaml")
FILTER_GLOB = bpy.props.StringProperty(default="*.yaml", options={"HIDDEN"})
CAMERAS = bpy.props.BoolProperty(name="Scan cameras", default=True,
                                 description="Also the scan's cameras with their EDOF images")


class SCANT_OT_import_project(ScantOperator, bpy.types.Operator):
    """Import a scan project: its textured model (mm) with the project's settings, and its scan cameras"""

    bl_idname = "scant.import_project"
    bl_label = "Import scant project"
    bl_options = {"REGISTER", "UNDO"}  # adds objects: undoable

    filepath: FILEPATH
    filter_glob: FILTER_GLOB
    cameras: CAMERAS

    @classmethod
    def poll(cls, context):
        # The OBJ importer and the weld run in Object Mode; a running scan owns the project.
        return poll_no_scan(cls, context) and (context.mode == "OBJECT" or disabled(cls, "switch to Object Mode"))

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def run(self, context, s):
        from scant_core.project import ProjectPaths

        root = project_root(self.filepath)
        info = summarise_project(str(root))  # as Open Scan Project: the plan and what is on disk
        obj = scene.import_model(root)
        cams = scene.import_cameras(root) if self.cameras and ProjectPaths(root).cameras_json.exists() else []
        s.project_dir = str(root)
        s.project_name = info["name"]
        s.views, s.slices, s.captures = info["views"], info["slices"], info["captures"]
        if cams and not s.view:
            s.view = cams[0]["scant_view"]
        obj["scant_specimen"] = info["name"]
        scene.select_only(obj, context.view_layer)
        return (f"imported {info['name']}: {obj.name} ({len(obj.data.vertices)} vertices, mm) and "
                f"{len(cams)} cameras")


def _menu(self, context):
    self.layout.operator(SCANT_OT_import_project.bl_idname, text="scant project (scan.yaml)")


def menu_register():
    bpy.types.TOPBAR_MT_file_import.append(_menu)


def menu_unregister():
    bpy.types.TOPBAR_MT_file_import.remove(_menu)


CLASSES = [SCANT_OT_import_project]
