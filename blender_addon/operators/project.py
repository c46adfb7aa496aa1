"""Open a scan project folder and summarise it (through scant_core, as the CLI does)."""

from pathlib import Path

import bpy


def summarise_project(folder: str) -> dict:
    """Plan and capture counts of a project folder; raises with a one-line message."""
    from scant_core.config import load_config
    from scant_core.project import Manifest, ProjectPaths

    paths = ProjectPaths(Path(bpy.path.abspath(folder)))
    cfg = load_config(paths.config)
    return {
        "name": cfg.project_name,
        "views": len(cfg.views()),
        "slices": len(cfg.slices()),
        "captures": len(Manifest(paths.manifest).read()),
    }


class SCANT_OT_open_project(bpy.types.Operator):
    """Read a project's scan.yaml and manifest and show what it holds"""

    bl_idname = "scant.open_project"
    bl_label = "Open Scan Project"
    bl_options = {"REGISTER"}

    directory: bpy.props.StringProperty(subtype="DIR_PATH")

    @classmethod
    def poll(cls, context):
        from .base import poll_no_scan

        return poll_no_scan(cls, context)

    def execute(self, context):
        settings = context.scene.scant
        folder = self.directory or settings.project_dir
        try:
            info = summarise_project(folder)
        except Exception as exc:  # scant_core errors are one line naming the file
            settings.status = str(exc).splitlines()[0]
            self.report({"ERROR"}, settings.status)
            return {"CANCELLED"}
        settings.project_dir = folder
        settings.project_name = info["name"]
        settings.views, settings.slices, settings.captures = info["views"], info["slices"], info["captures"]
        settings.status = f"{info['captures']} of {info['views'] * info['slices']} captures on disk"
        self.report({"INFO"}, f"{info['name']}: {settings.status}")
        return {"FINISHED"}

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}


CLASSES = [SCANT_OT_open_project]
