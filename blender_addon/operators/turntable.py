"""Turntable operators: set up and render a turn of the selection (or a camera orbit), and undo it.

Their settings are the operators' own properties (the redo panel and F9 show them); the number of
frames starts from the scene's Turntable setting. Pressed in the panel, the render runs in a child
Blender on a saved copy of the scene (a progress bar, Esc cancels); a script's call renders here.
"""

import time
from pathlib import Path

import bpy

from .. import jobs
from ..postprocess import lighting, scene
from ..postprocess.mesh import PostprocessError
from .base import BackgroundOperator, ScantOperator, disabled, poll_no_job


def _turnable(context) -> list:
    return scene.turntable_roots(context.selected_objects) if context.mode == "OBJECT" else []


# The operator's properties, named here: pyflakes reads the strings inside annotations as type names.
_FRAMES = bpy.props.IntProperty(name="Frames", default=120, min=1,
                                description="frames for one full turn (from the scene's Turntable setting)")
_ORBIT = bpy.props.BoolProperty(name="Orbit the camera", default=False,
                                description="the specimen stays still and the camera circles it")
_CAMERA = bpy.props.EnumProperty(name="Camera", items=[
    ("NEW", "New", "a camera framing the selection from slightly above"),
    ("SCENE", "Scene's camera", "the scene's active camera (a scan view's, for example)")], default="NEW")
_LOOK = bpy.props.EnumProperty(name="Look", items=[
    ("SCENE", "Scene", "the scene's own lights and world"),
    ("SCANNER", "Scanner", "the scanner's dome and LED rings around the camera, on black")], default="SCENE")
_FILEPATH = bpy.props.StringProperty(name="Video", subtype="FILE_PATH", default="//turntable.mp4")
_GIF = bpy.props.BoolProperty(name="Also a GIF", default=True)
_WIDTH = bpy.props.IntProperty(name="Width", default=640, min=16)
_HEIGHT = bpy.props.IntProperty(name="Height", default=480, min=16)
_SAMPLES = bpy.props.IntProperty(name="Samples", default=16, min=1)
_RENDER = bpy.props.BoolProperty(name="Render", default=True,
                                 description="off: set the turntable up only, to preview it in the viewport")


def turntable_render_job(what: str, mp4: Path | None, gif: Path | None, width: int, height: int,
                         samples: int) -> jobs.ChildRenderJob:
    """The scene's turntable (set up already) rendered by a child Blender from a saved copy."""
    started, frames = time.monotonic(), bpy.context.scene.frame_end - bpy.context.scene.frame_start + 1

    def apply(outputs):
        missing = [p for p in outputs if not p.exists()]
        if missing or not outputs:
            raise PostprocessError(f"{missing[0] if missing else mp4 or gif}: the turntable was not written")
        return (f"turntable ({what}, {frames} frames): wrote " + ", ".join(str(p) for p in outputs)
                + f" in {time.monotonic() - started:.0f} s")

    job = jobs.ChildRenderJob("rendering the turntable", {
        "kind": "turntable", "mp4": str(mp4) if mp4 else None, "gif": str(gif) if gif else None, "width": width,
        "height": height, "samples": samples}, apply)
    job.cancel_note = "nothing was written; the turntable stays set up (Remove Turntable takes it off)"
    return job


