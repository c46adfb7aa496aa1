"""Long operations that leave Blender responsive: a worker thread or a child Blender, a timer, Esc.

A job is split in three: what must read Blender's data (on the main thread, when it is made), the long
part that never touches ``bpy`` (a worker thread for numpy work such as finding a pin or rigging, a
child Blender process rendering a saved copy of the scene), and what writes the result back (on the
main thread again, :meth:`finish`). Cancelling drops the long part's result, so Esc leaves the scene
as it was. A modal operator drives a job with :func:`modal_step` on its timer events; a script (or
redo) waits for it instead (:meth:`wait`), so both run the same code.
"""

from __future__ import annotations

import json
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path

import bpy

HELPERS = Path(__file__).resolve().parent / "helpers"


class ThreadJob:
    """``work()`` (numpy and scant_core only, never ``bpy``) on a worker thread; ``apply(result)`` on the
    main thread returns the one-line report. A cancelled job's thread runs to its end on its own and its
    result is dropped: it holds no Blender data, so nothing is left half-changed."""

    cancel_note = "nothing was changed"

    def __init__(self, label: str, work, apply):
        self.label = label
        self._work, self._apply = work, apply
        self.result = None
        self.error: BaseException | None = None
        self.cancelled = False
        self.started = time.monotonic()
        self.thread = threading.Thread(target=self._run, name=f"scant {label}", daemon=True)

    def _run(self) -> None:
        try:
            self.result = self._work()
        except Exception as exc:  # noqa: BLE001 - raised again on the main thread by finish()
            self.error = exc

    def start(self) -> "ThreadJob":
        self.started = time.monotonic()
        self.thread.start()
        return self

    @property
    def running(self) -> bool:
        return self.thread.is_alive() and not self.cancelled

    def poll(self) -> bool:
        return self.running

    @property
    def fraction(self) -> float:
        # The core functions report no progress: half way while the worker runs, all at the end.
        return 0.5 if self.running else 1.0

    def message(self) -> str:
        return f"{self.label}: {time.monotonic() - self.started:.0f} s (Esc cancels)"

    def cancel(self) -> None:
        self.cancelled = True

    def wait(self) -> None:
        self.thread.join()

    def finish(self, context) -> str:
        if self.error is not None:
            raise self.error
        return self._apply(self.result)


def child_blender_program(script: Path) -> list[str]:
    """The command that runs ``script`` in a fresh Blender: the Blender executable in the background
    without the user's add-ons, or this Python where ``bpy`` is a module (tests, the CLI's venv)."""
    if bpy.app.binary_path:  # empty where bpy is a module
        return [bpy.app.binary_path, "--background", "--factory-startup", "--python", str(script), "--"]
    return [sys.executable, str(script)]


