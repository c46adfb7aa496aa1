"""The camera protocol every backend implements (``registry`` picks the backend; this imports none).

Setters return the value the camera actually applied (cameras round,
clamp or ignore); callers record that value, never the one they asked for.
``open()`` applies the configuration's camera settings (:meth:`Camera.apply_settings`)
when the camera was made from one, and logs ONE warning naming what it had to ignore;
every capture carries ``metadata["camera_settings"]``, what the camera reported then.
"""

from __future__ import annotations

import logging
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
    # A RAW file of the same exposure (RAW+JPEG, or RAW only), also kept byte for byte.
    encoded_raw: bytes | None = None
    encoded_raw_suffix: str | None = None


log = logging.getLogger("scant.camera")


@dataclass
class AppliedSettings:
    """What the camera reported after each setting was applied (``values``, keyed as the manifest's
    ``camera_settings``), and the configuration keys it could not apply, each with why (``ignored``)."""

    values: dict = field(default_factory=dict)
    ignored: list[str] = field(default_factory=list)

    def attempt(self, key: str, setting: str, call) -> None:
        """``values[key] = call()``; a :class:`CameraUnsupported` puts ``setting`` on the ignored list."""
        try:
            self.values[key] = call()
        except CameraUnsupported as exc:
            reason = str(exc).partition(": ")[2] or str(exc)
            self.ignore(setting, reason)

    def ignore(self, setting: str, reason: str) -> None:
        self.ignored.append(f"{setting} ({reason})")

    def warning(self, camera: str) -> str | None:
        if not self.ignored:
            return None
        return f"{camera}: ignored {len(self.ignored)} setting(s): " + "; ".join(self.ignored)

    def warn(self, camera: str) -> "AppliedSettings":
        """Log the one warning line (printed as it is by the CLI's default logging)."""
        if self.ignored:
            log.warning(self.warning(camera))
        return self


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

    def apply_settings(self, camera_config) -> AppliedSettings:
        """Apply every setting of a :class:`~scant_core.config.CameraConfig` the camera has; read each back."""
        ...

    def settings(self) -> dict:
        """What the camera reports now (the manifest's ``camera_settings``)."""
        ...
