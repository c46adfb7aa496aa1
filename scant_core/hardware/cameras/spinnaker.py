"""FLIR machine-vision cameras (Blackfly S and others) through rotpy, where installed.

rotpy is not a dependency: its wheels bundle one Spinnaker release for one
Python, and FLIR ships no PyPI wheel for PySpin. Without rotpy, opening the
camera says exactly what to install. Every GenICam node is read back after
it is set, since cameras clamp to their own ranges and increments.
"""

from __future__ import annotations

import importlib.util

import numpy as np

from .base import CameraCapabilities, CameraError, CameraInfo, Frame

INSTALL_HINT = "install rotpy (pip install rotpy; it bundles the Spinnaker runtime), then retry"


def available_sdk() -> str | None:
    for name in ("rotpy", "PySpin"):
        if importlib.util.find_spec(name) is not None:
            return name
    return None


class SpinnakerCamera:
    def __init__(self, cam_cfg=None):
        self.cam_cfg = cam_cfg
        self.sdk = available_sdk()
        self._system = self._list = self._cam = None

    @property
    def name(self) -> str:
        serial = getattr(self.cam_cfg, "serial", "") if self.cam_cfg is not None else ""
        return f"FLIR camera{(' #' + serial) if serial else ''}"

    # ------------------------------------------------------------------ lifecycle

    def open(self) -> None:
        if self.sdk is None:
            raise CameraError(f"{self.name} (camera.backend spinnaker): no Spinnaker SDK found; {INSTALL_HINT}")
        if self.sdk != "rotpy":
            raise CameraError(f"{self.name}: PySpin is installed, but scant drives FLIR cameras through rotpy; "
                              f"{INSTALL_HINT}")
        from rotpy.camera import CameraList
        from rotpy.system import SpinSystem

        try:
            self._system = SpinSystem()
            self._list = CameraList.create_from_system(self._system, update_cams=True, update_interfaces=True)
            if self._list.get_size() == 0:
                raise CameraError(f"{self.name}: no FLIR camera found; check the USB 3 cable and that SpinView "
                                  "lists the camera")
            serial = getattr(self.cam_cfg, "serial", None)
            if serial and not serial.startswith("SIM"):
                self._cam = self._list.create_camera_by_serial(serial)
            else:
                self._cam = self._list.create_camera_by_index(0)
            self._cam.init_cam()
            n = self._cam.camera_nodes
            for node, value in (("AcquisitionMode", "Continuous"), ("ExposureAuto", "Off"), ("GainAuto", "Off"),
                                ("BalanceWhiteAuto", "Off"), ("PixelFormat", "RGB8")):
                self._set_enum(node, value)
            if self.cam_cfg is not None:
                self.set_exposure(self.cam_cfg.exposure_us)
                self.set_gain(self.cam_cfg.gain_db)
                self._set_float("Gamma", self.cam_cfg.gamma, enable="GammaEnable")
                self.set_white_balance(self.cam_cfg.white_balance.red, self.cam_cfg.white_balance.blue)
            self._cam.begin_acquisition()
        except CameraError:
            self.close()
            raise
        except Exception as exc:  # noqa: BLE001 - Spinnaker raises its own types
            self.close()
            raise CameraError(f"{self.name}: cannot open ({exc})") from None

    def close(self) -> None:
        cam, self._cam = self._cam, None
        if cam is not None:
            for step in (cam.end_acquisition, cam.deinit_cam, cam.release):
                try:
                    step()
                except Exception:  # noqa: BLE001 - closing must not raise
                    pass
        self._list = None
        if self._system is not None:
            try:
                self._system.release()
            except Exception:  # noqa: BLE001
                pass
            self._system = None

    # ------------------------------------------------------------------ nodes

    def _node(self, name: str):
        if self._cam is None:
            raise CameraError(f"{self.name}: not open")
        return getattr(self._cam.camera_nodes, name, None)

    def _set_enum(self, name: str, value: str) -> None:
        node = self._node(name)
        if node is not None and node.is_writable():
            node.set_node_value_from_str(value)

    def _set_float(self, name: str, value: float, enable: str | None = None) -> float:
        if enable:
            en = self._node(enable)
            if en is not None and en.is_writable():
                en.set_node_value(True)
        node = self._node(name)
        if node is None or not node.is_writable():
            raise CameraError(f"{self.name}: {name} cannot be set on this camera")
        node.set_node_value(float(min(max(value, node.get_min_value()), node.get_max_value())))
        return float(node.get_node_value())

    def _str(self, name: str) -> str:
        node = self._node(name)
        try:
            return str(node.get_node_value()) if node is not None and node.is_readable() else ""
        except Exception:  # noqa: BLE001
            return ""

    # ------------------------------------------------------------------ protocol

    def info(self) -> CameraInfo:
        c = self.cam_cfg
        return CameraInfo("spinnaker", self._str("DeviceVendorName") or "FLIR", self._str("DeviceModelName"),
                          self._str("DeviceSerialNumber"), c.sensor_width_mm if c else None,
                          c.sensor_height_mm if c else None, c.width_px if c else None, c.height_px if c else None)

    def capabilities(self) -> CameraCapabilities:
        exp = self._node("ExposureTime")
        gain = self._node("Gain")
        return CameraCapabilities(True, exp is not None, gain is not None, self._node("BalanceRatio") is not None,
                                  (exp.get_min_value(), exp.get_max_value()) if exp is not None else None,
                                  (gain.get_min_value(), gain.get_max_value()) if gain is not None else None)

    def capture(self) -> Frame:
        if self._cam is None:
            raise CameraError(f"{self.name}: not open")
        try:
            image = self._cam.get_next_image(timeout=10.0)
        except Exception as exc:  # noqa: BLE001
            raise CameraError(f"{self.name}: no image within 10 s ({exc}); check the cable and trigger mode") from None
        try:
            if image.get_status() != 0:  # incomplete frame
                raise CameraError(f"{self.name}: incomplete image ({image.get_status_description()})")
            h, w, ch = image.get_height(), image.get_width(), max(image.get_num_channels(), 1)
            stride = image.get_stride()
            buf = np.frombuffer(bytes(image.get_image_data()), np.uint8)
            arr = buf.reshape(h, stride)[:, : w * ch].reshape(h, w, ch).copy()
        finally:
            image.release()
        meta = {"exposure_us": float(self._node("ExposureTime").get_node_value())}
        gain = self._node("Gain")
        if gain is not None:
            meta["gain_db"] = float(gain.get_node_value())
        return Frame(arr[:, :, 0] if ch == 1 else arr, meta)

    def preview(self) -> Frame:
        return self.capture()

    def set_exposure(self, microseconds: float) -> float:
        return self._set_float("ExposureTime", microseconds)

    def set_gain(self, db: float) -> float:
        return self._set_float("Gain", db)

    def set_white_balance(self, red: float, blue: float) -> tuple[float, float]:
        sel = self._node("BalanceRatioSelector")
        if sel is None or self._node("BalanceRatio") is None:
            raise CameraError(f"{self.name}: white balance cannot be set (a mono camera?)")
        applied = []
        for channel, value in (("Red", red), ("Blue", blue)):
            sel.set_node_value_from_str(channel)
            applied.append(self._set_float("BalanceRatio", value))
        return applied[0], applied[1]


def from_config(config, pose=None) -> SpinnakerCamera:
    """The registry's factory (camera.backend spinnaker)."""
    return SpinnakerCamera(config.camera)
