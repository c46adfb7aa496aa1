"""Animation operators: move the selected rig by a gait, joint angles or keypoints; render it; export glTF.

Their settings are the operators' own properties (the file browser, the redo panel and F9 show them);
the render's size, samples and frame range start from the scene's. *Render Animation* renders a copy
of this file in a separate process (``helpers/animate_render.py``): Blender stays usable, the status
line counts the frames, Esc stops it, and the camera and lights it needs are made in the copy, not
here, so it changes nothing to undo.
"""

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import bpy

from .. import session
from ..postprocess import animate
from ..postprocess.mesh import PostprocessError
from .base import ScantOperator, scant_errors

HELPER = Path(__file__).resolve().parents[1] / "helpers" / "animate_render.py"


def _find_armature(context):
    obj = context.active_object
    arm = obj if obj is not None and obj.type == "ARMATURE" else (obj.parent if obj is not None else None)
    return arm if arm is not None and arm.type == "ARMATURE" else None


def _armature(context):
    arm = _find_armature(context)
    if arm is None:
        raise PostprocessError("select the rigged specimen (or its armature): rig it first in the Model panel")
    return arm


def _animated(context) -> bool:
    arm = _find_armature(context)
    return arm is not None and bool(animate.action_fcurves(arm))


def _poll(cls, context, need_keys: bool) -> bool:
    """Whether the operator can run, with the reason Blender shows on the greyed-out button when not."""
    if context.mode not in {"OBJECT", "POSE"}:
        cls.poll_message_set("switch to Object or Pose Mode")
        return False
    if _find_armature(context) is None:
        cls.poll_message_set("select the rigged specimen (or its armature): rig it first")
        return False
    if need_keys and not _animated(context):
        cls.poll_message_set("animate the rig first (a gait or a recording)")
        return False
    return True


def _scene_fps(scene) -> float:
    return scene.render.fps / scene.render.fps_base


# The operators' properties, named here: pyflakes reads the strings inside annotations as type names.
_SOURCE = bpy.props.EnumProperty(name="Motion", items=[
    ("TRIPOD", "Tripod gait", "alternating tripods, duty factor 0.5"),
    ("WAVE", "Wave gait", "one leg at a time, back to front, duty factor 5/6"),
    ("ANGLES", "Joint angles", "a CSV of time and <bone>.<axis> in degrees"),
    ("KEYPOINTS", "Keypoints", "3D keypoints fitted by inverse kinematics: DeepLabCut 3D / anipose CSV or "
                               "SLEAP HDF5 (triangulated)")], default="TRIPOD")
_FILEPATH = bpy.props.StringProperty(name="File", subtype="FILE_PATH")
_MAPPING = bpy.props.StringProperty(name="Name mapping", subtype="FILE_PATH",
                                    description="recording names -> rig names (JSON or two-column CSV)")
_SOURCE_RIG = bpy.props.StringProperty(
    name="Recorded on rig", subtype="FILE_PATH",
    description="the recording was made on another specimen of the same layout: its rig (a bones JSON such as "
                "OTHER/model/rig.json, or its project folder); the motion is retargeted to this rig")
_RATE = bpy.props.FloatProperty(name="Recording rate (Hz)", default=100.0, min=0.1,
                                description="the keypoint recording's frame rate (resampled to the scene's)")
_MIN_SCORE = bpy.props.FloatProperty(name="Minimum confidence", default=0.5, min=0.0, max=1.0,
                                     description="keypoints with a lower confidence are dropped")
_CYCLES = bpy.props.FloatProperty(name="Cycles", default=2.0, min=0.1)
_FREQUENCY = bpy.props.FloatProperty(name="Frequency (Hz)", default=1.0, min=0.01)
_STRIDE = bpy.props.FloatProperty(name="Stride (mm, 0: 0.35 legs)", default=0.0, min=0.0)
_VIDEO = bpy.props.StringProperty(name="Video", subtype="FILE_PATH", default="//animation.mp4")
_GIF = bpy.props.BoolProperty(name="Also a GIF", default=True)
_CAMERA = bpy.props.EnumProperty(name="Camera", items=[("follow", "Follow", "rides along with the body"),
                                                       ("orbit", "Orbit", "follows and circles it once"),
                                                       ("fixed", "Fixed", "frames the whole walk")],
                                 default="follow")
_LOOK = bpy.props.EnumProperty(name="Look", items=[("studio", "Studio", "floor and area lights"),
                                                   ("scanner", "Scanner", "the scanner's dome and LED rings")],
                               default="studio")
_WIDTH = bpy.props.IntProperty(name="Width", default=640, min=16, description="from the scene's resolution")
_HEIGHT = bpy.props.IntProperty(name="Height", default=480, min=16, description="from the scene's resolution")
_SAMPLES = bpy.props.IntProperty(name="Samples", default=16, min=1, description="from the scene's render samples")
_FRAME_START = bpy.props.IntProperty(name="First frame", default=1, min=0, description="from the scene's range")
_FRAME_END = bpy.props.IntProperty(name="Last frame", default=250, min=0, description="from the scene's range")
_WAIT = bpy.props.BoolProperty(name="Wait", default=False, options={"HIDDEN"},
                               description="block until the render is done (scripts and tests)")
