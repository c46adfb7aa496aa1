"""DSLRs and mirrorless cameras through python-gphoto2 (libgphoto2 bundled in the wheel).

Cameras differ in what they offer: no live view, no ISO widget, shutter
speeds only from a list. Unsupported things raise :class:`CameraUnsupported`
(one line naming the camera and the setting), never a crash, and setters
pick the nearest choice the camera offers and return what it applied.
``camera.dslr`` in scan.yaml names widgets as gphoto2 does (``shutterspeed``,
``aperture``/``f-number``, ``iso``, ``whitebalance``, ``imageformat``, or any
other widget); the configuration's exposure, aperture and gain fill in for
the first three when they are not given there. A RAW+JPEG capture keeps
both files; a RAW-only one is decoded with rawpy.
"""

from __future__ import annotations

import difflib
import io
import math
import re

import cv2
import numpy as np

from ...config import parse_shutter_us as parse_shutter
from ...rawimage import RAW_SUFFIXES
from .base import AppliedSettings, CameraCapabilities, CameraError, CameraInfo, CameraUnsupported, Frame

GP_ERROR_NOT_SUPPORTED = -6
GP_ERROR_BAD_PARAMETERS = -2
# After capture() names the first file, a RAW+JPEG camera announces the second as an event.
EVENT_WAIT_MS = 300
# camera.dslr keys -> the widget names cameras use for them (Canon, Nikon/PTP), first found wins.
WIDGETS = {"shutterspeed": ("shutterspeed", "shutterspeed2"), "aperture": ("aperture", "f-number"),
           "f-number": ("f-number", "aperture"), "iso": ("iso", "isospeed"), "whitebalance": ("whitebalance",),
           "imageformat": ("imageformat", "imagequality"), "imagequality": ("imagequality", "imageformat"),
           "compression": ("compression", "imagequality", "imageformat")}  # scAnt's name (import-reference)
READ_BACK = ("shutterspeed", "aperture", "iso", "whitebalance", "imageformat")
_RAW_FORMAT = re.compile(r"raw|nef|arw|orf|rw2|raf|dng|cr2|cr3|\+|&", re.I)


def _gp():
    try:
        import gphoto2 as gp
    except ImportError:  # pragma: no cover - gphoto2 is a dependency
        raise CameraError("gphoto2 backend: python-gphoto2 is not installed (pip install gphoto2)") from None
    return gp


def choice_number(text) -> float | None:
    """The number in a choice string: 'f/5.6' -> 5.6, '1/50' -> 0.02, '0.0200s' -> 0.02, '400' -> 400."""
    us = parse_shutter(str(text).strip().lower().removeprefix("f/"))
    return us / 1e6 if us else None


def nearest_choice(value, choices: list[str]) -> str | None:
    """The offered choice nearest ``value``: the same text, else the nearest number in stops (shutter
    speeds, f-numbers, ISO), else the closest spelling; None when nothing is near."""
    want = str(value).strip()
    for c in choices:
        if c.strip().lower() == want.lower():
            return c
    n = choice_number(want)
    numbers = [(c, v) for c, v in ((c, choice_number(c)) for c in choices) if v]
    if n and numbers:
        return min(numbers, key=lambda cv: abs(math.log2(cv[1] / n)))[0]
    close = difflib.get_close_matches(want.lower(), [c.lower() for c in choices], n=1, cutoff=0.6)
    return next(c for c in choices if c.lower() == close[0]) if close else None


def _suffix(name: str) -> str:
    return "." + name.rsplit(".", 1)[-1].lower() if "." in name else ""


def frame_from_files(files: list[tuple[str, bytes]], camera: str, bit_depth: int = 8) -> Frame:
    """One exposure's files (name, bytes) as a Frame: the JPEG (or other decodable file) is the image
    and is kept, a RAW beside it is kept too; a RAW alone is decoded with rawpy."""
    raws = [(n, d) for n, d in files if _suffix(n) in RAW_SUFFIXES]
    raw_name, raw = raws[0] if raws else (None, None)
    raw_suffix = _suffix(raw_name) if raw_name else None
    for name, data in files:
        if _suffix(name) in RAW_SUFFIXES:
            continue  # cv2 would decode a RAW's embedded thumbnail as if it were the photo
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if image is not None:
            if image.ndim == 3:
                image = cv2.cvtColor(image, cv2.COLOR_BGRA2RGB if image.shape[2] == 4 else cv2.COLOR_BGR2RGB)
            return Frame(image, {}, encoded=data, encoded_suffix=_suffix(name) or ".jpg", encoded_raw=raw,
                         encoded_raw_suffix=raw_suffix)
    names = ", ".join(n for n, _ in files) or "nothing"
    if raw is None:
        raise CameraError(f"{camera}: captured {names}, which cannot be decoded; set camera.dslr.imageformat to "
                          "JPEG or RAW+JPEG")
    try:
        import rawpy
    except ImportError:
        raise CameraError(f"{camera}: captured {raw_name} is RAW only and rawpy is not installed; pip install rawpy, "
                          "or set camera.dslr.imageformat to RAW+JPEG") from None
    try:
        with rawpy.imread(io.BytesIO(raw)) as decoded:
            image = decoded.postprocess(use_camera_wb=True, output_bps=16 if bit_depth == 16 else 8)
    except Exception as exc:  # noqa: BLE001 - LibRaw's errors have many types
        raise CameraError(f"{camera}: captured {raw_name} cannot be decoded by rawpy ({exc}); set "
                          "camera.dslr.imageformat to RAW+JPEG") from None
    return Frame(image, {}, encoded_raw=raw, encoded_raw_suffix=raw_suffix)


