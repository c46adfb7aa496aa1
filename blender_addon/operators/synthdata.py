"""Synthetic training data from the rigged specimen in this file: ``scant synth-data`` in the background."""

import subprocess
import sys
from pathlib import Path

import bpy

from .base import ScantOperator

# The running generations (the process handles must outlive the operator call).
RUNNING: dict[str, subprocess.Popen] = {}


def _bound_mesh(context):
    """A mesh with an Armature modifier pointing at an armature: what synth-data renders."""
    objs = [context.active_object, *context.selected_objects, *context.scene.objects]
    for o in objs:
        if o is not None and o.type == "MESH" and any(m.type == "ARMATURE" and m.object for m in o.modifiers):
            return o
    return None


class SCANT_OT_synth_data(ScantOperator, bpy.types.Operator):
    """Render labelled training images (COCO, YOLO, DeepLabCut) of the rigged specimen in a background process"""

    bl_idname = "scant.synth_data"
    bl_label = "Synthetic Training Data"
    bl_options = {"REGISTER"}

    # Operator properties, set in the dialog (declared through __annotations__ as Blender reads them).
    __annotations__ = {
        "out": bpy.props.StringProperty(name="Output folder", subtype="DIR_PATH", default="//synthetic"),
        "n": bpy.props.IntProperty(name="Samples", default=100, min=1),
        "size": bpy.props.IntProperty(name="Size (px)", default=1024, min=16),
        "seed": bpy.props.IntProperty(name="Seed", default=0, min=0),
        "engine": bpy.props.EnumProperty(name="Engine", items=[("cycles", "Cycles", "CPU path tracing"),
                                                              ("eevee", "EEVEE", "rasteriser (slow without a GPU)")]),
        "samples": bpy.props.IntProperty(name="Render samples", default=0, min=0,
                                         description="0: the engine's default (Cycles 8, EEVEE 1)"),
        "pose": bpy.props.EnumProperty(name="Poses", items=[
            ("mixed", "Mixed", "one of the others per individual"),
            ("random", "Random", "every joint on its own, within its limits"),
            ("symmetric", "Symmetric", "right joints mirror the left"),
            ("gait", "Walking", "a moment of a tripod or wave gait")]),
        "max_individuals": bpy.props.IntProperty(name="Individuals (max)", default=3, min=1, max=15),
        "camera_shake": bpy.props.FloatProperty(name="Camera shake", default=0.2, min=0.0, max=1.0,
                                                subtype="FACTOR", description="share of samples with camera shake"),
        "animal_motion": bpy.props.FloatProperty(name="Animal motion", default=0.15, min=0.0, max=1.0,
                                                 subtype="FACTOR",
                                                 description="share of individuals moving while the shutter is open"),
        "wait": bpy.props.BoolProperty(name="Wait", default=False, options={"HIDDEN"},
                                       description="block until done (scripts and tests)"),
    }

    @classmethod
    def poll(cls, context):
        # Greyed out with the reason (poll_message_set) rather than failing on click.
        if context.mode != "OBJECT":
            cls.poll_message_set("switch to Object Mode")
            return False
        if _bound_mesh(context) is None:
            cls.poll_message_set("no mesh bound to an armature: rig the specimen first (Rig panel)")
            return False
        return True

    def invoke(self, context, event):
        return context.window_manager.invoke_props_dialog(self)

    def run(self, context, s):
        chosen = _bound_mesh(context)
        if chosen is None:
            raise ValueError("no mesh bound to an armature: rig the specimen first (Rig panel)")
        out = Path(bpy.path.abspath(self.out)).resolve()
        out.mkdir(parents=True, exist_ok=True)
        source = out / "source.blend"
        # A copy of this file as it is now: the worker opens it in its own Blender process.
        # The chosen specimen is tagged in the copy: a file may hold several rigs.
        chosen["scant_synth_source"] = True
        try:
            bpy.ops.wm.save_as_mainfile(filepath=str(source), copy=True)
        finally:
            del chosen["scant_synth_source"]
        cmd = [sys.executable, "-m", "scant_core.cli", "synth-data", str(source), "--n", str(self.n),
               "--out", str(out), "--size", f"{self.size}x{self.size}", "--seed", str(self.seed),
               "--engine", self.engine, "--samples", str(self.samples), "--pose", self.pose,
               "--max-individuals", str(self.max_individuals), "--camera-shake", str(self.camera_shake),
               "--animal-motion", str(self.animal_motion)]
        log = open(out / "synth-data.log", "w")
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=str(out))
        RUNNING[str(out)] = proc
        if self.wait:
            code = proc.wait()
            if code != 0:
                raise OSError(f"synth-data failed (exit {code}): see {out / 'synth-data.log'}")
            return f"{self.n} samples in {out}; contact sheet: {out / 'report' / 'contact_sheet.jpg'}"
        return f"rendering {self.n} samples in the background into {out} (log: synth-data.log)"


CLASSES = [SCANT_OT_synth_data]
