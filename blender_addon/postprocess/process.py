"""The whole chain inside Blender: the processing stages a project still lacks, run as ``scant`` commands in a
child process while Blender stays responsive, then the model imported.

The stages are the command line's own (``scant process``, ``scant poses``, ``scant reconstruct``), so the
panel does exactly what the CLI and the batch runner do. A child process, not a thread: it can be
stopped at once (Esc), its memory goes back when it ends, and pycolmap's import order (platform notes)
cannot disturb Blender's Python. Each stage skips what is done (``scant process`` redoes no finished view),
so a stopped run resumes where it was; nothing a stage wrote completely is lost.
"""

from __future__ import annotations

import subprocess
import sys
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

STAGES = ("process", "poses", "reconstruct")
# A child's line ``scant-progress DONE TOTAL`` says how far its stage is (a render's frames or samples);
# it moves the progress bar and is not logged.
PROGRESS = "scant-progress "


def missing_stages(project: Path, refine: str = "refine") -> list[list[str]]:
    """The ``scant`` commands the project still needs, in order: stacking and masking (any view without its
    mask), poses (no cameras.json), reconstruction (no model); each a command's arguments."""
    from scant_core.project import Manifest, ProjectPaths

    paths = ProjectPaths(Path(project))
    if not paths.config.exists():
        raise ValueError(f"{paths.root}: not a scan project (no scan.yaml)")
    if not paths.manifest.exists():
        raise ValueError(f"{paths.manifest}: missing; scan first (or open the project the scan wrote)")
    views = {r["view"] for r in Manifest(paths.manifest).read()}
    cmds = []
    if any(not paths.mask(v).exists() for v in views):
        cmds.append(["process", str(paths.root), "--no-report"])
    if cmds or not paths.cameras_json.exists():
        extra = {"refine": ["--refine"], "self-calibrate": ["--self-calibrate"],
                 "self-calibrate-distance": ["--self-calibrate", "--refine"], "none": []}[refine]
        cmds.append(["poses", str(paths.root), *extra])
    if cmds or not paths.model_file("obj").exists():
        cmds.append(["reconstruct", str(paths.root)])
    return cmds


@dataclass
class ProcessRunner:
    """Runs ``scant`` commands one after another in a child process; :meth:`poll` from a timer.

    ``program``: what each command's arguments follow (default ``python -m scant_core.cli``; a child
    Blender for a render); ``label`` names it in the log and the status line."""

    commands: list[list[str]]
    python: str = sys.executable
    program: list[str] | None = None
    label: str = "scant"
    stage_fraction: float = 0.0  # how far the stage under way is, from its scant-progress lines
    log: deque = field(default_factory=lambda: deque(maxlen=200))
    index: int = 0
    returncode: int | None = None
    cancelled: bool = False
    started: float = field(default_factory=time.monotonic)
    _proc: subprocess.Popen | None = None
    _out: object = None

    def start(self) -> "ProcessRunner":
        self._next()
        return self

    def _next(self) -> None:
        import tempfile

        program = self.program if self.program is not None else [self.python, "-m", "scant_core.cli"]
        cmd = [*program, *self.commands[self.index]]
        self.log.append(f"$ {self.label} " + " ".join(self.commands[self.index]))
        self.stage_fraction = 0.0
        # Output to a file, not a pipe: a chatty stage can never block on a full pipe while nobody reads.
        self._out = tempfile.TemporaryFile(mode="w+", encoding="utf-8", errors="replace")
        self._pos = 0
        self._proc = subprocess.Popen(cmd, stdout=self._out, stderr=subprocess.STDOUT, text=True)

    @property
    def running(self) -> bool:
        return self._proc is not None and self.returncode is None and not self.cancelled

    @property
    def stage(self) -> str:
        return self.commands[min(self.index, len(self.commands) - 1)][0] if self.commands else ""

    @property
    def fraction(self) -> float:
        """Stages done of all (the stage under way counts half, or as far as its progress lines say)."""
        if not self.commands:
            return 1.0
        under_way = (self.stage_fraction or 0.5) if self.running else 0.0
        return min(1.0, (self.index + under_way) / len(self.commands))

    def _drain(self) -> None:
        if self._out is None:
            return
        self._out.seek(self._pos)
        text = self._out.read()
        self._pos = self._out.tell()
        for line in text.replace("\r", "\n").splitlines():
            if line.startswith(PROGRESS):
                done, total = (float(x) for x in line[len(PROGRESS):].split()[:2])
                self.stage_fraction = min(1.0, done / total) if total > 0 else 0.0
            elif line.strip():
                self.log.append(line.rstrip())

    def poll(self) -> bool:
        """Reads the stage's output; starts the next stage when one ends. True while work remains."""
        if not self.running:
            return False
        self._drain()
        rc = self._proc.poll()
        if rc is None:
            return True
        self._drain()
        self._out.close()
        self._out = None
        if rc != 0:
            self.returncode = rc
            self.log.append(f"{self.label} {self.stage} failed (exit {rc})")
            return False
        self.index += 1
        if self.index == len(self.commands):
            self.returncode = 0
            return False
        self._next()
        return True

    def cancel(self, timeout_s: float = 10.0) -> None:
        """Stop the stage under way (terminate, then kill); what it finished stays on disk."""
        self.cancelled = True
        if self._proc is not None and self._proc.poll() is None:
            self._proc.terminate()
            try:
                self._proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
        self._drain()
        if self._out is not None:
            self._out.close()
            self._out = None
        self.log.append(f"stopped during {self.label} {self.stage}; run again to resume")

    def wait(self, interval_s: float = 0.1) -> None:
        """Poll until every command has ended (scripts and tests: no timer runs there)."""
        while self.poll():
            time.sleep(interval_s)

    def message(self) -> str:
        last = next((ln for ln in reversed(self.log) if not ln.startswith("$ ")), "")
        return f"{self.label} {self.stage} ({self.index + 1}/{len(self.commands)}): {last[:120]}"
