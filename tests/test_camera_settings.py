"""Camera settings reach every backend and are read back; captures are exposed after the move has settled.

Real components throughout: the simulated camera on the simulated scanner, the gphoto2 virtual
camera (in a subprocess: libgphoto2 reads VCAMERADIR when it loads), OpenCV replaying files, a
DNG that LibRaw decodes. No FLIR camera is here: the Spinnaker logic runs against a small model
of the GenICam node semantics it relies on (auto modes lock their values, ranges clamp, a
selector picks the channel, images arrive only after a software trigger).
"""

import io
import json
import logging
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from scant_core.config import ConfigError, ScanConfig, validate_config
from scant_core.hardware.cameras import CameraError, open_camera
from scant_core.hardware.cameras.gphoto import frame_from_files, nearest_choice
from scant_core.hardware.cameras.opencv import OpenCVCamera
from scant_core.hardware.cameras.simulated import SimulatedCamera
from scant_core.hardware.simulated import SimulatedScannerRig
from scant_core.project import Manifest, read_image
from scant_core.scanning import ScanRunner
from scant_core.synthetic import SyntheticCamera

ROOT = Path(__file__).resolve().parents[1]


def small_config(**camera) -> ScanConfig:
    cfg = ScanConfig(project_name="beetle")
    cfg.camera.width_px, cfg.camera.height_px, cfg.camera.sensor_height_mm = 320, 240, 9.825
    cfg.scan.x = {"min_deg": -20.0, "max_deg": 20.0, "step_deg": 40.0}
    cfg.scan.y = {"min_deg": 0.0, "max_deg": 360.0, "step_deg": 180.0}
    cfg.scan.z = {"min_mm": -58.0, "max_mm": -42.0, "step_mm": 16.0}
    for k, v in camera.items():
        setattr(cfg.camera, k, v)
    return ScanConfig.model_validate(cfg.model_dump())


def ignored_warnings(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.name == "scant.camera" and r.levelno == logging.WARNING]


# --------------------------------------------------------------------------- simulated camera


def test_the_simulated_camera_applies_and_reports_what_it_took(caplog):
    cfg = small_config(exposure_us=12345.6, gain_db=3.04, gamma=0.456, exposure_auto=True,
                       dslr={"iso": "400"})
    cfg.camera.white_balance.red, cfg.camera.white_balance.blue = 1.234, 0.1
    cam = SimulatedCamera(cfg, pose=lambda: (0.0, 0.0, -50.0))
    with caplog.at_level(logging.WARNING, logger="scant.camera"):
        cam.open()
    applied = cam.applied.values
    # What the camera took (1 us, 0.1 dB, 0.01 steps, clamped), never what was asked for.
    assert applied["exposure_us"] == 12346.0 and applied["gain_db"] == 3.0 and applied["gamma"] == 0.46
    assert applied["white_balance"] == [1.23, 0.25]
    (line,) = ignored_warnings(caplog)  # ONE line naming each ignored setting
    assert "\n" not in line and "camera.exposure_auto" in line and "camera.dslr.iso" in line
    frame = cam.capture()
    assert frame.metadata["camera_settings"] == {**{k: applied[k] for k in ("exposure_us", "gain_db",
                                                 "white_balance", "gamma")}, "pixel_format": "RGB8"}
    assert frame.metadata["exposure_us"] == 12346.0


def test_the_manifest_records_what_the_camera_reported_for_every_capture(tmp_path):
    cfg = small_config(exposure_us=12345.6, gain_db=1.26)
    rig = SimulatedScannerRig(cfg.hardware)
    ScanRunner(cfg, tmp_path, rig.scanner(), rig.camera(cfg)).run()
    recs = Manifest(tmp_path / "manifest.jsonl").read()
    assert len(recs) == len(cfg.views()) * len(cfg.slices())
    for r in recs:
        assert r["camera_settings"] == {"exposure_us": 12346.0, "gain_db": 1.3, "white_balance": [1.0, 1.0],
                                        "gamma": 1.0, "pixel_format": "RGB8"}
        assert (r["exposure_us"], r["gain_db"]) == (12346.0, 1.3)  # the keys other code reads, also as reported