class SCANT_OT_render_turntable(BackgroundOperator, bpy.types.Operator):
    """Turn the selection once (a rigged specimen with its armature) or orbit a camera about it, and render
    the turn to an MP4 (and a GIF)"""

    bl_idname = "scant.render_turntable"
    bl_label = "Render Turntable"

    frames: _FRAMES
    orbit: _ORBIT
    camera: _CAMERA
    look: _LOOK
    filepath: _FILEPATH
    gif: _GIF
    width: _WIDTH
    height: _HEIGHT
    samples: _SAMPLES
    render: _RENDER
    scene_defaults = {"frames": "turntable_frames"}

    @classmethod
    def poll(cls, context):
        if context.mode != "OBJECT":
            return disabled(cls, "switch to Object Mode")
        return (bool(_turnable(context)) or disabled(cls, "select the specimen (its mesh or its armature)")) and \
            poll_no_job(cls, context)

    def invoke(self, context, event):
        if not self.render:  # set up only: nothing long to run
            return self.execute(context)
        return super().invoke(context, event)

    def start_job(self, context, s):
        what = self._set_up(context)
        mp4 = Path(bpy.path.abspath(self.filepath))
        return turntable_render_job(what, mp4, mp4.with_suffix(".gif") if self.gif else None, self.width,
                                    self.height, self.samples)

    def run(self, context, s):
        what = self._set_up(context)
        if not self.render:
            return f"turntable: {what}, one turn in {self.frames} frames"
        mp4 = Path(bpy.path.abspath(self.filepath))
        out = scene.render_turntable(mp4, mp4.with_suffix(".gif") if self.gif else None, self.width, self.height,
                                     "cycles", self.samples)
        return f"turntable ({what}, {self.frames} frames): wrote " + ", ".join(str(p) for p in out)

    def _set_up(self, context) -> str:
        """The turntable (pivot, keys, camera, lighting) in this scene; returns what turns."""
        roots = _turnable(context)
        if not roots:
            raise PostprocessError("select the specimen (its mesh or its armature) in Object Mode")
        cam = None
        if self.camera == "SCENE":
            cam = context.scene.camera
            if cam is None:
                raise PostprocessError("the scene has no active camera: choose Camera: New")
        # The frame size first: the new camera frames the selection in it.
        r = context.scene.render
        r.resolution_x, r.resolution_y, r.resolution_percentage = self.width, self.height, 100
        pivot = scene.setup_turntable(roots, self.frames, orbit=self.orbit, camera=cam,
                                      new_camera=self.camera == "NEW")
        cam = context.scene.camera
        if self.look == "SCANNER":
            made = lighting.build_scanner_lighting(cam, centre=pivot.location)
            for ob in made:
                if self.orbit:  # the dome rides with the orbiting camera, as on the scanner
                    ob.parent = pivot
                    ob.matrix_parent_inverse = pivot.matrix_world.inverted()
                # The scanner's port frames a macro lens; a wider camera would see the dome's outside.
                ob.visible_camera = False
        return f"{len(roots)} object(s) turning" if not self.orbit else f"{cam.name} orbiting"


class SCANT_OT_remove_turntable(ScantOperator, bpy.types.Operator):
    """Remove the turntable's pivot, animation and camera; the specimen stays as it stood at rest"""

    bl_idname = "scant.remove_turntable"
    bl_label = "Remove Turntable"

    @classmethod
    def poll(cls, context):
        return bpy.data.objects.get(scene.TURNTABLE) is not None or disabled(cls, "there is no turntable to remove")

    def run(self, context, s):
        return f"turntable removed; {scene.remove_turntable()} object(s) released"


class SCANT_OT_remove_scanner_lighting(ScantOperator, bpy.types.Operator):
    """Remove the recreated scanner lighting and give the scene its own world back"""

    bl_idname = "scant.remove_scanner_lighting"
    bl_label = "Remove Scanner Lighting"

    @classmethod
    def poll(cls, context):
        return (bpy.data.collections.get(lighting.COLLECTION) is not None or lighting.SAVED_WORLD in context.scene
                or disabled(cls, "there is no scanner lighting to remove"))

    def run(self, context, s):
        n = lighting.remove_scanner_lighting()
        world = context.scene.world.name if context.scene.world else "none"
        return f"scanner lighting removed ({n} objects); world: {world}"


CLASSES = [SCANT_OT_render_turntable, SCANT_OT_remove_turntable, SCANT_OT_remove_scanner_lighting]
