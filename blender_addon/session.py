"""The scanner as the add-on holds it: devices opened once, scans on a worker thread.

Blender's data may only be touched on the main thread, so the scan thread
never does: it puts ``ScanEvent``s on a queue, and :meth:`ScanSession.pump`
(called by a ``bpy.app.timers`` timer in the UI, or directly in background
mode, where timers do not run) moves them into the scene's settings. Abort
sets an event the scan runner checks before every capture; what was captured
stays on disk and the scan resumes from there.
"""

from __future__ import annotations

import queue
import threading
from dataclasses import dataclass, field
from pathlib import Path

import bpy

LOG_LINES = 12


def config_from_settings(s, base=None):
    """A ScanConfig from the panel's settings over the loaded preset (or the defaults); raises ConfigError.

    What the panels do not show (image size, calibration, metadata) comes from the preset.
    """
    from scant_core.config import ScanConfig, config_to_dict, load_config, validate_config

    if base is None and s.preset_path and Path(bpy.path.abspath(s.preset_path)).is_file():
        base = load_config(Path(bpy.path.abspath(s.preset_path)))
    raw = config_to_dict(base or ScanConfig())
    raw["project_name"] = Path(bpy.path.abspath(s.project_dir)).name if s.project_dir else raw["project_name"]
    cam = raw["camera"]
    cam["backend"] = s.backend
    cam["exposure_us"], cam["gain_db"] = s.exposure_us, s.gain_db
    cam["white_balance"] = {**cam.get("white_balance", {}), "red": s.wb_red, "blue": s.wb_blue}
    raw["scan"] = {**raw.get("scan", {}),
                   "x": {"min_deg": s.x_min, "max_deg": s.x_max, "step_deg": s.x_step},
                   "y": {"min_deg": s.y_min, "max_deg": s.y_max, "step_deg": s.y_step},
                   "z": {"min_mm": s.z_min, "max_mm": s.z_max, "step_mm": s.z_step}}
    raw["stacking"] = {**raw.get("stacking", {}), "enabled": s.stack, "drop_blurred_slices": s.drop_blurred}
    raw["masking"] = {**raw.get("masking", {}), "enabled": s.mask}
    return validate_config(raw, "the scan panel's settings")


def settings_from_config(s, cfg) -> None:
    s.backend = cfg.camera.backend.value
    s.exposure_us, s.gain_db = cfg.camera.exposure_us, cfg.camera.gain_db
    s.wb_red, s.wb_blue = cfg.camera.white_balance.red, cfg.camera.white_balance.blue
    sc = cfg.scan
    s.x_min, s.x_max, s.x_step = sc.x.min_deg, sc.x.max_deg, sc.x.step_deg
    s.y_min, s.y_max, s.y_step = sc.y.min_deg, sc.y.max_deg, sc.y.step_deg
    s.z_min, s.z_max, s.z_step = sc.z.min_mm, sc.z.max_mm, sc.z.step_mm
    s.stack, s.drop_blurred = cfg.stacking.enabled, cfg.stacking.drop_blurred_slices
    s.mask = cfg.masking.enabled


@dataclass
class Devices:
    """The scanner and camera the panels drive (simulated unless the backend names real hardware)."""

    config: object
    scanner: object
    camera: object
    rig: object | None = None

    @classmethod
    def open(cls, cfg, start: bool = True) -> "Devices":
        from scant_core.hardware.cameras import open_camera
        from scant_core.hardware.scanner import Scanner

        if cfg.camera.backend.value == "simulated":
            from scant_core.hardware.simulated import SimulatedScannerRig

            # The simulated machine the CLI's --simulate commands share: homed axes and Y's angle
            # carry over between Blender sessions and scans, as on real hardware.
            rig = SimulatedScannerRig.persistent(cfg.hardware)
            dev = cls(cfg, rig.scanner(), rig.camera(cfg), rig)
        else:
            dev = cls(cfg, Scanner.open(cfg.hardware), open_camera(cfg))
        if start:  # a scan runner starts (and homes) them itself
            dev.scanner.start()
            dev.camera.open()
        return dev

    def close(self) -> None:
        for part in (self.camera, self.scanner):
            try:
                part.close()
            except Exception:  # noqa: BLE001 - closing an unplugged device must not hide the real error
                pass


