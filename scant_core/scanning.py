"""Scan planning and the scan runner: every view a focus stack, nothing lost, resumable.

The manifest (``manifest.jsonl``) is the journal: a capture is listed only
after its image is on disk under its real name (written to a temporary name,
then renamed). Resuming re-reads the manifest and captures exactly what is
missing, in plan order; a capture that was renamed but not yet listed is
simply taken again (the rename replaces it atomically), so nothing is ever
duplicated or half-written.

``scan_state.json`` says how the last run ended (running, complete, aborted,
failed, with the message) and pins the plan, so a resume with a changed
configuration is refused instead of mixing two plans in one folder.
"""

from __future__ import annotations

import hashlib
import json
import os
import queue
import shutil
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable

from .config import ScanConfig, config_to_dict, load_config, save_config
from .project import Manifest, ProjectError, ProjectPaths, slice_name, view_name, write_image, write_json


class ScanError(RuntimeError):
    """A scan that stopped; the message names the cause and how to resume."""


# --------------------------------------------------------------------------- plan


@dataclass(frozen=True)
class PlannedCapture:
    index: int
    view_index: int
    slice_index: int
    view: str
    slice: str
    x_deg: float
    y_deg: float  # the nominal angle (names, poses)
    y_target_deg: float  # where the yaw axis goes: always forward, never unwinding
    z_mm: float

    @property
    def file(self) -> str:
        return f"raw/{self.view}/{self.slice}.tif"


def plan_scan(config: ScanConfig) -> list[PlannedCapture]:
    """X outer, Y middle, Z inner; Y keeps turning forward across X levels."""
    out: list[PlannedCapture] = []
    y_pos = None
    zs = config.slices()
    for vi, (x, y) in enumerate(config.views()):
        if y_pos is None:
            y_target = y
        else:
            y_target = y_pos + ((y - y_pos) % 360.0)
        y_pos = y_target
        for si, z in enumerate(zs):
            out.append(PlannedCapture(len(out), vi, si, view_name(x, y), slice_name(z), x, y, round(y_target, 6), z))
    return out


def plan_digest(config: ScanConfig) -> str:
    """What must not change between a scan and its resume: the plan and the camera format."""
    doc = config_to_dict(config)
    # The settle time changes no capture's place or size: a resume may use another one.
    scan = {k: v for k, v in doc["scan"].items() if k != "settle_s"}
    key = {"scan": scan, "camera": {k: doc["camera"][k] for k in ("width_px", "height_px", "bit_depth")}}
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]


def _size(n: float) -> str:
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= scale:
            return f"{n / scale:.1f} {unit}"
    return f"{int(n)} B"


def bytes_per_capture(config: ScanConfig) -> int:
    c = config.camera
    return c.width_px * c.height_px * 3 * (1 if c.bit_depth == 8 else 2) + 4096


# --------------------------------------------------------------------------- events


@dataclass
class ScanEvent:
    kind: str  # start, capture, retry, view_done, done, aborted, failed
    done: int
    total: int
    elapsed_s: float
    remaining_s: float | None = None
    view: str | None = None
    slice: str | None = None
    message: str | None = None


EventSink = Callable[[ScanEvent], None]


# --------------------------------------------------------------------------- processing while scanning


