"""UVC (USB video class) cameras through OpenCV; also replays image files (``cv2.CAP_IMAGES``).

Drivers silently ignore properties they do not support, so every setting
is read back; a setting that does not stick raises :class:`CameraUnsupported`
(and ``apply_settings`` lists it in the one warning). V4L2 exposure is in
units of 100 us, gamma in hundredths; gain is in the driver's own units.
A UVC camera streams continuously into the driver's buffers, so a capture
first drains them (they hold frames exposed during the move), then takes
the next frame; a preview just reads.
"""

from __future__ import annotations

import cv2

from .base import AppliedSettings, CameraCapabilities, CameraError, CameraInfo, CameraUnsupported, Frame

V4L2_BUFFERS = 4  # what OpenCV's V4L2 backend queues when the driver does not take CAP_PROP_BUFFERSIZE


class OpenCVCamera:
    def __init__(self, cam_cfg=None, device: str | int | None = None, flush_frames: int | None = None):
        self.cam_cfg = cam_cfg
        dev = device if device is not None else (getattr(cam_cfg, "device", None) if cam_cfg is not None else None)
        self.device = 0 if dev is None else dev
        self._cap = None
        # Frames to discard before a capture; None: the driver's queue plus the one being exposed
        # (none for an image replay, whose every file is a new frame).
        self.flush_frames = flush_frames
        self.applied: AppliedSettings | None = None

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
        live = self._api() != cv2.CAP_IMAGES
        if c is not None and live:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, c.width_px)
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, c.height_px)
        self._cap = cap
        if self.flush_frames is None:
            # One buffer if the driver takes it, else OpenCV's default queue; +1 for the frame in exposure.
            small = live and cap.set(cv2.CAP_PROP_BUFFERSIZE, 1) and cap.get(cv2.CAP_PROP_BUFFERSIZE) == 1
            self.flush_frames = (2 if small else V4L2_BUFFERS + 1) if live else 0
        if c is not None:
            self.applied = self.apply_settings(c).warn(self.name)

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

    def _frame(self, bgr) -> Frame:
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB) if bgr.ndim == 3 else bgr
        settings = self.settings()
        return Frame(rgb, {**{k: settings[k] for k in ("exposure_us", "gain_db") if k in settings},
                           "camera_settings": settings})

    def capture(self) -> Frame:
        """A frame exposed after this call: the driver's queued frames are grabbed and dropped first."""
        cap = self._c()
        for _ in range(self.flush_frames or 0):
            if not cap.grab():
                break
        ok, bgr = cap.read()
        if not ok or bgr is None:
            raise CameraError(f"{self.name}: no frame (unplugged, or the replay ran out of images)")
        return self._frame(bgr)

    def preview(self) -> Frame:
        ok, bgr = self._c().read()  # live view: the latest queued frame is good enough
        if not ok or bgr is None:
            raise CameraError(f"{self.name}: no frame (unplugged, or the replay ran out of images)")
        return self._frame(bgr)

    def _set_and_read(self, prop: int, value: float, what: str) -> float:
        cap = self._c()
        taken = cap.set(prop, value)
        got = cap.get(prop)
        if not taken or (got <= 0 and value > 0):
            raise CameraUnsupported(f"{self.name}: {what} cannot be set on this camera (driver ignored it)")
        return got

    def set_exposure(self, microseconds: float) -> float:
        self._c().set(cv2.CAP_PROP_AUTO_EXPOSURE, 1)  # V4L2: 1 = manual
        return self._set_and_read(cv2.CAP_PROP_EXPOSURE, round(microseconds / 100.0), "exposure") * 100.0

    def set_gain(self, db: float) -> float:
        return self._set_and_read(cv2.CAP_PROP_GAIN, db, "gain")

    def set_gamma(self, gamma: float) -> float:
        return self._set_and_read(cv2.CAP_PROP_GAMMA, round(gamma * 100.0), "gamma") / 100.0

    def set_white_balance(self, red: float, blue: float) -> tuple[float, float]:
        raise CameraUnsupported(f"{self.name}: white-balance ratios are not exposed by UVC through OpenCV")

    def apply_settings(self, c) -> AppliedSettings:
        out = AppliedSettings()
        if c.pixel_format:
            code = cv2.VideoWriter_fourcc(*f"{c.pixel_format:<4}"[:4])
            out.attempt("pixel_format", "camera.pixel_format",
                        lambda: _fourcc(self._set_and_read(cv2.CAP_PROP_FOURCC, code, "pixel format")))
        if c.exposure_auto:
            out.attempt("exposure_auto", "camera.exposure_auto",  # V4L2: 3 = aperture priority (auto)
                        lambda: self._set_and_read(cv2.CAP_PROP_AUTO_EXPOSURE, 3, "auto exposure") == 3)
        else:
            out.attempt("exposure_us", "camera.exposure_us", lambda: self.set_exposure(c.exposure_us))
        if c.gain_auto:
            out.ignore("camera.gain_auto", "OpenCV has no auto-gain control")
        out.attempt("gain_db", "camera.gain_db", lambda: self.set_gain(c.gain_db))
        if c.white_balance.auto:
            out.attempt("white_balance_auto", "camera.white_balance.auto",
                        lambda: self._set_and_read(cv2.CAP_PROP_AUTO_WB, 1, "auto white balance") == 1)
        else:
            out.attempt("white_balance", "camera.white_balance",
                        lambda: self.set_white_balance(c.white_balance.red, c.white_balance.blue))
        out.attempt("gamma", "camera.gamma", lambda: self.set_gamma(c.gamma))
        for key in c.dslr:
            out.ignore(f"camera.dslr.{key}", "not a gphoto2 camera")
        out.values.update(self.settings())
        return out

    def settings(self) -> dict:
        """What the driver reports now; a property it does not have (reads 0) is left out."""
        cap = self._c()
        out = {}
        for key, prop, scale in (("exposure_us", cv2.CAP_PROP_EXPOSURE, 100.0), ("gain_db", cv2.CAP_PROP_GAIN, 1.0),
                                 ("gamma", cv2.CAP_PROP_GAMMA, 0.01)):
            v = cap.get(prop)
            if v > 0 or (key == "gain_db" and self._api() != cv2.CAP_IMAGES):
                out[key] = v * scale
        fourcc = int(cap.get(cv2.CAP_PROP_FOURCC))
        if fourcc > 0:
            out["pixel_format"] = _fourcc(fourcc)
        return out


def _fourcc(code: float) -> str:
    n = int(code)
    return "".join(chr((n >> 8 * i) & 0xFF) for i in range(4)).strip()


def from_config(config, pose=None) -> OpenCVCamera:
    """The registry's factory (camera.backend opencv)."""
    return OpenCVCamera(config.camera)
