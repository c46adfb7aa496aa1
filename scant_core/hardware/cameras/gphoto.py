"""DSLRs and mirrorless cameras through python-gphoto2 (libgphoto2 bundled in the wheel).

Cameras differ in what they offer: no live view, no ISO widget, shutter
speeds only from a list. Unsupported things raise :class:`CameraUnsupported`
(one line naming the camera and the setting), never a crash, and setters
pick the nearest choice the camera offers and return what it applied.
"""

from __future__ import annotations

import re

import cv2
import numpy as np

from ...config import parse_shutter_us as parse_shutter
from .base import CameraCapabilities, CameraError, CameraInfo, CameraUnsupported, Frame

GP_ERROR_NOT_SUPPORTED = -6
GP_ERROR_BAD_PARAMETERS = -2


def _gp():
    try:
        import gphoto2 as gp
    except ImportError:  # pragma: no cover - gphoto2 is a dependency
        raise CameraError("gphoto2 backend: python-gphoto2 is not installed (pip install gphoto2)") from None
    return gp


class GPhoto2Camera:
    def __init__(self, cam_cfg=None, port: str | None = None):
        self.cam_cfg = cam_cfg
        self.port = port or (getattr(cam_cfg, "device", None) if cam_cfg is not None else None)
        self._camera = None
        self._summary = ""

    @property
    def name(self) -> str:
        return f"gphoto2 camera{(' on ' + self.port) if self.port else ''}"

    def open(self) -> None:
        gp = _gp()
        cam = gp.Camera()
        if self.port:
            ports = gp.PortInfoList()
            ports.load()
            cam.set_port_info(ports[ports.lookup_path(self.port)])
        try:
            cam.init()
        except gp.GPhoto2Error as exc:
            raise CameraError(f"{self.name}: cannot open ({exc}); is it on, in PTP mode, and not mounted by the "
                              "desktop? (gio mount -s gphoto2)") from None
        self._camera = cam
        self._summary = cam.get_summary().text

    def close(self) -> None:
        if self._camera is not None:
            try:
                self._camera.exit()
            finally:
                self._camera = None

    def _cam(self):
        if self._camera is None:
            raise CameraError(f"{self.name}: not open")
        return self._camera

    def _summary_field(self, key: str) -> str:
        m = re.search(rf"^\s*{key}:\s*(.+)$", self._summary, re.M)
        return m[1].strip() if m else ""

    def info(self) -> CameraInfo:
        c = self.cam_cfg
        return CameraInfo("gphoto2", self._summary_field("Manufacturer") or (c.make if c else ""),
                          self._summary_field("Model") or (c.model if c else ""),
                          self._summary_field("Serial Number") or (c.serial if c else ""),
                          c.sensor_width_mm if c else None, c.sensor_height_mm if c else None,
                          c.width_px if c else None, c.height_px if c else None)

    def _widget(self, name: str):
        gp = _gp()
        try:
            return self._cam().get_single_config(name)
        except gp.GPhoto2Error as exc:
            if exc.code in (GP_ERROR_BAD_PARAMETERS, GP_ERROR_NOT_SUPPORTED):
                return None
            raise CameraError(f"{self.name}: reading setting {name!r} failed ({exc})") from None

    def capabilities(self) -> CameraCapabilities:
        choices = self._choices("shutterspeed")
        speeds = [v for v in (parse_shutter(c) for c in choices) if v]
        return CameraCapabilities(
            preview=self._preview_supported(), exposure=bool(speeds),
            gain=self._widget("iso") is not None, white_balance=self._widget("whitebalance") is not None,
            exposure_range_us=(min(speeds), max(speeds)) if speeds else None,
        )

    def _preview_supported(self) -> bool:
        try:
            self.preview()
            return True
        except CameraUnsupported:
            return False

    def _choices(self, name: str) -> list[str]:
        w = self._widget(name)
        if w is None:
            return []
        try:
            return [w.get_choice(i) for i in range(w.count_choices())]
        except Exception:  # noqa: BLE001 - not a choice widget
            return []

    def _set(self, name: str, value: str) -> str:
        gp = _gp()
        w = self._widget(name)
        if w is None:
            raise CameraUnsupported(f"{self.name}: has no {name!r} setting")
        w.set_value(value)
        try:
            self._cam().set_single_config(name, w)
        except gp.GPhoto2Error as exc:
            raise CameraError(f"{self.name}: setting {name}={value!r} failed ({exc})") from None
        return self._widget(name).get_value()

    # ------------------------------------------------------------------ protocol

    def capture(self) -> Frame:
        gp = _gp()
        cam = self._cam()
        try:
            path = cam.capture(gp.GP_CAPTURE_IMAGE)
            cfile = cam.file_get(path.folder, path.name, gp.GP_FILE_TYPE_NORMAL)
            data = bytes(cfile.get_data_and_size())
        except gp.GPhoto2Error as exc:
            raise CameraError(f"{self.name}: capture failed ({exc}); check the battery, card and focus mode") from None
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise CameraError(f"{self.name}: captured {path.name} cannot be decoded (RAW only? set JPEG or RAW+JPEG)")
        if image.ndim == 3:
            image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
        suffix = "." + path.name.rsplit(".", 1)[-1].lower() if "." in path.name else ".jpg"
        meta = {"camera_file": f"{path.folder}/{path.name}"}
        speed = self._widget("shutterspeed")
        if speed is not None and parse_shutter(speed.get_value()):
            meta["exposure_us"] = parse_shutter(speed.get_value())
        return Frame(image, meta, encoded=data, encoded_suffix=suffix)

    def preview(self) -> Frame:
        gp = _gp()
        try:
            cfile = self._cam().capture_preview()
        except gp.GPhoto2Error as exc:
            if exc.code == GP_ERROR_NOT_SUPPORTED:
                raise CameraUnsupported(f"{self.name}: this camera has no live preview; use capture for framing") \
                    from None
            raise CameraError(f"{self.name}: preview failed ({exc})") from None
        data = bytes(cfile.get_data_and_size())
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        return Frame(cv2.cvtColor(image, cv2.COLOR_BGR2RGB), {})

    def set_exposure(self, microseconds: float) -> float:
        choices = [(c, parse_shutter(c)) for c in self._choices("shutterspeed")]
        choices = [(c, v) for c, v in choices if v]
        if not choices:
            raise CameraUnsupported(f"{self.name}: shutter speed cannot be set (no 'shutterspeed' choices)")
        # Nearest in stops, not in microseconds.
        best = min(choices, key=lambda cv: abs(np.log2(cv[1] / max(microseconds, 1e-3))))
        return parse_shutter(self._set("shutterspeed", best[0]))

    def set_gain(self, db: float) -> float:
        choices = []
        for c in self._choices("iso"):
            try:
                choices.append((c, float(c)))
            except ValueError:
                continue  # "Auto"
        if not choices:
            raise CameraUnsupported(f"{self.name}: ISO cannot be set (no 'iso' setting)")
        want_iso = 100.0 * 10 ** (db / 20.0)
        best = min(choices, key=lambda cv: abs(np.log2(cv[1] / want_iso)))
        applied = float(self._set("iso", best[0]))
        return 20.0 * np.log10(applied / 100.0)

    def set_white_balance(self, red: float, blue: float) -> tuple[float, float]:
        raise CameraUnsupported(f"{self.name}: white-balance ratios cannot be set over gphoto2; choose a preset "
                                "(camera.dslr.whitebalance) and correct in processing")


def from_config(config, pose=None) -> GPhoto2Camera:
    """The registry's factory (camera.backend gphoto2)."""
    return GPhoto2Camera(config.camera)