class ViewProcessor:
    """Runs stages on each completed view in a bounded background pool.

    ``submit`` blocks when ``max_pending`` views are waiting, so a slow stage
    slows the scan instead of piling up work; ``wait`` returns when every
    submitted view is processed (and raises the first stage error).
    """

    def __init__(self, stages: Iterable[Callable[[str, list[Path]], None]], workers: int = 1, max_pending: int = 2):
        self.stages = list(stages)
        self._q: queue.Queue = queue.Queue(maxsize=max_pending)
        self._errors: list[BaseException] = []
        self.processed: list[str] = []
        self._lock = threading.Lock()
        self._threads = [threading.Thread(target=self._work, daemon=True) for _ in range(workers)]
        for t in self._threads:
            t.start()

    def _work(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                self._q.task_done()
                return
            view, files = item
            try:
                for stage in self.stages:
                    stage(view, files)
                with self._lock:
                    self.processed.append(view)
            except BaseException as exc:  # noqa: BLE001 - reported by wait()
                self._errors.append(exc)
            finally:
                self._q.task_done()

    def submit(self, view: str, files: list[Path]) -> None:
        self._q.put((view, files))

    def wait(self) -> None:
        self._q.join()
        if self._errors:
            raise self._errors[0]

    def close(self) -> None:
        for _ in self._threads:
            self._q.put(None)
        for t in self._threads:
            t.join(timeout=10)


# --------------------------------------------------------------------------- runner


@dataclass
class ScanResult:
    root: Path
    planned: int
    captured_now: int
    already_done: int
    seconds: float
    state: str
    processed_views: list[str] = field(default_factory=list)


class ScanRunner:
    """Runs a scan plan on a scanner and a camera into a project folder."""

    def __init__(self, config: ScanConfig, root: Path, scanner, camera, events: EventSink | None = None,
                 processor: ViewProcessor | None = None, retries: int = 2, settle_s: float | None = None,
                 abort: threading.Event | None = None):
        self.config = config
        self.paths = ProjectPaths(Path(root))
        self.scanner = scanner
        self.camera = camera
        self.events = events or (lambda e: None)
        self.processor = processor
        self.retries = retries
        # The vibration wait after each move (scan.settle_s unless given): the capture is exposed after it.
        self.settle_s = config.scan.settle_s if settle_s is None else settle_s
        self.abort = abort or threading.Event()
        self.plan = plan_scan(config)

    # ------------------------------------------------------------------ state

    def _state(self, state: str, message: str | None = None) -> None:
        write_json(self.paths.scan_state, {
            "state": state, "message": message, "plan": plan_digest(self.config), "planned": len(self.plan),
            "time": time.time(),
        })

    def _prepare_folder(self) -> set[tuple[str, str]]:
        root = self.paths.root
        root.mkdir(parents=True, exist_ok=True)
        state_file = self.paths.scan_state
        if state_file.exists():
            old = json.loads(state_file.read_text())
            if old.get("plan") != plan_digest(self.config):
                raise ScanError(f"{root}: holds a scan with a different plan (scan ranges or image size changed); "
                                "resume it with its own scan.yaml or scan into a new folder")
        if not self.paths.config.exists():
            save_config(self.config, self.paths.config)
        for stale in self.paths.raw.glob("*/.*.partial*"):
            stale.unlink()  # an interrupted write; the capture is retaken
        manifest = Manifest(self.paths.manifest)
        records = manifest.read()
        kept, seen = [], set()
        for rec in records:
            key = (rec["view"], rec["slice"])
            if key not in seen and (self.paths.root / rec["file"]).is_file():
                kept.append(rec)
                seen.add(key)
        if len(kept) != len(records):
            manifest.rewrite(kept)  # a listed file that is gone is retaken, and listed once
        self._last_record = kept[-1] if kept else None
        return seen

    def _check_yaw(self, already: int) -> None:
        """Y has no switch: a scan goes on only where the Tic still vouches for the recorded angle
        (resuming with Y re-zeroed would offset every later capture by where it had stopped)."""
        y = self.scanner.axes["y"]
        if y.homed and not (already and getattr(self.scanner, "y_zeroed_here", False)):
            return
        why = y.lost or "no record of its angle from the earlier run"
        if already and self._last_record is not None:
            last = self._last_record
            raise ScanError(f"{y.label}: {why}, so the yaw of the {already} captures on disk cannot be continued; "
                            f"turn Y by hand to the last capture's angle ({last['y_actual_deg']:g} deg, view "
                            f"{last['view']}) and run 'scant home --y-is {last['y_actual_deg']:g}', or scan into a "
                            "new folder")
        raise ScanError(f"{y.label}: its angle is lost ({why}); turn the specimen to its zero and run "
                        "'scant home --y-zero-here'")

    def _preflight(self, remaining: int) -> None:
        need = remaining * bytes_per_capture(self.config)
        free = shutil.disk_usage(self.paths.root).free
        if need > free:
            raise ScanError(f"{self.paths.root}: the scan needs {_size(need)} for {remaining} captures but only "
                            f"{_size(free)} is free; free space or scan to another disk")

    # ------------------------------------------------------------------ capture

    def _capture(self, cap: PlannedCapture, t0: float, done: int, total: int):
        last: Exception | None = None
        for attempt in range(1 + self.retries):
            try:
                return self.camera.capture()
            except Exception as exc:  # noqa: BLE001 - every camera backend has its own errors
                last = exc
                self.events(ScanEvent("retry", done, total, time.monotonic() - t0, view=cap.view, slice=cap.slice,
                                      message=f"attempt {attempt + 1}: {exc}"))
        raise ScanError(f"capture {cap.view}/{cap.slice} failed after {1 + self.retries} attempts: {last}")

    def run(self) -> ScanResult:
        t0 = time.monotonic()
        done_set = self._prepare_folder()
        todo = [c for c in self.plan if (c.view, c.slice) not in done_set]
        already = len(self.plan) - len(todo)
        total = len(self.plan)
        self._preflight(len(todo))
        self._state("running")
        manifest = Manifest(self.paths.manifest)
        captured = 0
        self.events(ScanEvent("start", already, total, 0.0, message=f"{len(todo)} captures to take"))
        views_left = {}
        for c in todo:
            views_left[c.view] = views_left.get(c.view, 0) + 1
        try:
            if todo:
                self.scanner.start()
                self.scanner.home()
                self._check_yaw(already)
                self.camera.open()
            for cap in todo:
                if self.abort.is_set():
                    self._state("aborted", f"aborted after {already + captured} of {total} captures")
                    self.events(ScanEvent("aborted", already + captured, total, time.monotonic() - t0))
                    return self._result(t0, captured, already, "aborted")
                pos = self.scanner.move(x=cap.x_deg, y=cap.y_target_deg, z=cap.z_mm)
                if self.settle_s:
                    self.scanner.wait(self.settle_s)
                frame = self._capture(cap, t0, already + captured, total)
                path = self.paths.root / cap.file
                write_image(path, frame.image)
                original = self._keep_original(path, frame)
                rec = {
                    "view": cap.view, "slice": cap.slice, "view_index": cap.view_index, "slice_index": cap.slice_index,
                    "x_deg": cap.x_deg, "y_deg": cap.y_deg, "z_mm": cap.z_mm,
                    "x_actual_deg": round(pos.x, 6), "y_actual_deg": round(pos.y, 6), "z_actual_mm": round(pos.z, 6),
                    "x_steps": self.config.hardware.x.to_microsteps(pos.x),
                    "y_steps": self.config.hardware.y.to_microsteps(pos.y),
                    "z_steps": self.config.hardware.z.to_microsteps(pos.z),
                    "file": cap.file, "camera": self.camera.info().backend, "time": frame.timestamp,
                    **{k: v for k, v in frame.metadata.items() if k in ("exposure_us", "gain_db", "white_balance")},
                    # What the camera reported for this capture (read back, never the requested values).
                    **({"camera_settings": frame.metadata["camera_settings"]}
                       if "camera_settings" in frame.metadata else {}),
                    # The simulated camera knows where the mechanics really were: ground truth for tests.
                    **({"simulated_true_pose": frame.metadata["camera_pose"]} if "camera_pose" in frame.metadata
                       else {}),
                    **original,
                }
                manifest.append(rec)
                captured += 1
                n = already + captured
                elapsed = time.monotonic() - t0
                self.events(ScanEvent("capture", n, total, elapsed, elapsed / captured * (total - n), cap.view,
                                      cap.slice))
                views_left[cap.view] -= 1
                if views_left[cap.view] == 0:
                    self._view_done(cap.view, n, total, t0)
            if self.processor is not None:
                self.processor.wait()  # the last view is processed before success is reported
        except KeyboardInterrupt:
            self._state("aborted", f"interrupted after {already + captured} of {total} captures")
            raise
        except (ScanError, ProjectError, OSError, RuntimeError) as exc:
            msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            self._state("failed", msg)
            self.events(ScanEvent("failed", already + captured, total, time.monotonic() - t0, message=msg))
            raise ScanError(f"{msg}; {already + captured} of {total} captures are safe on disk: fix the cause and "
                            f"run 'scant scan --resume {self.paths.root}'") from exc
        finally:
            try:
                self.camera.close()
            finally:
                self.scanner.deenergize()
        self._state("complete")
        self.events(ScanEvent("done", total, total, time.monotonic() - t0))
        return self._result(t0, captured, already, "complete")

    def _keep_original(self, tif: Path, frame) -> dict:
        """A camera's own files (a DSLR's JPEG, its RAW, or both) are kept byte for byte next to the TIFF;
        the manifest lists them as ``original`` (the JPEG the TIFF was made from) and ``original_raw``."""
        out = {}
        for key, data, suffix in (("original", frame.encoded, frame.encoded_suffix),
                                  ("original_raw", getattr(frame, "encoded_raw", None),
                                   getattr(frame, "encoded_raw_suffix", None))):
            if not data:
                continue
            suffix = (suffix or ".bin").lower()
            dest = tif.with_suffix(".tiff" if suffix == ".tif" else suffix)  # never over the TIFF itself
            tmp = dest.with_name(f".{dest.stem}.partial{dest.suffix}")
            tmp.write_bytes(data)
            os.replace(tmp, dest)
            out[key] = str(dest.relative_to(self.paths.root))
        return out

    def _view_done(self, view: str, n: int, total: int, t0: float) -> None:
        self.events(ScanEvent("view_done", n, total, time.monotonic() - t0, view=view))
        if self.processor is not None:
            files = sorted((self.paths.raw / view).glob("*.tif"))
            self.processor.submit(view, files)

    def _result(self, t0: float, captured: int, already: int, state: str) -> ScanResult:
        return ScanResult(self.paths.root, len(self.plan), captured, already, time.monotonic() - t0, state,
                          list(self.processor.processed) if self.processor else [])


def verify_project(root: Path, config: ScanConfig | None = None) -> dict:
    """Check a scan folder against its plan: missing, duplicated and undecodable captures."""
    from .project import read_image

    paths = ProjectPaths(Path(root))
    config = config or load_config(paths.config)
    plan = plan_scan(config)
    records = Manifest(paths.manifest).read()
    keys = Counter((r["view"], r["slice"]) for r in records)
    planned = {(c.view, c.slice) for c in plan}
    dup = sorted(k for k, n in keys.items() if n > 1)
    missing = sorted(planned - set(keys))
    bad = []
    for r in records:
        try:
            read_image(paths.root / r["file"])
        except ProjectError as exc:
            bad.append(str(exc))
    extra_files = sorted(str(p.relative_to(paths.root)) for p in paths.raw.glob("*/*.tif")
                         if (p.parent.name, p.stem) not in planned)
    return {"planned": len(plan), "listed": len(records), "missing": missing, "duplicated": dup, "unreadable": bad,
            "unplanned_files": extra_files}


__all__ = ["PlannedCapture", "ScanError", "ScanEvent", "ScanResult", "ScanRunner", "ViewProcessor", "plan_scan",
           "verify_project"]