# --------------------------------------------------------------------------- fresh frames


def _buffered_rig(cfg, frames=4):
    """A rig whose camera acquires continuously (30 fps of virtual time) while the scanner moves."""
    rig = SimulatedScannerRig(cfg.hardware)
    cam = rig.camera(cfg, buffered_frames=frames)
    scanner = rig.scanner()
    # Virtual time passes in the drivers' sleeps (polling a moving Tic): the camera exposes frames then.
    scanner.sleep = cam.acquiring(rig.clock, rig.clock.sleep)
    for ax in scanner.axes.values():
        ax.tic.sleep = scanner.sleep
    scanner.start()
    scanner.home()
    cam.open()
    return rig, cam, scanner


def test_a_continuously_acquiring_camera_still_captures_the_post_move_frame():
    cfg = small_config()
    reference = SyntheticCamera(cfg)
    # A naive read of the buffers returns a frame exposed during the move.
    rig, cam, scanner = _buffered_rig(cfg)
    scanner.move(x=20.0, y=90.0, z=-45.0)
    final = rig.true_position()
    assert len(cam._buffer) == 4  # filled during the move, oldest first
    stale = cam.read_buffered()
    pose = stale.metadata["camera_pose"]
    assert abs(pose["y_deg"] - final[1]) > 5.0
    at_final = reference.capture(*final, cam._noise_rng(*final)).image  # the same sensor noise at that pose
    stale_diff = np.abs(stale.image.astype(float) - at_final).mean()
    # capture() flushes the buffers: its frame is the one at the final pose, pixel for pixel.
    rig2, cam2, scanner2 = _buffered_rig(cfg)
    scanner2.move(x=20.0, y=90.0, z=-45.0)
    assert rig2.true_position() == final and len(cam2._buffer) == 4
    fresh = cam2.capture()
    assert tuple(fresh.metadata["camera_pose"].values()) == final
    assert np.array_equal(fresh.image, at_final)
    assert stale_diff > 2.0 and not cam2._buffer
    scanner.deenergize()
    scanner2.deenergize()


class _Timed:
    """Records the virtual time at which each move ends and each capture is taken."""

    def __init__(self, inner, clock, log):
        self._inner, self._clock, self._log = inner, clock, log

    def __getattr__(self, name):
        return getattr(self._inner, name)

    def move(self, **kw):
        pos = self._inner.move(**kw)
        self._log.append(("moved", self._clock()))
        return pos

    def capture(self):
        self._log.append(("capture", self._clock()))
        return self._inner.capture()


def test_settle_s_comes_from_the_config_and_is_waited_before_every_capture(tmp_path):
    assert ScanConfig().scan.settle_s == 0.5
    with pytest.raises(ConfigError, match=r"scan.settle_s: Input should be greater than or equal to 0"):
        validate_config({"scan": {"settle_s": -1}})
    cfg = small_config()
    cfg.scan.settle_s = 1.5
    rig = SimulatedScannerRig(cfg.hardware)
    log = []
    runner = ScanRunner(cfg, tmp_path, _Timed(rig.scanner(), rig.clock, log), _Timed(rig.camera(cfg), rig.clock, log))
    assert runner.settle_s == 1.5
    runner.run()
    captures = [i for i, (what, _) in enumerate(log) if what == "capture"]
    assert len(captures) == len(cfg.views()) * len(cfg.slices())
    for i in captures:
        assert log[i - 1][0] == "moved"
        assert log[i][1] - log[i - 1][1] >= 1.5  # on the virtual clock: no real time spent
    assert ScanRunner(cfg, tmp_path / "b", None, None, settle_s=0.0).settle_s == 0.0


def test_an_opencv_capture_drops_the_frames_the_driver_had_queued(tmp_path):
    for i in range(6):
        cv2.imwrite(str(tmp_path / f"f_{i:03d}.png"), np.full((8, 8, 3), 40 * i, np.uint8))
    cam = OpenCVCamera(device=str(tmp_path / "f_%03d.png"), flush_frames=2)  # a replay as the driver's queue
    cam.open()
    assert int(cam.capture().image[0, 0, 0]) == 80  # frames 0 and 1 were queued before the call
    assert int(cam.preview().image[0, 0, 0]) == 120  # live view just reads the next one
    cam.close()