class GPhoto2Camera:
    def __init__(self, cam_cfg=None, port: str | None = None):
        self.cam_cfg = cam_cfg
        self.port = port or (getattr(cam_cfg, "device", None) if cam_cfg is not None else None)
        self._camera = None
        self._summary = ""
        self._names: dict[str, str | None] = {}  # dslr key -> the widget this camera has for it
        self.applied: AppliedSettings | None = None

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
        self._names = {}
        if self.cam_cfg is not None:
            self.applied = self.apply_settings(self.cam_cfg).warn(self.name)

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

    def _resolve(self, key: str) -> str | None:
        """The widget this camera has for a camera.dslr key ('aperture' is 'f-number' on many)."""
        if key not in self._names:
            self._names[key] = next((w for w in WIDGETS.get(key, (key,)) if self._widget(w) is not None), None)
        return self._names[key]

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

    def _set(self, name: str, value) -> str:
        gp = _gp()
        w = self._widget(name)
        if w is None:
            raise CameraUnsupported(f"{self.name}: has no {name!r} setting")
        if w.get_readonly():
            raise CameraUnsupported(f"{self.name}: {name!r} is read-only here (the mode dial or a manual lens?)")
        w.set_value(value)
        try:
            self._cam().set_single_config(name, w)
        except gp.GPhoto2Error as exc:
            raise CameraUnsupported(f"{self.name}: the camera refused {name}={value!r} ({exc}); check the mode "
                                    "dial (M) and the lens") from None
        return str(self._widget(name).get_value())

    def set_widget(self, name: str, value) -> str:
        """Set a widget to the nearest value it offers; returns what the camera reads back."""
        gp = _gp()
        w = self._widget(name)
        if w is None:
            raise CameraUnsupported(f"{self.name}: has no {name!r} setting")
        kind = w.get_type()
        if kind in (gp.GP_WIDGET_RADIO, gp.GP_WIDGET_MENU):
            choices = self._choices(name)
            best = nearest_choice(value, choices)
            if best is None:
                raise CameraUnsupported(f"{self.name}: {name} {value!r} is not offered (offered: "
                                        f"{', '.join(choices[:12])}{' …' if len(choices) > 12 else ''})")
            return self._set(name, best)
        if kind == gp.GP_WIDGET_RANGE:
            lo, hi, _ = w.get_range()
            return self._set(name, float(min(max(float(choice_number(value) or 0.0), lo), hi)))
        if kind == gp.GP_WIDGET_TOGGLE:
            return self._set(name, int(str(value).strip().lower() in ("1", "on", "true", "yes")))
        return self._set(name, str(value))

    # ------------------------------------------------------------------ settings

    def apply_settings(self, c) -> AppliedSettings:
        """camera.dslr first (as the camera spells it), then exposure, aperture and gain where dslr leaves them."""
        out = AppliedSettings()
        dslr = dict(c.dslr)
        done = set()
        for key in ("imageformat", "imagequality", "compression", "shutterspeed", "aperture", "f-number", "iso",
                    "whitebalance", *dslr):
            if key not in dslr or key in done:
                continue
            done.add(key)
            widget = self._resolve(key)
            if widget is None:
                out.ignore(f"camera.dslr.{key}", f"this camera has no {key!r} setting")
                continue
            out.attempt(f"dslr.{widget}", f"camera.dslr.{key}", lambda w=widget, k=key: self.set_widget(w, dslr[k]))
        if "shutterspeed" not in dslr:
            out.attempt("exposure_us", "camera.exposure_us", lambda: self.set_exposure(c.exposure_us))
        if not {"aperture", "f-number"} & set(dslr):
            widget = self._resolve("aperture")
            if widget is None:
                out.ignore("camera.aperture_f", "this camera (or lens) has no aperture setting")
            else:
                out.attempt(f"dslr.{widget}", "camera.aperture_f",
                            lambda: self.set_widget(widget, f"f/{c.aperture_f:g}"))
        if "iso" not in dslr:
            out.attempt("gain_db", "camera.gain_db", lambda: self.set_gain(c.gain_db))
        if "whitebalance" not in dslr:
            out.attempt("white_balance", "camera.white_balance",
                        lambda: self.set_white_balance(c.white_balance.red, c.white_balance.blue))
        out.ignore("camera.gamma", "gphoto2 sets no gamma; the camera's JPEGs are sRGB")
        for flag, on in (("exposure_auto", c.exposure_auto), ("gain_auto", c.gain_auto)):
            if on:
                out.ignore(f"camera.{flag}", "the mode dial decides; set camera.dslr instead")
        if c.pixel_format:
            out.ignore("camera.pixel_format", "use camera.dslr.imageformat")
        # What the camera reports after all of it (a later setting can move an earlier one).
        out.values = {**{k: v for k, v in out.values.items() if not k.startswith("dslr.")}, **self.settings()}
        return out

    def settings(self) -> dict:
        """The widgets as the camera reads them back now, and exposure, aperture and gain derived from them."""
        keys = list(dict.fromkeys([*READ_BACK, *(self.cam_cfg.dslr if self.cam_cfg is not None else ())]))
        dslr = {}
        for key in keys:
            widget = self._resolve(key)
            if widget is not None and widget not in dslr:
                dslr[widget] = str(self._widget(widget).get_value())
        out: dict = {"dslr": dslr}
        speed = dslr.get(self._resolve("shutterspeed") or "")
        if speed and parse_shutter(speed):
            out["exposure_us"] = parse_shutter(speed)
        aperture = choice_number(dslr.get(self._resolve("aperture") or "", ""))
        if aperture:
            out["aperture_f"] = aperture
        iso = choice_number(dslr.get(self._resolve("iso") or "", ""))
        if iso:
            out["gain_db"] = round(20.0 * math.log10(iso / 100.0), 3)
        return out

    # ------------------------------------------------------------------ protocol

    def capture(self) -> Frame:
        """Called after the scan runner's settle wait, so the exposure starts with the gimbal still."""
        gp = _gp()
        cam = self._cam()
        fmt = self._resolve("imageformat")
        two_files = fmt is None or bool(_RAW_FORMAT.search(str(self._widget(fmt).get_value())))
        try:
            paths = [cam.capture(gp.GP_CAPTURE_IMAGE)]
            for _ in range(10 if two_files else 0):
                kind, data = cam.wait_for_event(EVENT_WAIT_MS)
                if kind == gp.GP_EVENT_TIMEOUT:
                    break
                if kind == gp.GP_EVENT_FILE_ADDED:
                    paths.append(data)
            files = []
            for p in paths:
                cfile = cam.file_get(p.folder, p.name, gp.GP_FILE_TYPE_NORMAL)  # alive while its data is copied
                files.append((p.name, bytes(cfile.get_data_and_size())))
        except gp.GPhoto2Error as exc:
            raise CameraError(f"{self.name}: capture failed ({exc}); check the battery, card and focus mode") from None
        frame = frame_from_files(files, self.name, getattr(self.cam_cfg, "bit_depth", 8))
        settings = self.settings()
        frame.metadata = {"camera_file": ", ".join(f"{p.folder}/{p.name}" for p in paths),
                          **{k: settings[k] for k in ("exposure_us", "gain_db") if k in settings},
                          "camera_settings": settings}
        return frame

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
        widget = self._resolve("iso")
        choices = []
        for c in self._choices(widget) if widget else []:
            try:
                choices.append((c, float(c)))
            except ValueError:
                continue  # "Auto"
        if not choices:
            raise CameraUnsupported(f"{self.name}: ISO cannot be set (no 'iso' setting)")
        want_iso = 100.0 * 10 ** (db / 20.0)
        best = min(choices, key=lambda cv: abs(np.log2(cv[1] / want_iso)))
        applied = float(self._set(widget, best[0]))
        return 20.0 * np.log10(applied / 100.0)

    def set_white_balance(self, red: float, blue: float) -> tuple[float, float]:
        raise CameraUnsupported(f"{self.name}: white-balance ratios cannot be set over gphoto2; set a preset with "
                                "camera.dslr.whitebalance (e.g. Daylight) and correct in processing")


def from_config(config, pose=None) -> GPhoto2Camera:
    """The registry's factory (camera.backend gphoto2)."""
    return GPhoto2Camera(config.camera)
