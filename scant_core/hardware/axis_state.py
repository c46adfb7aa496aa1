"""Axis state that survives program runs: where each Tic was, and whether it can still be trusted.

Every ``scant`` command de-energizes the motors on exit, and the Tic then marks its position
uncertain; but its position *counter* survives de-energize and errors, and only a reset or a
power cycle clears it (Pololu's user's guide). So after every move the scanner records, per axis,
the Tic's serial number, its counter, whether the axis was homed, and the Tic's uptime at that
moment. A new process trusts an axis when the same Tic reports an uptime that kept running since
the record and a counter where the record left it (or between there and the target of a move that
was cut off); otherwise it says which axis must be re-referenced and how.

A de-energized motor holds nothing: an axis turned by hand between commands cannot be seen.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

# How far a Tic's uptime may lag behind the wall clock since the record before we call it restarted
# (the Tic's oscillator and the host's clock drift apart; a restarted Tic lags by its whole age).
UPTIME_SLACK_MS = 2000
UPTIME_SLACK_FRACTION = 0.01
UPTIME_WRAP_S = 49 * 86400  # the u32 millisecond counter wraps after 49.7 days


def default_state_dir() -> Path:
    """``$SCANT_STATE_DIR``, else ``$XDG_STATE_HOME/scant``, else ``~/.local/state/scant``."""
    if os.environ.get("SCANT_STATE_DIR"):
        return Path(os.environ["SCANT_STATE_DIR"])
    base = os.environ.get("XDG_STATE_HOME") or Path.home() / ".local" / "state"
    return Path(base) / "scant"


@dataclass
class AxisRecord:
    serial: str
    product: str
    steps: int  # the Tic's position counter
    homed: bool
    uptime_ms: int
    wall_time: float
    moving_to: int | None = None  # a move in progress: the counter may be anywhere up to here


@dataclass(frozen=True)
class Trust:
    """Whether an axis's counter still means what the last program run left it meaning."""

    trusted: bool
    homed: bool
    reason: str = ""


def judge(record: AxisRecord | None, serial: str, steps: int, uptime_ms: int, now: float | None = None) -> Trust:
    """Compare a Tic's state now with its record."""
    if record is None:
        return Trust(False, False, "no record of it")
    if record.serial != serial:
        return Trust(False, False, f"the record is of Tic #{record.serial}")
    now = time.time() if now is None else now
    elapsed_ms = max(now - record.wall_time, 0.0) * 1000.0
    if elapsed_ms > UPTIME_WRAP_S * 1000:
        return Trust(False, False, "the record is older than the Tic's uptime counter can tell (49 days)")
    expected = record.uptime_ms + elapsed_ms
    if uptime_ms < expected - UPTIME_SLACK_MS - UPTIME_SLACK_FRACTION * elapsed_ms:
        return Trust(False, False, f"it was reset or power-cycled since the last command (up {uptime_ms / 1000:.0f} s, "
                                   f"{expected / 1000:.0f} s expected)")
    lo, hi = sorted((record.steps, record.steps if record.moving_to is None else record.moving_to))
    if not lo <= steps <= hi:
        return Trust(False, False, f"its position counter reads {steps}, {record.steps} was recorded (it was reset, "
                                   "or another program moved it)")
    return Trust(True, record.homed)


class AxisStateStore:
    """One JSON file per scanner (named by the three Tics' serial numbers), written atomically."""

    def __init__(self, path: Path | None):
        self.path = Path(path) if path is not None else None
        self._cache: dict[str, AxisRecord] | None = None

    @classmethod
    def for_serials(cls, serials: dict[str, str], folder: Path | None = None) -> "AxisStateStore":
        folder = default_state_dir() if folder is None else Path(folder)
        name = "-".join(serials[a] for a in sorted(serials))
        return cls(folder / f"scanner-{name}.json")

    @classmethod
    def in_memory(cls) -> "AxisStateStore":
        return cls(None)

    def load(self) -> dict[str, AxisRecord]:
        if self._cache is None:
            self._cache = {}
            if self.path is not None and self.path.is_file():
                try:
                    doc = json.loads(self.path.read_text())
                    self._cache = {a: AxisRecord(**r) for a, r in doc.get("axes", {}).items()}
                except (ValueError, TypeError):
                    self._cache = {}  # a damaged record trusts nothing, which is safe
        return dict(self._cache)

    def save(self, records: dict[str, AxisRecord]) -> None:
        self._cache = dict(records)
        if self.path is None:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(f".{self.path.name}.partial")
        tmp.write_text(json.dumps({"axes": {a: asdict(r) for a, r in records.items()}}, indent=1))
        os.replace(tmp, self.path)