# --------------------------------------------------------------------------- OpenCV and gphoto2


def test_opencv_replay_ignores_every_setting_and_says_so_in_one_line(tmp_path, caplog):
    cv2.imwrite(str(tmp_path / "f_000.png"), np.zeros((8, 8, 3), np.uint8))
    cfg = small_config(backend="opencv", device=str(tmp_path / "f_%03d.png"))
    cam = open_camera(cfg)
    with caplog.at_level(logging.WARNING, logger="scant.camera"):
        cam.open()
    (line,) = ignored_warnings(caplog)
    for key in ("camera.exposure_us", "camera.gain_db", "camera.white_balance", "camera.gamma"):
        assert key in line
    assert line.startswith("UVC camera ") and "driver ignored it" in line
    assert "exposure_us" not in cam.applied.values  # nothing reported is nothing recorded
    assert cam.capture().metadata["camera_settings"] == {}
    cam.close()


def test_nearest_choice():
    speeds = ["1.0000s", "0.1000s", "0.0500s", "0.0200s", "0.0100s", "bulb"]
    assert nearest_choice("1/60", speeds) == "0.0200s"  # nearest in stops
    assert nearest_choice("f/6.3", ["f/5.6", "f/8"]) == "f/5.6"
    assert nearest_choice("memory card", ["Internal RAM", "Memory card"]) == "Memory card"
    assert nearest_choice("Dayligt", ["Auto", "Daylight", "Tungsten"]) == "Daylight"
    assert nearest_choice("Fluorescent", ["Auto", "Daylight"]) is None
    assert nearest_choice("Auto", ["Auto", "100", "200"]) == "Auto"


GPHOTO_SCRIPT = r"""
import json, logging
from scant_core.config import ScanConfig
from scant_core.hardware.cameras import open_camera
from scant_core.liveview import auto_expose

out = {}
for name, camera in (("dslr", {"dslr": {"shutterspeed": "1/60", "aperture": "f/5.8", "iso": "400",
                                        "whitebalance": "Daylight", "autofocus": "off"}}),
                     ("plain", {"exposure_us": 10000.0, "aperture_f": 8.0})):
    cfg = ScanConfig()
    cfg.camera.backend = "gphoto2"
    for k, v in camera.items():
        setattr(cfg.camera, k, v)
    cam = open_camera(cfg)
    cam.open()
    frame = cam.capture()
    out[name] = {"applied": cam.applied.values, "ignored": cam.applied.ignored,
                 "settings": frame.metadata["camera_settings"], "exposure_us": frame.metadata.get("exposure_us"),
                 "raw": frame.encoded_raw is not None, "suffix": frame.encoded_suffix}
    if name == "plain":
        r = auto_expose(cam, 10000.0, 6.0, max_iterations=3)  # no ISO, no preview: exposure on captures
        out["auto"] = {"gain": r.gain_db, "iterations": r.iterations, "exposures": [h[0] for h in r.history]}
    cam.close()
print(json.dumps(out))
"""


