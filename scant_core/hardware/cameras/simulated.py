"""A simulated camera: renders the synthetic specimen from where the simulated gimbal really is."""

from __future__ import annotations

from typing import Callable

import cv2
import numpy as np

from ...config import ScanConfig
from .base import CameraCapabilities, CameraError, CameraInfo, Frame

EXPOSURE_RANGE_US = (10.0, 10_000_000.0)
GAIN_RANGE_DB = (0.0, 24.0)


class SimulatedCamera:
    """``pose()`` returns the (x deg, y deg, z mm) the mechanics are at."""

    def __init__(self, config: ScanConfig, pose: Callable[[], tuple[float, float, float]], seed: int | None = None,
                 fail_captures: int = 0):
        from ...synthetic import SyntheticCamera

        self.config = config.model_copy(deep=True)
        self.pose = pose
        self._synthetic = SyntheticCamera(self.config)
        self._rng = np.random.default_rng(self.config.simulation.seed if seed is None else seed)
        self.is_open = False
        self.fail_captures = fail_captures  # fault injection: the next N captures fail
        self.captures = 0

    def open(self) -> None:
        self.is_open = True

    def close(self) -> None:
        self.is_open = False

    def info(self) -> CameraInfo:
        c = self.config.camera
        return CameraInfo("simulated", c.make, c.model, c.serial, c.sensor_width_mm, c.sensor_height_mm,
                          c.width_px, c.height_px)

    def capabilities(self) -> CameraCapabilities:
        return CameraCapabilities(True, True, True, True, EXPOSURE_RANGE_US, GAIN_RANGE_DB)

    def _metadata(self) -> dict:
        c = self.config.camera
        x, y, z = self.pose()
        return {"exposure_us": c.exposure_us, "gain_db": c.gain_db, "white_balance": [c.white_balance.red,
                c.white_balance.blue], "gamma": c.gamma, "camera_pose": {"x_deg": x, "y_deg": y, "z_mm": z}}

    def capture(self) -> Frame:
        if not self.is_open:
            raise CameraError("simulated camera: not open")
        if self.fail_captures > 0:
            self.fail_captures -= 1
            raise CameraError("simulated camera: capture failed (injected fault)")
        x, y, z = self.pose()
        img = self._synthetic.capture(x, y, z, self._rng).image
        self.captures += 1
        return Frame(img, self._metadata())

    def preview(self) -> Frame:
        """Live view: the same render at half size (what a camera's preview stream gives)."""
        frame = self.capture()
        h, w = frame.image.shape[:2]
        frame.image = cv2.resize(frame.image, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
        return frame

    def set_exposure(self, microseconds: float) -> float:
        lo, hi = EXPOSURE_RANGE_US
        self.config.camera.exposure_us = float(round(min(max(microseconds, lo), hi)))  # 1 us resolution
        return self.config.camera.exposure_us

    def set_gain(self, db: float) -> float:
        lo, hi = GAIN_RANGE_DB
        self.config.camera.gain_db = round(min(max(db, lo), hi), 1)  # 0.1 dB steps
        return self.config.camera.gain_db

    def set_white_balance(self, red: float, blue: float) -> tuple[float, float]:
        wb = self.config.camera.white_balance
        wb.red, wb.blue = round(min(max(red, 0.25), 4.0), 2), round(min(max(blue, 0.25), 4.0), 2)
        return wb.red, wb.blue


def from_config(config: ScanConfig, pose=None) -> SimulatedCamera:
    """The registry's factory (camera.backend simulated): needs the simulated gimbal's position."""
    if pose is None:
        raise CameraError("simulated camera: needs the simulated scanner's position (run with --simulate)")
    return SimulatedCamera(config, pose)
