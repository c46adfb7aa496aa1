"""UVC (USB video class) cameras through OpenCV; also replays image files (``cv2.CAP_IMAGES``).

Drivers silently ignore properties they do not support, so every setting
is read back; a setting that does not stick raises :class:`CameraUnsupported`.
V4L2 exposure is in units of 100 us.
"""

from __future__ import annotations

import cv2

from .base import CameraCapabilities, CameraError, CameraInfo, CameraUnsupported, Frame


class OpenCVCamera:
    def __init__(self, cam_cfg=None, device: str | int | None = None):
        self.cam_cfg = cam_cfg
        dev = device if device is not None else (getattr(cam_cfg, "device", None) if cam_cfg is not None else None)
        self.device = 0 if dev is None else dev
        self._cap = None

    @property
    def name(self) -> str:
        return f"UVC camera {self.device}"

    def _api(self) -> int:
        d = str(self.device)
        if "%" in d:
            return cv2.CAP_IMAGES
        return cv2.CAP_V4L2 if d.isdigit() or d.startswith("/dev/video") else cv2.CAP_ANY

    def open(self) -> None:
        d = int(self.device) if str(self.device).isdigit() else str(self.device)
        cap = cv2.VideoCapture(d, self._api())
        if not cap.isOpened():
            raise CameraError(f"{self.name}: cannot open (unplugged, in use by another program, or no permission: "
                              "add the user to the 'video' group)")
        c = self.cam_cfg
        if c is not None and self._api() != cv2.CAP_IMAGES:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, c.width_px)
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, c.height_px)
        self._cap = cap

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def _c(self):
        if self._cap is None:
            raise CameraError(f"{self.name}: not open")
        return self._cap

    def info(self) -> CameraInfo:
        cap = self._c()
        c = self.cam_cfg
        return CameraInfo("opencv", c.make if c else "", c.model if c else "", c.serial if c else "",
                          c.sensor_width_mm if c else None, c.sensor_height_mm if c else None,
                          int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)) or None, int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)) or None)

    def capabilities(self) -> CameraCapabilities:
        live = self._api() != cv2.CAP_IMAGES
        return CameraCapabilities(preview=True, exposure=live, gain=live, white_balance=live)

    def capture(self) -> Frame:
        ok, bgr = self._c().read()
        if not ok or bgr is None:
            raise CameraError(f"{self.name}: no frame (unplugged, or the replay ran out of images)")
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB) if bgr.ndim == 3 else bgr
        meta = {}
        exp = self._c().get(cv2.CAP_PROP_EXPOSURE)
        if exp > 0:
            meta["exposure_us"] = exp * 100.0
        return Frame(rgb, meta)

    def preview(self) -> Frame:
        return self.capture()

    def _set_and_read(self, prop: int, value: float, what: str) -> float:
        cap = self._c()
        cap.set(prop, value)
        got = cap.get(prop)
        if got <= 0 and value > 0:
            raise CameraUnsupported(f"{self.name}: {what} cannot be set on this camera (driver ignored it)")
        return got

    def set_exposure(self, microseconds: float) -> float:
        self._c().set(cv2.CAP_PROP_AUTO_EXPOSURE, 1)  # V4L2: 1 = manual
        return self._set_and_read(cv2.CAP_PROP_EXPOSURE, round(microseconds / 100.0), "exposure") * 100.0

    def set_gain(self, db: float) -> float:
        return self._set_and_read(cv2.CAP_PROP_GAIN, db, "gain")

    def set_white_balance(self, red: float, blue: float) -> tuple[float, float]:
        raise CameraUnsupported(f"{self.name}: white-balance ratios are not exposed by UVC through OpenCV")


def from_config(config, pose=None) -> OpenCVCamera:
    """The registry's factory (camera.backend opencv)."""
    return OpenCVCamera(config.camera)
