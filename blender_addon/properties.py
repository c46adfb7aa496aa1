"""The add-on's settings: one PointerProperty on the scene (``scene.scant``)."""

import bpy


class SCANT_PG_settings(bpy.types.PropertyGroup):
    project_dir: bpy.props.StringProperty(
        name="Project", subtype="DIR_PATH", description="Scan project folder (holds scan.yaml)"
    )
    project_name: bpy.props.StringProperty(name="Name")
    views: bpy.props.IntProperty(name="Views", description="Views in the scan plan", min=0)
    slices: bpy.props.IntProperty(name="Slices", description="Focus slices per view", min=0)
    captures: bpy.props.IntProperty(name="Captures", description="Captures listed in manifest.jsonl", min=0)
    status: bpy.props.StringProperty(name="Status")


CLASSES = [SCANT_PG_settings]