def test_gphoto2_virtual_camera_applies_and_reads_back_the_dslr_settings(tmp_path):
    vdir = tmp_path / "vcam"
    vdir.mkdir()
    cv2.imwrite(str(vdir / "specimen.jpg"), (np.random.default_rng(0).random((96, 128, 3)) * 255).astype(np.uint8))
    env = {**os.environ, "VCAMERADIR": str(vdir)}  # read when libgphoto2 loads
    run = subprocess.run([sys.executable, "-c", GPHOTO_SCRIPT], capture_output=True, text=True, env=env, cwd=ROOT,
                         timeout=180)
    assert run.returncode == 0, run.stderr[-2000:]
    out = json.loads(run.stdout.strip().splitlines()[-1])
    dslr = out["dslr"]
    # Nearest offered choices, as the camera reads them back.
    assert dslr["applied"]["dslr"] == {"shutterspeed": "0.0200s", "f-number": "f/5.6", "autofocus": "Off"}
    assert dslr["applied"]["exposure_us"] == pytest.approx(20000) and dslr["applied"]["aperture_f"] == 5.6
    assert dslr["settings"] == dslr["applied"] and dslr["exposure_us"] == pytest.approx(20000)
    ignored = " | ".join(dslr["ignored"])
    assert "camera.dslr.iso" in ignored and "camera.dslr.whitebalance" in ignored and "camera.gamma" in ignored
    assert "camera.white_balance " not in ignored  # dslr.whitebalance stands in for the ratios
    assert not any(k.startswith(("camera.exposure_us", "camera.aperture_f")) for k in dslr["ignored"])
    assert dslr["raw"] is False and dslr["suffix"] == ".jpg"
    plain = out["plain"]
    assert plain["settings"]["dslr"]["shutterspeed"] == "0.0100s" and plain["settings"]["dslr"]["f-number"] == "f/8"
    assert plain["settings"]["exposure_us"] == pytest.approx(10000)
    ignored = " | ".join(plain["ignored"])
    assert "camera.gain_db (ISO cannot be set" in ignored
    # The message names the key that is really read.
    assert "camera.white_balance (white-balance ratios cannot be set over gphoto2; set a preset with " \
           "camera.dslr.whitebalance" in ignored
    assert out["auto"]["gain"] == 6.0 and out["auto"]["iterations"] >= 1
    warnings = [line for line in run.stderr.splitlines() if "ignored" in line]
    assert len(warnings) == 2 and all(w.startswith("gphoto2 camera: ignored ") for w in warnings)  # one per open


# --------------------------------------------------------------------------- RAW and RAW+JPEG


def _dng(h: int = 64, w: int = 96) -> bytes:
    """A small Bayer DNG (RGGB, red rising left to right) that LibRaw decodes."""
    tifffile = pytest.importorskip("tifffile")
    red = np.linspace(400, 3000, w)[None, :].repeat(h, 0)
    cfa = np.full((h, w), 1200, np.uint16)
    cfa[0::2, 0::2] = red[0::2, 0::2]
    cfa[1::2, 1::2] = 600
    buf = io.BytesIO()
    identity = (1, 1, 0, 1, 0, 1, 0, 1, 1, 1, 0, 1, 0, 1, 0, 1, 1, 1)
    tifffile.imwrite(buf, cfa, photometric=32803, extratags=[
        (50706, "B", 4, (1, 4, 0, 0), True), (50707, "B", 4, (1, 1, 0, 0), True),  # DNG version
        (50708, "s", 0, "scant test", True), (33421, "H", 2, (2, 2), True), (33422, "B", 4, (0, 1, 1, 2), True),
        (50714, "H", 1, 0, True), (50717, "H", 1, 4095, True), (50721, "2i", 9, identity, True),
        (50728, "2I", 3, (1, 1, 1, 1, 1, 1), True)])
    return buf.getvalue()


def test_a_raw_only_capture_is_decoded_with_rawpy_and_kept():
    pytest.importorskip("rawpy")
    dng = _dng()
    frame = frame_from_files([("IMG_0001.DNG", dng)], "gphoto2 camera")
    assert frame.image.shape == (64, 96, 3) and frame.image.dtype == np.uint8
    red = frame.image[..., 0].astype(float)
    assert red[:, -16:].mean() > red[:, :16].mean() + 50  # the gradient survived demosaicing
    assert frame.encoded is None and frame.encoded_raw == dng and frame.encoded_raw_suffix == ".dng"
    assert frame_from_files([("IMG_0001.DNG", dng)], "cam", bit_depth=16).image.dtype == np.uint16