class ChildRenderJob:
    """Renders a saved copy of the current scene in a child Blender (``helpers/render_copy.py``) while
    this one stays responsive; its ``scant-progress`` lines move the progress bar. ``apply(outputs)``
    (on the main thread) gets the files the child wrote. Cancelling stops the child at once; the
    scene here is never touched by it."""

    cancel_note = "nothing was written"

    def __init__(self, label: str, task: dict, apply):
        from .postprocess.process import ProcessRunner

        self.label = label
        self._apply = apply
        self.tmp = Path(tempfile.mkdtemp(prefix="scant-render-"))
        blend = self.tmp / "scene.blend"
        # A copy: the user's file keeps its name and its unsaved state; relative paths are remapped.
        bpy.ops.wm.save_as_mainfile(filepath=str(blend), copy=True, check_existing=False)
        self.result_path = self.tmp / "result.json"
        # This Blender's module path: a child started without the user's add-ons and extensions would
        # not find scant_core and the extension's wheels otherwise.
        job = {**task, "blend": str(blend), "result": str(self.result_path), "sys_path": [p for p in sys.path if p]}
        (self.tmp / "job.json").write_text(json.dumps(job))
        self.runner = ProcessRunner([[str(self.tmp / "job.json")]], program=child_blender_program(
            HELPERS / "render_copy.py"), label=label)
        self.started = time.monotonic()

    def start(self) -> "ChildRenderJob":
        self.started = time.monotonic()
        self.runner.start()
        return self

    @property
    def running(self) -> bool:
        return self.runner.running

    def poll(self) -> bool:
        return self.runner.poll()

    @property
    def fraction(self) -> float:
        return self.runner.fraction

    @property
    def cancelled(self) -> bool:
        return self.runner.cancelled

    def message(self) -> str:
        return (f"{self.label}: {100 * self.fraction:.0f} %, {time.monotonic() - self.started:.0f} s "
                "(Esc cancels)")

    def cancel(self) -> None:
        self.runner.cancel()
        shutil.rmtree(self.tmp, ignore_errors=True)

    def wait(self) -> None:
        self.runner.wait()

    def finish(self, context) -> str:
        from .postprocess.mesh import PostprocessError

        try:
            if self.runner.returncode != 0 or not self.result_path.exists():
                last = next((ln for ln in reversed(self.runner.log) if ln.startswith("error:")),
                            next((ln for ln in reversed(self.runner.log) if not ln.startswith("$ ")), ""))
                raise PostprocessError(f"{self.label} failed in the child Blender: {last.removeprefix('error: ')}"
                                       .rstrip(": "))
            outputs = [Path(p) for p in json.loads(self.result_path.read_text())["outputs"]]
            return self._apply(outputs)
        finally:
            shutil.rmtree(self.tmp, ignore_errors=True)


def _redraw(context) -> None:
    for area in context.screen.areas if getattr(context, "screen", None) else []:
        area.tag_redraw()


def end_modal(op, context) -> None:
    """Take the operator's timer off and close the progress indicator."""
    wm = context.window_manager
    if getattr(op, "_timer", None) is not None:
        wm.event_timer_remove(op._timer)
        op._timer = None
    wm.progress_end()
    context.window_manager.scant_runtime.job = ""


def modal_step(op, context, event_type: str) -> set:
    """One modal event for an operator running ``op._job``: Esc cancels (nothing changes), a timer event
    moves the progress and, once the job has ended, applies its result on this (the main) thread."""
    from .operators.base import scant_errors

    job = op._job
    s = context.scene.scant
    if event_type == "ESC" or job.cancelled:  # Esc here, or cancelled by unregister() (session.shutdown)
        job.cancel()
        end_modal(op, context)
        s.status = f"{job.label}: cancelled; {job.cancel_note}"
        op.report({"WARNING"}, s.status)
        return {"CANCELLED"}
    if event_type != "TIMER":
        return {"PASS_THROUGH"}
    if job.poll():
        s.progress = 100.0 * job.fraction
        context.window_manager.progress_update(int(100 * job.fraction))
        s.status = job.message()
        _redraw(context)
        return {"RUNNING_MODAL"}
    if not getattr(op, "_applying", False):  # one more redraw first: applying holds the main thread
        op._applying = True
        s.progress, s.status = 95.0, f"{job.label}: applying the result"
        context.window_manager.progress_update(95)
        _redraw(context)
        return {"RUNNING_MODAL"}
    end_modal(op, context)
    s.progress = 100.0
    try:
        message = job.finish(context)
    except scant_errors() as exc:
        s.status = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        op.report({"ERROR"}, s.status)
        return {"CANCELLED"}
    s.status = message
    op.report({"INFO"}, message)
    _redraw(context)
    return {"FINISHED"}


def start_modal(op, context, job) -> set:
    """Start ``job`` for a modal operator: a timer, the progress indicator, the job where
    ``unregister()`` can stop it."""
    from . import session

    op._job, op._applying = job.start(), False
    session.add_runner(job)
    wm = context.window_manager
    op._timer = wm.event_timer_add(0.25, window=context.window)
    wm.progress_begin(0, 100)
    wm.modal_handler_add(op)
    wm.scant_runtime.job = job.label
    context.scene.scant.status = job.message()
    return {"RUNNING_MODAL"}
