"""Animation operators: move the selected rig by a gait, joint angles or keypoints; render it; export glTF.

Their settings are the operators' own properties (the file browser and the redo panel show them), so
the scene's settings group stays as it is.
"""

from pathlib import Path

import bpy

from ..postprocess import animate
from ..postprocess.mesh import PostprocessError
from .base import ScantOperator


def _armature(context):
    obj = context.active_object
    arm = obj if obj is not None and obj.type == "ARMATURE" else (obj.parent if obj is not None else None)
    if arm is None or arm.type != "ARMATURE":
        raise PostprocessError("select the rigged specimen (or its armature): rig it first in the Model panel")
    return arm


def _scene_fps(scene) -> float:
    return scene.render.fps / scene.render.fps_base


class SCANT_OT_animate_motion(ScantOperator, bpy.types.Operator):
    """Key the selected rig: a tripod or wave gait, a joint-angle CSV, or 3D keypoints fitted by inverse kinematics"""

    bl_idname = "scant.animate_motion"
    bl_label = "Animate Rig"

    source: bpy.props.EnumProperty(name="Motion", items=[
        ("TRIPOD", "Tripod gait", "alternating tripods, duty factor 0.5"),
        ("WAVE", "Wave gait", "one leg at a time, back to front, duty factor 5/6"),
        ("ANGLES", "Joint angles", "a CSV of time and <bone>.<axis> in degrees"),
        ("KEYPOINTS", "Keypoints", "a DeepLabCut 3D / anipose CSV, fitted by inverse kinematics")], default="TRIPOD")
    filepath: bpy.props.StringProperty(name="File", subtype="FILE_PATH")
    mapping: bpy.props.StringProperty(name="Name mapping", subtype="FILE_PATH",
                                      description="recording names -> rig names (JSON or two-column CSV)")
    rate: bpy.props.FloatProperty(name="Recording rate (Hz)", default=100.0, min=0.1)
    cycles: bpy.props.FloatProperty(name="Cycles", default=2.0, min=0.1)
    frequency: bpy.props.FloatProperty(name="Frequency (Hz)", default=1.0, min=0.01)
    stride: bpy.props.FloatProperty(name="Stride (mm, 0: 0.35 legs)", default=0.0, min=0.0)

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
        path = Path(bpy.path.abspath(self.filepath)) if self.filepath else None
        mapping = kin.read_mapping(Path(bpy.path.abspath(self.mapping))) if self.mapping else {}
        note = ""
        if self.source in {"TRIPOD", "WAVE"}:
            motion = kin.walk(sk, self.source.lower(), fps=fps, cycles=self.cycles, frequency=self.frequency,
                              stride=self.stride or None).motion
        elif path is None:
            raise PostprocessError("choose the recording's file first")
        elif self.source == "ANGLES":
            t, angles, loc = kin.read_joint_angles(path, sk.names, mapping)
            motion = kin.resample_angles(t, angles, loc, sk.names, fps)
        else:
            tracks = kin.resample_tracks(kin.read_keypoints(path).renamed(mapping), self.rate, fps)
            fit = kin.fit_keypoints(sk, tracks, fps, source=str(path))
            report = path.with_suffix(".fit.csv")
            fit.write_report(report)
            note = f"; IK misfit up to {max(fit.summary().values()):.3f} mm RMS ({report.name})"
            motion = fit.motion
        n = animate.keyframe_motion(arm, motion)
        return f"{arm.name}: {n} frames keyed at {fps:g} fps{note}"


class SCANT_OT_render_animation(ScantOperator, bpy.types.Operator):
    """Render the animated rig to an MP4 (and a GIF) at the scene's size, with a follow or orbit camera"""

    bl_idname = "scant.render_animation"
    bl_label = "Render Animation"

    filepath: bpy.props.StringProperty(name="Video", subtype="FILE_PATH", default="//animation.mp4")
    gif: bpy.props.BoolProperty(name="Also a GIF", default=True)
    camera: bpy.props.EnumProperty(name="Camera", items=[("follow", "Follow", ""), ("orbit", "Orbit", ""),
                                                         ("fixed", "Fixed", "")], default="follow")
    look: bpy.props.EnumProperty(name="Look", items=[("studio", "Studio", "floor and area lights"),
                                                     ("scanner", "Scanner", "the scanner's dome and LED rings")],
                                 default="studio")
    samples: bpy.props.IntProperty(name="Samples", default=16, min=1)

    def run(self, context, s):
        import numpy as np

        arm = _armature(context)
        scene = context.scene
        root = next(b.name for b in arm.data.bones if b.parent is None)
        path = []
        for f in range(scene.frame_start, scene.frame_end + 1):
            scene.frame_set(f)
            path.append(np.array(arm.matrix_world @ arm.pose.bones[root].head))
        sk = animate.skeleton_from_armature(arm)
        extent = float(np.ptp(np.vstack([sk.heads, sk.tails]), axis=0).max())
        cam = animate.setup_camera(np.array(path), extent, self.camera, scene.frame_start)
        if self.look == "scanner":
            animate.scanner_look(cam)
        else:
            animate.studio_look(float(np.vstack([sk.heads, sk.tails])[:, 2].min()), extent)
        mp4 = Path(bpy.path.abspath(self.filepath))
        out = animate.render_animation(mp4, mp4.with_suffix(".gif") if self.gif else None, scene.render.resolution_x,
                                       scene.render.resolution_y, "cycles", self.samples)
        return "wrote " + ", ".join(p.name for p in out)


class SCANT_OT_export_animation_gltf(ScantOperator, bpy.types.Operator):
    """Export the animated rig and its specimen mesh as glTF (.glb), every frame sampled"""

    bl_idname = "scant.export_animation_gltf"
    bl_label = "Export Animated glTF"

    filepath: bpy.props.StringProperty(name="glTF", subtype="FILE_PATH", default="//animation.glb")

    def run(self, context, s):
        arm = _armature(context)
        meshes = [o for o in arm.children if o.type == "MESH"]
        out = animate.export_gltf(Path(bpy.path.abspath(self.filepath)), [arm, *meshes])
        return f"wrote {out.name}"


CLASSES = [SCANT_OT_animate_motion, SCANT_OT_render_animation, SCANT_OT_export_animation_gltf]