_GLTF = bpy.props.StringProperty(name="glTF", subtype="FILE_PATH", default="//animation.glb")


class SCANT_OT_animate_motion(ScantOperator, bpy.types.Operator):
    """Key the selected rig: a tripod or wave gait, a joint-angle CSV, or 3D keypoints fitted by inverse kinematics"""

    bl_idname = "scant.animate_motion"
    bl_label = "Animate Rig"
    bl_options = {"REGISTER", "UNDO"}  # keys the armature: undoable

    source: _SOURCE
    filepath: _FILEPATH
    mapping: _MAPPING
    source_rig: _SOURCE_RIG
    rate: _RATE
    min_score: _MIN_SCORE
    cycles: _CYCLES
    frequency: _FREQUENCY
    stride: _STRIDE

    @classmethod
    def poll(cls, context):
        return _poll(cls, context, need_keys=False)

    def invoke(self, context, event):
        if self.source in {"ANGLES", "KEYPOINTS"} and not self.filepath:
            context.window_manager.fileselect_add(self)
            return {"RUNNING_MODAL"}
        return self.execute(context)

    def run(self, context, s):
        from scant_core import kinematics as kin

        arm = _armature(context)
        sk = animate.skeleton_from_armature(arm)
        fps = _scene_fps(context.scene)

        def file(p):
            return str(Path(bpy.path.abspath(p))) if p else None

        opts = {"fps": fps, "map": file(self.mapping), "source_rig": file(self.source_rig),
                "min_score": self.min_score, "cycles": self.cycles, "frequency": self.frequency,
                "stride": self.stride or None}
        if self.source in {"TRIPOD", "WAVE"}:
            if self.source_rig:
                raise PostprocessError("a gait is made for this rig: clear 'Recorded on rig' (it retargets recordings)")
            opts["gait"] = self.source.lower()
        elif not self.filepath:
            raise PostprocessError("choose the recording's file first")
        elif self.source == "ANGLES":
            opts["angles"] = file(self.filepath)
        else:
            opts.update(keypoints=file(self.filepath), rate=self.rate)
        motion, fit = kin.build_motion(opts, sk)
        note = ""
        if fit is not None:
            report = Path(opts["keypoints"]).with_suffix(".fit.csv")
            fit.write_report(report)
            note = f"; IK misfit up to {max(fit.summary().values()):.3f} mm RMS ({report.name})"
            if fit.unobservable():
                note += f"; not seen by the points: {', '.join(fit.unobservable())}"
        if self.source_rig:
            note += f"; retargeted from {Path(opts['source_rig']).name}"
        n = animate.keyframe_motion(arm, motion)
        return f"{arm.name}: {n} frames keyed at {fps:g} fps{note}"


class _RenderJob:
    """The render's process as the session's shutdown sees a background job: unregistering stops it."""

    def __init__(self, proc: subprocess.Popen):
        self.proc = proc

    @property
    def running(self) -> bool:
        return self.proc.poll() is None

    def cancel(self) -> None:
        self.proc.terminate()
        self.proc.wait()