def test_a_raw_only_capture_without_rawpy_or_an_undecodable_one_is_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "rawpy", None)  # as if not installed
    with pytest.raises(CameraError, match=r"^gphoto2 camera: captured IMG_0001.CR2 is RAW only and rawpy is not "
                                          r"installed; pip install rawpy"):
        frame_from_files([("IMG_0001.CR2", b"II*\x00" + bytes(100))], "gphoto2 camera")
    with pytest.raises(CameraError, match=r"captured IMG_0002.JPG, which cannot be decoded"):
        frame_from_files([("IMG_0002.JPG", b"not a jpeg")], "gphoto2 camera")


class _RawPlusJpegCamera(SimulatedCamera):
    """The simulated camera as a DSLR set to RAW+JPEG: each exposure is two files."""

    def capture(self):
        frame = super().capture()
        jpeg = cv2.imencode(".jpg", frame.image[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 92])[1].tobytes()
        two = frame_from_files([("IMG_0001.CR2", self.raw), ("IMG_0001.JPG", jpeg)], "simulated DSLR")
        two.metadata = frame.metadata
        return two


def test_raw_plus_jpeg_keeps_both_files_and_stacks_the_jpeg(tmp_path):
    cfg = small_config()
    rig = SimulatedScannerRig(cfg.hardware)
    cam = _RawPlusJpegCamera(cfg, pose=rig.true_position)
    cam.raw = b"II*\x00" + np.random.default_rng(1).bytes(5000)  # a RAW's bytes, kept as they are
    ScanRunner(cfg, tmp_path, rig.scanner(), cam).run()
    recs = Manifest(tmp_path / "manifest.jsonl").read()
    assert len(recs) == len(cfg.views()) * len(cfg.slices())
    for r in recs:
        assert r["original"] == r["file"].replace(".tif", ".jpg")
        assert r["original_raw"] == r["file"].replace(".tif", ".cr2")
        assert (tmp_path / r["original_raw"]).read_bytes() == cam.raw
        jpeg = (tmp_path / r["original"]).read_bytes()
        decoded = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]
        assert np.array_equal(read_image(tmp_path / r["file"]), decoded)  # the TIFF is the JPEG's pixels


# --------------------------------------------------------------------------- Spinnaker (a model of GenICam)


class _Node:
    def __init__(self, value, lo=None, hi=None, entries=None, writable=lambda: True, on_execute=None):
        self.value, self.lo, self.hi, self.entries = value, lo, hi, entries
        self.writable, self.on_execute = writable, on_execute

    def is_readable(self):
        return True

    def is_writable(self):
        return self.writable()

    def get_min_value(self):
        return self.lo

    def get_max_value(self):
        return self.hi

    def get_node_value(self):
        return self.value() if callable(self.value) else self.value

    def get_node_value_as_str(self):
        return str(self.value)

    def set_node_value(self, v):
        if not self.writable():
            raise RuntimeError("Spinnaker: node not writable (-1010)")
        if self.lo is not None and not self.lo <= v <= self.hi:
            raise RuntimeError("Spinnaker: out of range (-1009)")
        self.value = round(v, 1) if isinstance(v, float) else v  # the camera's increment

    def set_node_value_from_str(self, s):
        if not self.writable() or s not in self.entries:
            raise RuntimeError(f"Spinnaker: no entry {s!r} (-1009)")
        self.value = s

    def execute_node(self):
        self.on_execute()


class _Image:
    def __init__(self, level):
        self.data = np.full((4, 6, 3), level, np.uint8)

    def get_status(self):
        return 0

    def get_height(self):
        return 4

    def get_width(self):
        return 6

    def get_num_channels(self):
        return 3

    def get_bits_per_pixel(self):
        return 24

    def get_stride(self):
        return 18

    def get_image_data(self):
        return self.data.tobytes()

    def release(self):
        pass


