"""A simulated camera: renders the synthetic specimen from where the simulated gimbal really is.

With ``buffered_frames=N`` it acquires continuously, as a machine-vision camera in
continuous mode does: every :meth:`SimulatedCamera.tick` (one frame time on the virtual
clock, see :meth:`SimulatedCamera.acquiring`) exposes a frame at the gimbal's true pose
into N buffers, oldest first, dropping new frames when they are full. A naive read
(:meth:`SimulatedCamera.read_buffered`) then returns a frame exposed during the move;
:meth:`SimulatedCamera.capture` flushes the buffers first, as the real backends flush or
trigger, so its frame is exposed after the call.
"""

from __future__ import annotations

from collections import deque
from typing import Callable

import cv2
import numpy as np

from ...config import ScanConfig
from .base import AppliedSettings, CameraCapabilities, CameraError, CameraInfo, Frame

EXPOSURE_RANGE_US = (10.0, 10_000_000.0)
GAIN_RANGE_DB = (0.0, 24.0)


class SimulatedCamera:
    """``pose()`` returns the (x deg, y deg, z mm) the mechanics are at."""

    def __init__(self, config: ScanConfig, pose: Callable[[], tuple[float, float, float]], seed: int | None = None,
                 fail_captures: int = 0, buffered_frames: int = 0):
        from ...synthetic import SyntheticCamera

        self.config = config.model_copy(deep=True)
        self.pose = pose
        self._synthetic = SyntheticCamera(self.config)
        self._seed = self.config.simulation.seed if seed is None else seed
        self.is_open = False
        self.fail_captures = fail_captures  # fault injection: the next N captures fail
        self.captures = 0
        self.buffered_frames = buffered_frames  # 0: every frame is exposed when asked for
        self._buffer: deque = deque()  # (pose, settings) of frames exposed but not yet read
        self.applied: AppliedSettings | None = None

    def open(self) -> None:
        self.is_open = True
        self.applied = self.apply_settings(self.config.camera).warn("simulated camera")

    def close(self) -> None:
        self.is_open = False
        self._buffer.clear()

    # ------------------------------------------------------------------ continuous acquisition

    def tick(self) -> None:
        """One frame time passed: in continuous mode the sensor exposes a frame where the gimbal is now."""
        if self.is_open and self.buffered_frames and len(self._buffer) < self.buffered_frames:
            self._buffer.append((self.pose(), self.settings()))

    def acquiring(self, clock: Callable[[], float], sleep: Callable[[float], None], fps: float = 30.0):
        """A ``sleep`` for the simulated scanner under which this camera acquires at ``fps`` on ``clock``."""
        due = [clock()]

        def sleep_and_acquire(seconds: float) -> None:
            sleep(seconds)
            while clock() >= due[0]:
                self.tick()
                due[0] += 1.0 / fps

        return sleep_and_acquire

    def read_buffered(self) -> Frame:
        """What a backend that just reads the next buffer gets: the oldest frame, however stale."""
        if not self._buffer:
            return self.capture()
        pose, settings = self._buffer.popleft()
        return self._render(pose, settings)

    def info(self) -> CameraInfo:
        c = self.config.camera
        return CameraInfo("simulated", c.make, c.model, c.serial, c.sensor_width_mm, c.sensor_height_mm,
                          c.width_px, c.height_px)

    def capabilities(self) -> CameraCapabilities:
        return CameraCapabilities(True, True, True, True, EXPOSURE_RANGE_US, GAIN_RANGE_DB)

    def settings(self) -> dict:
        c = self.config.camera
        return {"exposure_us": c.exposure_us, "gain_db": c.gain_db, "white_balance": [c.white_balance.red,
                c.white_balance.blue], "gamma": c.gamma, "pixel_format": f"RGB{c.bit_depth}"}

    def _render(self, pose, settings: dict) -> Frame:
        x, y, z = pose
        cam = self.config.camera
        now = (cam.exposure_us, cam.gain_db, cam.white_balance.red, cam.white_balance.blue, cam.gamma)
        # A buffered frame was exposed with the settings of its time.
        cam.exposure_us, cam.gain_db, cam.gamma = settings["exposure_us"], settings["gain_db"], settings["gamma"]
        cam.white_balance.red, cam.white_balance.blue = settings["white_balance"]
        try:
            img = self._synthetic.capture(x, y, z, self._noise_rng(x, y, z)).image
        finally:
            cam.exposure_us, cam.gain_db, cam.white_balance.red, cam.white_balance.blue, cam.gamma = now
        self.captures += 1
        meta = {k: settings[k] for k in ("exposure_us", "gain_db", "white_balance", "gamma")}
        meta.update(camera_settings=settings, camera_pose={"x_deg": x, "y_deg": y, "z_mm": z})
        return Frame(img, meta)

    def _noise_rng(self, x: float, y: float, z: float) -> np.random.Generator:
        """Sensor noise drawn from the seed and the true pose (to 0.1 mdeg, 0.1 um): a capture from
        the same place is the same image, whichever process, order or resume took it."""
        key = [int(round(x * 1e4)), int(round((y % 360.0) * 1e4)) % 3_600_000, int(round(z * 1e4))]
        return np.random.default_rng([self._seed & 0xFFFFFFFF] + [k & 0xFFFFFFFF for k in key])

    def capture(self) -> Frame:
        if not self.is_open:
            raise CameraError("simulated camera: not open")
        if self.fail_captures > 0:
            self.fail_captures -= 1
            raise CameraError("simulated camera: capture failed (injected fault)")
        self._buffer.clear()  # flush: frames exposed before this call are stale (taken during the move)
        return self._render(self.pose(), self.settings())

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

    def set_gamma(self, gamma: float) -> float:
        self.config.camera.gamma = round(min(max(gamma, 0.25), 4.0), 2)
        return self.config.camera.gamma

    def apply_settings(self, c) -> AppliedSettings:
        out = AppliedSettings()
        out.attempt("exposure_us", "camera.exposure_us", lambda: self.set_exposure(c.exposure_us))
        out.attempt("gain_db", "camera.gain_db", lambda: self.set_gain(c.gain_db))
        out.attempt("white_balance", "camera.white_balance",
                    lambda: list(self.set_white_balance(c.white_balance.red, c.white_balance.blue)))
        out.attempt("gamma", "camera.gamma", lambda: self.set_gamma(c.gamma))
        for flag, on in (("exposure_auto", c.exposure_auto), ("gain_auto", c.gain_auto),
                         ("white_balance.auto", c.white_balance.auto)):
            if on:
                out.ignore(f"camera.{flag}", "the simulated camera has no auto mode; use the live view's auto "
                           "exposure")
        if c.pixel_format:
            out.ignore("camera.pixel_format", "the simulated camera's format follows camera.bit_depth")
        for key in c.dslr:
            out.ignore(f"camera.dslr.{key}", "not a gphoto2 camera")
        out.values["pixel_format"] = self.settings()["pixel_format"]
        return out


def from_config(config: ScanConfig, pose=None) -> SimulatedCamera:
    """The registry's factory (camera.backend simulated): needs the simulated gimbal's position."""
    if pose is None:
        raise CameraError("simulated camera: needs the simulated scanner's position (run with --simulate)")
    return SimulatedCamera(config, pose)
