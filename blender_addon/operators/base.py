"""The operators' shared shape: read the settings, call one function, report in one line.

Conventions (docs/blender.md, "Blender conventions"): every operator has a ``poll`` that greys it out
with a reason (``poll_message_set``) where it cannot run; per-invocation parameters are operator
properties (F9 and the redo panel adjust them), starting from the scene's settings where the panels
show those (``scene_defaults``); undo only for operators that change Blender data; long work runs
on a worker or a child Blender with a progress bar and Esc (:class:`BackgroundOperator`).
"""


def scant_errors() -> tuple[type[BaseException], ...]:
    """The errors scant raises for bad input or hardware trouble: each is one line naming what to do."""
    from scant_core.config import ConfigError
    from scant_core.hardware.cameras.base import CameraError
    from scant_core.hardware.scanner import ScannerError
    from scant_core.hardware.tic import TicError
    from scant_core.postprocess.pin import PinNotFoundError
    from scant_core.scanning import ScanError

    from ..postprocess.mesh import PostprocessError

    return (PostprocessError, PinNotFoundError, ConfigError, CameraError, ScannerError, TicError, ScanError,
            OSError, ValueError)


# --- poll helpers: each returns True, or sets the reason the button is greyed out and returns False.

def disabled(cls, reason: str) -> bool:
    cls.poll_message_set(reason)
    return False


def scan_running() -> bool:
    from .. import session

    sess = session.current_session()
    return sess is not None and sess.running


def poll_no_scan(cls, context) -> bool:
    return not scan_running() or disabled(cls, "a scan is running: wait for it to end, or Abort Scan")


def poll_mesh(cls, context, edit_mode: bool = False) -> bool:
    """An active mesh in Object Mode (or Edit Mode where the operator reads the selected vertices)."""
    obj = context.active_object
    if obj is None or obj.type != "MESH":
        return disabled(cls, "select the specimen's mesh (make it the active object)")
    if context.mode != "OBJECT" and not (edit_mode and context.mode == "EDIT_MESH"):
        return disabled(cls, "switch to Object Mode")
    return True


def poll_project(cls, context) -> bool:
    return bool(context.scene.scant.project_dir) or disabled(
        cls, "open a scan project first (Scan Project panel)")


def poll_no_job(cls, context) -> bool:
    """One long operation at a time (they share the progress bar and Esc)."""
    from .. import session

    job = context.window_manager.scant_runtime.job
    return not (job and session.job_running()) or disabled(
        cls, f"{job} is running: wait for it, or press Esc to cancel it")


class ScantOperator:
    """Runs ``run(context, settings)``; a scant error becomes a one-line report and CANCELLED, not a traceback.

    ``scene_defaults`` maps an operator property to the scene setting it starts from when not given
    (the panel's value for a button press, a script's call without it); a redo keeps what was used.
    Undo is on by default (most operators change Blender data); an operator that only writes files or
    drives hardware sets ``bl_options = {"REGISTER"}``, so a redo never writes or moves again.
    """

    bl_options = {"REGISTER", "UNDO"}
    scene_defaults: dict = {}

    def take_scene_defaults(self, context) -> None:
        s = context.scene.scant
        for prop, setting in self.scene_defaults.items():
            if not self.properties.is_property_set(prop):
                setattr(self, prop, getattr(s, setting))

    def execute(self, context):
        settings = context.scene.scant
        self.take_scene_defaults(context)
        try:
            message = self.run(context, settings)
        except scant_errors() as exc:
            settings.status = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            self.report({"ERROR"}, settings.status)
            return {"CANCELLED"}
        if message:
            settings.status = message
            self.report({"INFO"}, message)
        return {"FINISHED"}


class BackgroundOperator(ScantOperator):
    """A long operation. Pressed in the UI (``invoke``) it runs ``start_job``'s job off the main thread,
    modal, with a progress bar and Esc to cancel (``jobs.modal_step``); from a script or a redo
    (``execute``) the same job runs and is waited for, unless ``run`` is overridden to do the work
    in-process."""

    def start_job(self, context, settings):
        raise NotImplementedError

    def invoke(self, context, event):
        from .. import jobs

        s = context.scene.scant
        self.take_scene_defaults(context)
        try:
            job = self.start_job(context, s)
        except scant_errors() as exc:
            s.status = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            self.report({"ERROR"}, s.status)
            return {"CANCELLED"}
        return jobs.start_modal(self, context, job)

    def modal(self, context, event):
        from .. import jobs

        return jobs.modal_step(self, context, event.type)

    def run(self, context, settings):
        job = self.start_job(context, settings).start()
        job.wait()
        return job.finish(context)