class _FakeFlir:
    """A colour FLIR camera as its node map behaves; images arrive only when exposed (triggered)."""

    def __init__(self):
        self.queue, self.exposed = [_Image(1)], 0  # a frame left over from before: stale
        off = lambda name: lambda: self.nodes[name].value == "Off"  # noqa: E731 - auto locks the value
        enum = lambda v, *e: _Node(v, entries=set(e) | {v})  # noqa: E731
        wb = {"Red": 1.0, "Blue": 1.0}
        sel = enum("Red", "Blue")
        ratio = _Node(lambda: wb[sel.value], 0.25, 4.0, writable=off("BalanceWhiteAuto"))

        def set_ratio(v):
            if not ratio.writable():
                raise RuntimeError("Spinnaker: node not writable (-1010)")
            wb[sel.value] = round(v, 2)

        ratio.set_node_value = set_ratio
        self.nodes = {
            "AcquisitionMode": enum("SingleFrame", "Continuous"), "PixelFormat": enum("Mono8", "RGB8", "BayerRG8"),
            "ExposureAuto": enum("Continuous", "Off"), "GainAuto": enum("Continuous", "Off"),
            "BalanceWhiteAuto": enum("Continuous", "Off"), "TriggerMode": enum("Off", "On"),
            "TriggerSelector": enum("FrameStart"), "TriggerSource": enum("Line0", "Software"),
            "TriggerSoftware": _Node(None, on_execute=self._expose),
            "ExposureTime": _Node(5000.0, 20.0, 30e6, writable=off("ExposureAuto")),
            "Gain": _Node(0.0, 0.0, 18.0, writable=off("GainAuto")),
            "GammaEnable": _Node(False), "BalanceRatioSelector": sel, "BalanceRatio": ratio,
        }
        self.nodes["Gamma"] = _Node(0.8, 0.25, 4.0, writable=lambda: self.nodes["GammaEnable"].value)
        self.camera_nodes = SimpleNamespace(**self.nodes)
        self.tl_stream_nodes = SimpleNamespace(StreamBufferHandlingMode=enum("OldestFirst", "NewestOnly"))

    def _expose(self):
        self.exposed += 1
        self.queue.append(_Image(200))

    def begin_acquisition(self):
        pass

    def end_acquisition(self):
        pass

    def get_next_image(self, timeout=None):
        return self.queue.pop(0) if self.queue else None


def test_spinnaker_settings_and_triggered_capture_against_a_node_map_model(caplog):
    from scant_core.hardware.cameras.spinnaker import SpinnakerCamera

    cfg = small_config(backend="spinnaker", exposure_us=50e6, gain_db=6.04, gamma=0.5)
    cfg.camera.white_balance.red, cfg.camera.white_balance.blue = 1.55, 2.1
    cam = SpinnakerCamera(cfg.camera)
    cam._cam = flir = _FakeFlir()
    with caplog.at_level(logging.WARNING, logger="scant.camera"):
        cam.start()
    assert ignored_warnings(caplog) == []
    v = cam.applied.values
    # Auto modes off first (else the values are locked), then clamped to the camera's ranges, read back.
    assert (v["exposure_auto"], v["gain_auto"], v["white_balance_auto"]) == ("Off", "Off", "Off")
    assert v["exposure_us"] == 30e6 and v["gain_db"] == 6.0 and v["gamma"] == 0.5
    assert v["white_balance"] == [1.55, 2.1] and v["pixel_format"] == "RGB8"
    assert cam.triggered and v["trigger"] == "Software"
    assert flir.tl_stream_nodes.StreamBufferHandlingMode.value == "NewestOnly"
    frame = cam.capture()
    assert flir.exposed == 1 and int(frame.image[0, 0, 0]) == 200  # the stale queued frame was dropped
    assert frame.metadata["camera_settings"]["exposure_us"] == 30e6

    mono = small_config(backend="spinnaker", pixel_format="YUV422", exposure_auto=True, dslr={"iso": "100"})
    cam = SpinnakerCamera(mono.camera)
    cam._cam = _FakeFlir()
    with caplog.at_level(logging.WARNING, logger="scant.camera"):
        cam.start()
    (line,) = ignored_warnings(caplog)
    assert line.startswith("FLIR camera #SIM-0001: ignored 2 setting(s): camera.pixel_format (PixelFormat 'YUV422'")
    assert "camera.dslr.iso" in line
    assert cam.applied.values["exposure_auto"] == "Continuous" and cam.applied.values["exposure_us"] == 5000.0