@dataclass
class ScanSession:
    root: Path
    thread: threading.Thread
    abort: threading.Event
    events: "queue.Queue" = field(default_factory=queue.Queue)
    result: object = None
    error: str | None = None
    log: list[str] = field(default_factory=list)

    @property
    def running(self) -> bool:
        return self.thread.is_alive()

    def pump(self, settings) -> bool:
        """Move queued events into the settings; returns True while the scan runs."""
        while True:
            try:
                e = self.events.get_nowait()
            except queue.Empty:
                break
            if e.total:
                settings.progress = 100.0 * e.done / e.total
            if e.kind in ("start", "view_done", "retry", "done", "aborted", "failed"):
                self.log.append(f"{e.kind}: {e.view or ''} {e.message or ''}".strip())
        alive = self.running
        if not alive:
            if self.error:
                self.log.append(f"failed: {self.error}")
                settings.status = self.error
            elif self.result is not None:
                r = self.result
                settings.status = (f"{r.state}: {r.captured_now} captured now, {r.already_done} already on disk, "
                                   f"{r.planned} planned")
                self.log.append(settings.status)
            settings.scanning = False
        settings.log = "\n".join(self.log[-LOG_LINES:])
        return alive


_DEVICES: Devices | None = None
_SESSION: ScanSession | None = None


def devices(settings) -> Devices:
    """The open devices, opened on first use with the panel's settings."""
    global _DEVICES
    if _DEVICES is None:
        _DEVICES = Devices.open(config_from_settings(settings))
    return _DEVICES


def close_devices() -> None:
    global _DEVICES
    if _DEVICES is not None:
        _DEVICES.close()
        _DEVICES = None


def current_session() -> ScanSession | None:
    return _SESSION


def devices_open() -> bool:
    return _DEVICES is not None


_TIMERS: list = []  # every timer the add-on registered (live view, scan progress, processing)
_RUNNERS: list = []  # background jobs with a cancel() (the Process panel's subprocesses)


def add_timer(fn, first_interval: float = 0.0) -> None:
    """``bpy.app.timers.register``, remembered so that :func:`shutdown` can take it off again."""
    _TIMERS[:] = [t for t in _TIMERS if bpy.app.timers.is_registered(t)]
    bpy.app.timers.register(fn, first_interval=first_interval)
    _TIMERS.append(fn)


def add_runner(runner) -> None:
    """Remember a background job (anything with ``running`` and ``cancel()``) for :func:`shutdown`."""
    _RUNNERS[:] = [r for r in _RUNNERS if getattr(r, "running", False)]
    _RUNNERS.append(runner)


def job_running() -> bool:
    """Whether a background job (a render, a pin search, processing) still runs."""
    return any(getattr(r, "running", False) for r in _RUNNERS)


def shutdown(timeout_s: float = 30.0) -> list[str]:
    """Stop everything the add-on started (``unregister()`` and quitting call it): the scan thread is told
    to abort after its current capture and waited for (what it captured stays, the scan resumes later),
    background jobs are cancelled, timers taken off, devices closed. Returns what it stopped."""
    global _SESSION
    stopped = []
    for fn in list(_TIMERS):
        if bpy.app.timers.is_registered(fn):
            bpy.app.timers.unregister(fn)
            stopped.append("timer")
    _TIMERS.clear()
    for r in list(_RUNNERS):
        if getattr(r, "running", False):
            r.cancel()
            stopped.append("job")
    _RUNNERS.clear()
    if _SESSION is not None and _SESSION.running:
        _SESSION.abort.set()
        _SESSION.thread.join(timeout_s)
        stopped.append("scan" if not _SESSION.running else "scan (still finishing its capture)")
    _SESSION = None
    if _DEVICES is not None:
        close_devices()
        stopped.append("devices")
    return stopped


def start_scan(settings) -> ScanSession:
    """Start a scan of the panel's plan into the project folder on a worker thread."""
    from scant_core.pipeline import view_stages
    from scant_core.scanning import ScanError, ScanRunner, ViewProcessor

    global _SESSION
    if _SESSION is not None and _SESSION.running:
        raise ScanError("a scan is already running; abort it first")
    if not settings.project_dir:
        raise ScanError("set the project folder first")
    cfg = config_from_settings(settings)
    root = Path(bpy.path.abspath(settings.project_dir))
    close_devices()  # the scan opens its own; the live view reopens afterwards
    dev = Devices.open(cfg, start=False)
    abort = threading.Event()
    events: queue.Queue = queue.Queue()

    def work():
        processor = ViewProcessor([view_stages(root, cfg)] if (cfg.stacking.enabled or cfg.masking.enabled) else [],
                                  max_pending=2)
        try:
            session.result = ScanRunner(cfg, root, dev.scanner, dev.camera, events=events.put, processor=processor,
                                        abort=abort).run()
        except Exception as exc:  # noqa: BLE001 - reported in the panel, never lost
            session.error = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        finally:
            processor.close()
            dev.close()

    session = ScanSession(root, threading.Thread(target=work, name="scant scan", daemon=True), abort, events)
    _SESSION = session
    settings.scanning, settings.progress, settings.status = True, 0.0, f"scanning into {root}"
    session.thread.start()
    return session
