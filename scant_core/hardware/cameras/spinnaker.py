"""FLIR machine-vision cameras (Blackfly S and others) through rotpy, where installed.

rotpy is not a dependency: its wheels bundle one Spinnaker release for one
Python, and FLIR ships no PyPI wheel for PySpin. Without rotpy, opening the
camera says exactly what to install. Every GenICam node is read back after
it is set, since cameras clamp to their own ranges and increments.

Fresh frames: the camera runs on a software trigger, so it exposes only when
``capture()`` asks, after the scan runner's settle wait; the stream keeps the
newest buffer only (StreamBufferHandlingMode NewestOnly), and anything still
queued is dropped before the trigger. A camera without a software trigger
streams continuously, and a capture then drops the queue and the frame that
was being exposed during the call.
"""

from __future__ import annotations

import importlib.util

import numpy as np

from .base import AppliedSettings, CameraCapabilities, CameraError, CameraInfo, CameraUnsupported, Frame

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
        self.triggered = False  # software trigger set up (else continuous, newest only)
        self.acquiring = False
        self.applied: AppliedSettings | None = None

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
            self.start()
        except CameraError:
            self.close()
            raise
        except Exception as exc:  # noqa: BLE001 - Spinnaker raises its own types
            self.close()
            raise CameraError(f"{self.name}: cannot open ({exc})") from None

    def start(self) -> None:
        """On an initialised camera: trigger and buffer modes, the configured settings, then acquisition."""
        self._set_enum("AcquisitionMode", "Continuous")
        self.triggered = self._software_trigger()
        stream = getattr(self._cam, "tl_stream_nodes", None)
        node = getattr(stream, "StreamBufferHandlingMode", None)
        if node is not None and node.is_writable():
            node.set_node_value_from_str("NewestOnly")
        if self.cam_cfg is not None:
            self.applied = self.apply_settings(self.cam_cfg).warn(self.name)
        self._cam.begin_acquisition()
        self.acquiring = True

    def _software_trigger(self) -> bool:
        mode, source, fire = self._node("TriggerMode"), self._node("TriggerSource"), self._node("TriggerSoftware")
        if mode is None or source is None or fire is None or not mode.is_writable():
            return False
        mode.set_node_value_from_str("Off")  # the source can only change with the trigger off
        self._set_enum("TriggerSelector", "FrameStart")
        source.set_node_value_from_str("Software")
        mode.set_node_value_from_str("On")
        return self._enum("TriggerMode") == "On"

    def close(self) -> None:
        cam, self._cam = self._cam, None
        if cam is not None:
            for step in (cam.end_acquisition, cam.deinit_cam, cam.release):
                try:
                    step()
                except Exception:  # noqa: BLE001 - closing must not raise
                    pass
        self.acquiring = False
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
        node = getattr(self._cam.camera_nodes, name, None)
        return node if node is not None and node.is_readable() else None

    def _enum(self, name: str) -> str:
        node = self._node(name)
        return str(node.get_node_value_as_str()) if node is not None else ""

    def _set_enum(self, name: str, value: str) -> str:
        node = self._node(name)
        if node is None or not node.is_writable():
            raise CameraUnsupported(f"{self.name}: {name} cannot be set on this camera")
        try:
            node.set_node_value_from_str(value)
        except Exception as exc:  # noqa: BLE001 - an entry the camera does not have
            raise CameraUnsupported(f"{self.name}: {name} {value!r} is not offered ({exc})") from None
        return self._enum(name)

    def _set_float(self, name: str, value: float, enable: str | None = None) -> float:
        if enable:
            en = self._node(enable)
            if en is not None and en.is_writable():
                en.set_node_value(True)
        node = self._node(name)
        if node is None or not node.is_writable():
            raise CameraUnsupported(f"{self.name}: {name} cannot be set on this camera")
        node.set_node_value(float(min(max(value, node.get_min_value()), node.get_max_value())))
        return float(node.get_node_value())

    def _float(self, name: str) -> float | None:
        node = self._node(name)
        return float(node.get_node_value()) if node is not None else None

    def _str(self, name: str) -> str:
        try:
            node = self._node(name)
            return str(node.get_node_value()) if node is not None else ""
        except Exception:  # noqa: BLE001
            return ""

    # ------------------------------------------------------------------ settings

    def apply_settings(self, c) -> AppliedSettings:
        """Auto modes first (a manual value is refused while its auto is on), then the values, each read back."""
        out = AppliedSettings()
        restart = self.acquiring  # the pixel format only changes while the camera is not acquiring
        if restart:
            self._cam.end_acquisition()
            self.acquiring = False
        try:
            out.attempt("pixel_format", "camera.pixel_format",
                        lambda: self._set_enum("PixelFormat", c.pixel_format or "RGB8"))
            for node, on, key in (("ExposureAuto", c.exposure_auto, "exposure_auto"),
                                  ("GainAuto", c.gain_auto, "gain_auto"),
                                  ("BalanceWhiteAuto", c.white_balance.auto, "white_balance.auto")):
                out.attempt(key.replace(".", "_"), f"camera.{key}",
                            lambda n=node, o=on: self._set_enum(n, "Continuous" if o else "Off"))
            if not c.exposure_auto:
                out.attempt("exposure_us", "camera.exposure_us", lambda: self.set_exposure(c.exposure_us))
            if not c.gain_auto:
                out.attempt("gain_db", "camera.gain_db", lambda: self.set_gain(c.gain_db))
            if not c.white_balance.auto:
                out.attempt("white_balance", "camera.white_balance",
                            lambda: list(self.set_white_balance(c.white_balance.red, c.white_balance.blue)))
            out.attempt("gamma", "camera.gamma", lambda: self._set_float("Gamma", c.gamma, enable="GammaEnable"))
            for key in c.dslr:
                out.ignore(f"camera.dslr.{key}", "not a gphoto2 camera")
        finally:
            if restart:
                self._cam.begin_acquisition()
                self.acquiring = True
        out.values.update(self.settings())
        return out

    def settings(self) -> dict:
        out = {k: v for k, v in (("exposure_us", self._float("ExposureTime")), ("gain_db", self._float("Gain")),
                                 ("gamma", self._float("Gamma"))) if v is not None}
        sel, ratio = self._node("BalanceRatioSelector"), self._node("BalanceRatio")
        if sel is not None and ratio is not None and sel.is_writable():
            wb = []
            for channel in ("Red", "Blue"):
                sel.set_node_value_from_str(channel)
                wb.append(float(ratio.get_node_value()))
            out["white_balance"] = wb
        for key, node in (("pixel_format", "PixelFormat"), ("exposure_auto", "ExposureAuto"),
                          ("gain_auto", "GainAuto"), ("white_balance_auto", "BalanceWhiteAuto"),
                          ("trigger", "TriggerSource" if self.triggered else "")):
            if node and self._enum(node):
                out[key] = self._enum(node)
        return out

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

    def _drain(self) -> int:
        """Drop every image already queued (exposed before this call); returns how many."""
        n = 0
        while n < 64:
            try:
                image = self._cam.get_next_image(timeout=0.0)
            except Exception:  # noqa: BLE001 - an empty queue times out
                break
            if image is None:
                break
            image.release()
            n += 1
        return n

    def _next_image(self, timeout: float):
        try:
            image = self._cam.get_next_image(timeout=timeout)
        except Exception as exc:  # noqa: BLE001
            raise CameraError(f"{self.name}: no image within {timeout:g} s ({exc}); check the cable and trigger "
                              "mode") from None
        if image is None:
            raise CameraError(f"{self.name}: no image within {timeout:g} s; check the cable and trigger mode")
        return image

    def capture(self) -> Frame:
        if self._cam is None:
            raise CameraError(f"{self.name}: not open")
        timeout = 10.0 + (self._float("ExposureTime") or 0.0) / 1e6
        self._drain()
        if self.triggered:
            self._cam.camera_nodes.TriggerSoftware.execute_node()
        else:
            self._next_image(timeout).release()  # exposing while the call came: it may have begun before
        image = self._next_image(timeout)
        try:
            if image.get_status() != 0:  # incomplete frame
                raise CameraError(f"{self.name}: incomplete image ({image.get_status_description()})")
            h, w, ch = image.get_height(), image.get_width(), max(image.get_num_channels(), 1)
            dtype = np.uint16 if image.get_bits_per_pixel() > 8 * ch else np.uint8
            row = np.frombuffer(bytes(image.get_image_data()), np.uint8).reshape(h, image.get_stride())
            arr = row[:, : w * ch * np.dtype(dtype).itemsize].copy().view(dtype).reshape(h, w, ch)
        finally:
            image.release()
        settings = self.settings()
        meta = {**{k: settings[k] for k in ("exposure_us", "gain_db", "white_balance") if k in settings},
                "camera_settings": settings}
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
            raise CameraUnsupported(f"{self.name}: white balance cannot be set (a mono camera?)")
        applied = []
        for channel, value in (("Red", red), ("Blue", blue)):
            sel.set_node_value_from_str(channel)
            applied.append(self._set_float("BalanceRatio", value))
        return applied[0], applied[1]


def from_config(config, pose=None) -> SpinnakerCamera:
    """The registry's factory (camera.backend spinnaker)."""
    return SpinnakerCamera(config.camera)
