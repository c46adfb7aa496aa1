"""The camera protocol every backend implements (``registry`` picks the backend; this imports none).

Setters return the value the camera actually applied (cameras round,
clamp or ignore); callers record that value, never the one they asked for.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np


class CameraError(RuntimeError):
    """A camera problem worded as one line naming the camera and what to do."""


class CameraUnsupported(CameraError):
    """The camera cannot do this (no live preview, no such setting)."""


@dataclass(frozen=True)
class CameraInfo:
    backend: str
    make: str
    model: str
    serial: str
    sensor_width_mm: float | None
    sensor_height_mm: float | None
    width_px: int | None
    height_px: int | None


@dataclass(frozen=True)
class CameraCapabilities:
    preview: bool
    exposure: bool
    gain: bool
    white_balance: bool
    exposure_range_us: tuple[float, float] | None = None
    gain_range_db: tuple[float, float] | None = None


@dataclass
class Frame:
    image: np.ndarray  # RGB, uint8 or uint16
    metadata: dict = field(default_factory=dict)
    timestamp: float = field(default_factory=time.time)
    # Some cameras hand over an encoded file (a DSLR's JPEG); kept byte for byte.
    encoded: bytes | None = None
    encoded_suffix: str | None = None


class Camera(Protocol):
    def open(self) -> None: ...

    def close(self) -> None: ...

    def info(self) -> CameraInfo: ...

    def capabilities(self) -> CameraCapabilities: ...

    def preview(self) -> Frame: ...

    def capture(self) -> Frame: ...

    def set_exposure(self, microseconds: float) -> float: ...

    def set_gain(self, db: float) -> float: ...

    def set_white_balance(self, red: float, blue: float) -> tuple[float, float]: ...