class SCANT_OT_render_animation(bpy.types.Operator):
    """Render the animated rig to an MP4 (and a GIF) with a follow, orbit or fixed camera, in a separate process; Esc stops"""

    bl_idname = "scant.render_animation"
    bl_label = "Render Animation"
    bl_options = {"REGISTER"}  # renders a copy of the file: nothing here changes, nothing to undo

    filepath: _VIDEO
    gif: _GIF
    camera: _CAMERA
    look: _LOOK
    width: _WIDTH
    height: _HEIGHT
    samples: _SAMPLES
    frame_start: _FRAME_START
    frame_end: _FRAME_END
    wait: _WAIT

    @classmethod
    def poll(cls, context):
        return _poll(cls, context, need_keys=True)

    def _scene_defaults(self, context) -> None:
        """What the caller did not set comes from the scene: its resolution, render samples and range."""
        sc = context.scene
        for name, value in (("width", sc.render.resolution_x), ("height", sc.render.resolution_y),
                            ("samples", sc.scant.render_samples), ("frame_start", sc.frame_start),
                            ("frame_end", sc.frame_end)):
            if not self.properties.is_property_set(name):
                setattr(self, name, value)

    def _fail(self, context, message):
        context.scene.scant.status = message
        self.report({"ERROR"}, message)
        return {"CANCELLED"}

    def execute(self, context):
        self._scene_defaults(context)
        try:
            arm = _armature(context)
            if self.frame_end < self.frame_start:
                raise PostprocessError(f"frames {self.frame_start}-{self.frame_end}: the last comes before the first")
        except scant_errors() as exc:
            return self._fail(context, str(exc).splitlines()[0])
        mp4 = Path(bpy.path.abspath(self.filepath))
        self._mp4, self._total = mp4, self.frame_end - self.frame_start + 1
        self._tmp = Path(tempfile.mkdtemp(prefix="scant-animate-"))
        self._frames_dir = self._tmp / "frames"
        blend = self._tmp / "scene.blend"
        sc = context.scene
        keep = sc.frame_start, sc.frame_end
        sc.frame_start, sc.frame_end = self.frame_start, self.frame_end
        try:
            bpy.ops.wm.save_as_mainfile(filepath=str(blend), copy=True)  # the copy renders; this file stays
        finally:
            sc.frame_start, sc.frame_end = keep
        job = {"blend": str(blend), "armature": arm.name, "mp4": str(mp4),
               "gif": str(mp4.with_suffix(".gif")) if self.gif else None, "size": [self.width, self.height],
               "samples": self.samples, "camera": self.camera, "look": self.look, "frames_dir": str(self._frames_dir)}
        (self._tmp / "job.json").write_text(json.dumps(job))
        if bpy.app.binary_path and Path(bpy.app.binary_path).name.lower().startswith("blender"):
            cmd = [bpy.app.binary_path, "--background", "--factory-startup", "--python", str(HELPER), "--",
                   str(self._tmp / "job.json")]
        else:  # bpy as a Python module (the venv): its Python runs the helper
            cmd = [sys.executable, str(HELPER), str(self._tmp / "job.json")]
        self._log = open(self._tmp / "render.log", "w")
        self._proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT)
        session.add_runner(_RenderJob(self._proc))
        self._started = time.monotonic()
        if self.wait or context.window is None:
            self._proc.wait()
            return self._done(context)
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.5, window=context.window)
        wm.progress_begin(0, self._total)
        wm.modal_handler_add(self)
        sc.scant.status = f"rendering {self._total} frames to {mp4.name} in the background (Esc stops)"
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        wm = context.window_manager
        if event.type == "ESC":
            self._proc.terminate()
            self._proc.wait()
            self._end(context)
            return self._fail(context, f"render stopped; {self._count()} of {self._total} frames were done")
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        n = self._count()
        wm.progress_update(n)
        context.scene.scant.status = (f"rendering {self._mp4.name}: frame {n} of {self._total} "
                                      f"({time.monotonic() - self._started:.0f} s; Esc stops)")
        for area in context.screen.areas if context.screen else []:
            area.tag_redraw()
        if self._proc.poll() is None:
            return {"RUNNING_MODAL"}
        self._end(context)
        return self._done(context)

    def _count(self) -> int:
        return len(list(self._frames_dir.glob("*.png"))) if self._frames_dir.exists() else 0

    def _end(self, context):
        context.window_manager.event_timer_remove(self._timer)
        context.window_manager.progress_end()

    def _done(self, context):
        self._log.close()
        log = (self._tmp / "render.log").read_text().splitlines()
        if self._proc.returncode != 0:
            why = next((ln.removeprefix("error: ") for ln in log if ln.startswith("error:")), None)
            return self._fail(context, why or f"the render failed (exit {self._proc.returncode}): see "
                                              f"{self._tmp / 'render.log'}")
        try:
            written = json.loads(next(ln for ln in reversed(log) if ln.startswith("{")))["written"]
        except (StopIteration, json.JSONDecodeError, KeyError):
            return self._fail(context, f"the render gave no result: see {self._tmp / 'render.log'}")
        message = (f"{self._total} frames in {time.monotonic() - self._started:.0f} s: wrote "
                   + ", ".join(Path(p).name for p in written))
        context.scene.scant.status = message
        self.report({"INFO"}, message)
        return {"FINISHED"}


class SCANT_OT_export_animation_gltf(ScantOperator, bpy.types.Operator):
    """Export the animated rig and its specimen mesh as glTF (.glb), every frame sampled"""

    bl_idname = "scant.export_animation_gltf"
    bl_label = "Export Animated glTF"
    bl_options = {"REGISTER"}  # writes a file, changes no data: nothing to undo

    filepath: _GLTF

    @classmethod
    def poll(cls, context):
        return _poll(cls, context, need_keys=True)

    def run(self, context, s):
        arm = _armature(context)
        meshes = [o for o in arm.children if o.type == "MESH"]
        mode = context.mode
        if mode == "POSE":  # the exporter selects objects, which Pose Mode does not allow
            bpy.ops.object.mode_set(mode="OBJECT")
        try:
            out = animate.export_gltf(Path(bpy.path.abspath(self.filepath)), [arm, *meshes])
        finally:
            if mode == "POSE":
                bpy.ops.object.mode_set(mode="POSE")
        return f"wrote {out.name}"


CLASSES = [SCANT_OT_animate_motion, SCANT_OT_render_animation, SCANT_OT_export_animation_gltf]
