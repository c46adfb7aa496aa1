"""Landmark operators: place a template's landmarks on the rigged specimen, export them, add a scale bar.

Their settings are operator properties (the redo panel and the file browser show them)."""

from pathlib import Path

import bpy

from ..postprocess import landmarks
from ..postprocess.mesh import PostprocessError
from .base import ScantOperator, disabled, poll_mesh


def _templates(self, context):
    from scant_core.landmarks import list_templates

    return [(t.upper(), t, f"scant's {t} template") for t in list_templates()] + [
        ("FILE", "File…", "a landmark template of your own (JSON, as scant_core/landmarks/templates/)")]


def _mesh(context):
    obj = context.active_object
    if obj is None or obj.type != "MESH":
        raise PostprocessError("select the specimen's mesh")
    return obj


class SCANT_OT_place_landmarks(ScantOperator, bpy.types.Operator):
    """Place a template's landmarks on the selected rigged specimen, each carried by its bone"""

    bl_idname = "scant.place_landmarks"
    bl_label = "Place Landmarks"

    template: bpy.props.EnumProperty(name="Template", items=_templates)
    filepath: bpy.props.StringProperty(name="Template file", subtype="FILE_PATH")

    @classmethod
    def poll(cls, context):
        if not poll_mesh(cls, context):
            return False
        return landmarks.armature_of(context.active_object) is not None or disabled(
            cls, "rig the specimen first (Auto Rig): each landmark is carried by a bone")

    def run(self, context, s):
        source = Path(bpy.path.abspath(self.filepath)) if self.template == "FILE" else self.template.lower()
        if self.template == "FILE" and not self.filepath:
            raise PostprocessError("choose a template file, or one of scant's templates")
        placed = landmarks.place_landmarks(_mesh(context), source)
        notes = sum(1 for o in placed if o.get("scant_note"))
        return (f"placed {len(placed)} landmarks ({placed[0]['scant_template']})"
                + (f"; {notes} at the nearest surface point instead (see each one's scant_note)" if notes else ""))


class SCANT_OT_export_landmarks(ScantOperator, bpy.types.Operator):
    """Write the landmarks as they are now (posed, moved by hand) as CSV, 3D Slicer .mrk.json and TPS, with distances"""

    bl_idname = "scant.export_landmarks"
    bl_label = "Export Landmarks"
    bl_options = {"REGISTER"}  # writes files, changes no data: nothing to undo

    directory: bpy.props.StringProperty(name="Folder", subtype="DIR_PATH")
    specimen: bpy.props.StringProperty(name="Specimen id", description="written into every file; default: the "
                                       "mesh's name")

    @classmethod
    def poll(cls, context):
        if not poll_mesh(cls, context):
            return False
        return bool(landmarks.landmark_objects(context.active_object)) or disabled(
            cls, "the specimen has no landmarks: Place Landmarks first")

    def invoke(self, context, event):
        s = context.scene.scant
        if not self.directory and s.project_dir:
            from scant_core.project import ProjectPaths

            self.directory = str(ProjectPaths(Path(bpy.path.abspath(s.project_dir))).model_dir / "landmarks")
        if not self.directory:
            context.window_manager.fileselect_add(self)
            return {"RUNNING_MODAL"}
        return self.execute(context)

    def run(self, context, s):
        if not self.directory:
            raise PostprocessError("choose a folder for the landmark files")
        files = landmarks.export_landmarks(_mesh(context), Path(bpy.path.abspath(self.directory)),
                                           self.specimen or None)
        return f"wrote {', '.join(p.name for p in files.values())} to {files['csv'].parent}"


class SCANT_OT_add_scale_bar(ScantOperator, bpy.types.Operator):
    """Add a scale bar of a given length (mm) with its label, beside the selection, for renders"""

    bl_idname = "scant.add_scale_bar"
    bl_label = "Add Scale Bar"

    length_mm: bpy.props.FloatProperty(name="Length (mm)", default=5.0, min=0.01, soft_max=100.0)

    @classmethod
    def poll(cls, context):
        return context.mode == "OBJECT" or disabled(cls, "switch to Object Mode")

    def run(self, context, s):
        obj = context.active_object
        loc = (0.0, 0.0, 0.0)
        if obj is not None and obj.type == "MESH":
            from mathutils import Vector

            corners = [obj.matrix_world @ Vector(c) for c in obj.bound_box]
            loc = (min(c.x for c in corners), min(c.y for c in corners) - self.length_mm / 5.0,
                   min(c.z for c in corners))
        landmarks.add_scale_bar(self.length_mm, loc)
        return f"added a {self.length_mm:g} mm scale bar"


CLASSES = [SCANT_OT_place_landmarks, SCANT_OT_export_landmarks, SCANT_OT_add_scale_bar]
