"""The Process panel's operator: from a finished scan to a model in the scene without leaving Blender.

Modal: the stages run as ``scant`` commands in a child process (``postprocess/process.py``) while a timer
reads their output into the status line and the window's progress indicator; Esc stops the stage under
way (what it finished stays; pressing again resumes). When the last stage ends, the model is imported.
"""

from pathlib import Path

import bpy

from .. import session
from ..postprocess import process, scene


# Properties as module constants: pyflakes reads the strings inside annotations as names.
POSES = bpy.props.EnumProperty(name="Poses", items=[
    ("refine", "Refined", "the scanner geometry, refined from the images (scant poses --refine)"),
    ("self-calibrate", "Self-calibrated", "the full scanner model from the images (--self-calibrate)"),
    ("self-calibrate-distance", "Self-calibrated, distance from focus",
     "the full scanner model from the images, its scale from the focus stacks (--self-calibrate --refine)"),
    ("none", "As calibrated", "the scanner geometry as scan.yaml has it")], default="refine")
IMPORT_MODEL = bpy.props.BoolProperty(name="Import the model", default=True)


class SCANT_OT_process_project(bpy.types.Operator):
    """Run what the project still lacks (stacking and masking, poses, reconstruction) off Blender's main thread, then import the model; Esc stops"""

    bl_idname = "scant.process_project"
    bl_label = "Process and Import"

    poses: POSES
    import_model: IMPORT_MODEL

    @classmethod
    def poll(cls, context):
        from .base import poll_no_job, poll_no_scan, poll_project

        return poll_project(cls, context) and poll_no_scan(cls, context) and poll_no_job(cls, context)

    def execute(self, context):
        s = context.scene.scant
        root = Path(bpy.path.abspath(s.project_dir))
        try:
            commands = process.missing_stages(root, self.poses)
        except ValueError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        if not commands:
            return self._finish(context, root, "nothing to do: the project has masks, cameras and a model")
        self._root = root
        self._runner = process.ProcessRunner(commands).start()
        session.add_runner(self._runner)
        self._timer = context.window_manager.event_timer_add(0.5, window=context.window)
        context.window_manager.progress_begin(0, 100)
        context.window_manager.modal_handler_add(self)
        context.window_manager.scant_runtime.job = f"processing {root.name}"  # other long operations wait
        s.status = f"processing {root.name}: " + ", ".join(c[0] for c in commands)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        wm = context.window_manager
        r = self._runner
        if event.type == "ESC":
            r.cancel()
            self._end(context)
            context.scene.scant.status = r.log[-1]
            self.report({"WARNING"}, r.log[-1])
            return {"CANCELLED"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        alive = r.poll()
        wm.progress_update(int(100 * r.fraction))
        context.scene.scant.status = r.message()
        context.scene.scant.log = "\n".join(list(r.log)[-session.LOG_LINES:])
        for area in context.screen.areas if context.screen else []:
            area.tag_redraw()
        if alive:
            return {"RUNNING_MODAL"}
        self._end(context)
        if r.returncode != 0:
            self.report({"ERROR"}, f"scant {r.stage} failed: " + next((ln for ln in reversed(r.log)
                                                                        if not ln.startswith("scant ")), ""))
            return {"CANCELLED"}
        self._finish(context, self._root, f"processed in {__import__('time').monotonic() - r.started:.0f} s")
        return {"FINISHED"}

    def _end(self, context):
        context.window_manager.event_timer_remove(self._timer)
        context.window_manager.progress_end()
        context.window_manager.scant_runtime.job = ""

    def _finish(self, context, root, message):
        if self.import_model:
            obj = scene.import_model(root)
            message += f"; imported {obj.name}"
        context.scene.scant.status = message
        self.report({"INFO"}, message)
        return {"FINISHED"}


CLASSES = [SCANT_OT_process_project]
