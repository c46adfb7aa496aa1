"""Camera backends through their real libraries: OpenCV image replay, the gphoto2 virtual camera."""

import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from scant_core.config import ScanConfig
from scant_core.hardware.cameras import CameraError, open_camera
from scant_core.hardware.cameras.base import CameraUnsupported
from scant_core.hardware.cameras.gphoto import parse_shutter
from scant_core.hardware.cameras.opencv import OpenCVCamera

ROOT = Path(__file__).resolve().parents[1]


def test_opencv_backend_replays_images_in_order(tmp_path):
    frames = []
    for i in range(3):
        img = np.zeros((48, 64, 3), np.uint8)
        img[:, :, 0] = 40 * (i + 1)  # red level tells the frames apart
        cv2.imwrite(str(tmp_path / f"frame_{i:03d}.png"), img[:, :, ::-1])
        frames.append(img)
    cfg = ScanConfig()
    cfg.camera.backend = "opencv"
    cfg.camera.device = str(tmp_path / "frame_%03d.png")
    cam = open_camera(cfg)
    assert isinstance(cam, OpenCVCamera)
    cam.open()
    assert cam.info().width_px == 64 and cam.info().height_px == 48
    got = [cam.capture().image for _ in range(3)]
    assert [int(g[0, 0, 0]) for g in got] == [40, 80, 120]
    assert got[0].shape == (48, 64, 3)
    with pytest.raises(CameraUnsupported, match="exposure cannot be set"):
        cam.set_exposure(10000)
    with pytest.raises(CameraError, match="no frame"):
        cam.capture()  # the replay ran out
    cam.close()


def test_opencv_backend_missing_device_is_a_clear_error(tmp_path):
    cam = OpenCVCamera(device=str(tmp_path / "nothing_%03d.png"))
    with pytest.raises(CameraError, match="cannot open"):
        cam.open()


def test_shutter_speed_parsing():
    assert parse_shutter("1/50") == pytest.approx(20000)
    assert parse_shutter("0.0200s") == pytest.approx(20000)
    assert parse_shutter("30") == pytest.approx(30e6)
    assert parse_shutter("bulb") is None


GPHOTO_SCRIPT = r"""
import json, os, sys
from scant_core.hardware.cameras.gphoto import GPhoto2Camera
from scant_core.hardware.cameras.base import CameraUnsupported
cam = GPhoto2Camera()
cam.open()
out = {"info": cam.info().__dict__}
frame = cam.capture()
out["shape"] = list(frame.image.shape)
out["encoded"] = len(frame.encoded)
out["suffix"] = frame.encoded_suffix
out["applied_us"] = cam.set_exposure(20000)
out["applied_long"] = cam.set_exposure(900000)
for what, call in (("preview", cam.preview), ("gain", lambda: cam.set_gain(6)),
                   ("wb", lambda: cam.set_white_balance(1.5, 1.5))):
    try:
        call()
        out[what] = "worked"
    except CameraUnsupported as exc:
        out[what] = str(exc)
out["caps"] = cam.capabilities().__dict__
cam.close()
print(json.dumps(out))
"""


def test_gphoto2_virtual_camera_captures(tmp_path):
    vdir = tmp_path / "vcam"
    vdir.mkdir()
    img = (np.random.default_rng(0).random((96, 128, 3)) * 255).astype(np.uint8)
    cv2.imwrite(str(vdir / "specimen.jpg"), img)
    env = {**__import__("os").environ, "VCAMERADIR": str(vdir)}  # read when libgphoto2 loads
    run = subprocess.run([sys.executable, "-c", GPHOTO_SCRIPT], capture_output=True, text=True, env=env, cwd=ROOT,
                         timeout=120)
    assert run.returncode == 0, run.stderr[-2000:]
    out = json.loads(run.stdout.strip().splitlines()[-1])
    assert out["info"]["backend"] == "gphoto2" and out["info"]["make"] == "GP"
    assert len(out["shape"]) == 3 and out["shape"][2] == 3 and out["encoded"] > 1000
    assert out["suffix"] == ".jpg"
    assert out["applied_us"] == pytest.approx(20000)  # "0.0200s" is on the camera's list
    assert out["applied_long"] == pytest.approx(1e6)  # nearest choice in stops
    assert "no live preview" in out["preview"]
    assert "ISO cannot be set" in out["gain"]
    assert "white-balance" in out["wb"]
    assert out["caps"]["preview"] is False and out["caps"]["exposure"] is True and out["caps"]["gain"] is False


def test_spinnaker_without_sdk_names_what_to_install(monkeypatch):
    from scant_core.hardware.cameras import spinnaker

    monkeypatch.setattr(spinnaker, "available_sdk", lambda: None)
    cfg = ScanConfig()
    cfg.camera.backend = "spinnaker"
    cam = open_camera(cfg)
    cam.sdk = None
    with pytest.raises(CameraError, match=r"no Spinnaker SDK found; install rotpy"):
        cam.open()


def test_spinnaker_through_rotpy_reports_no_camera_plainly():
    """rotpy is installed by make (extra 'flir'): its real enumeration runs and finds no camera here."""
    pytest.importorskip("rotpy")
    from scant_core.hardware.cameras.spinnaker import SpinnakerCamera

    cam = SpinnakerCamera(ScanConfig().camera)
    assert cam.sdk == "rotpy"
    with pytest.raises(CameraError, match="no FLIR camera found; check the USB 3 cable"):
        cam.open()
    cam.close()  # closing after a failed open is safe


BACKEND_MODULES = ("scant_core.hardware.cameras.gphoto", "scant_core.hardware.cameras.opencv",
                   "scant_core.hardware.cameras.spinnaker", "scant_core.hardware.cameras.simulated",
                   "gphoto2", "rotpy", "PySpin", "cv2")


@pytest.mark.parametrize("module", ["scant_core.hardware.cameras.base", "scant_core.hardware.cameras"])
def test_the_camera_protocol_imports_no_backend(module):
    """The protocol and the registry import no backend: each is imported when a configuration chooses it."""
    script = (f"import json, sys\nimport {module}\n"
              f"print(json.dumps(sorted(m for m in {list(BACKEND_MODULES)!r} if m in sys.modules)))")
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert run.returncode == 0, run.stderr[-2000:]
    assert json.loads(run.stdout.strip().splitlines()[-1]) == []


def test_choosing_a_backend_imports_only_that_one():
    script = ("import json, sys\nfrom scant_core.config import ScanConfig\n"
              "from scant_core.hardware.cameras import open_camera\n"
              "cfg = ScanConfig()\ncfg.camera.backend = 'spinnaker'\ncam = open_camera(cfg)\n"
              f"print(json.dumps([type(cam).__name__, sorted(m for m in {list(BACKEND_MODULES)!r} if m in sys.modules)]))")
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert run.returncode == 0, run.stderr[-2000:]
    name, loaded = json.loads(run.stdout.strip().splitlines()[-1])
    assert name == "SpinnakerCamera"
    assert loaded == ["scant_core.hardware.cameras.spinnaker"]  # rotpy itself waits for open()


def test_every_configurable_backend_is_registered():
    from scant_core.config import CameraBackend
    from scant_core.hardware.cameras import backend_names

    assert backend_names() == sorted(b.value for b in CameraBackend)


def test_unknown_or_uninstallable_backends_are_one_line_errors(monkeypatch):
    from scant_core.hardware.cameras import registry

    monkeypatch.setattr(registry, "_BACKENDS", dict(registry._BACKENDS))
    cfg = SimpleNamespace(camera=SimpleNamespace(backend="lomo"))  # a name the config itself would refuse
    with pytest.raises(CameraError, match=r"^camera.backend 'lomo' is not known \(known: gphoto2, opencv, "
                                          r"simulated, spinnaker\)$"):
        open_camera(cfg)
    registry.register_backend("lomo", "scant_no_such_camera_sdk.driver:from_config", install="pip install lomo-sdk")
    with pytest.raises(CameraError) as exc:
        open_camera(cfg)
    assert str(exc.value) == "camera.backend 'lomo': cannot import scant_no_such_camera_sdk; pip install lomo-sdk"
    with pytest.raises(ValueError, match="already registered"):
        registry.register_backend("lomo", lambda config, pose: None)
    made = []
    registry.register_backend("lomo", lambda config, pose: made.append((config, pose)) or "a camera", replace=True)
    assert open_camera(cfg, pose="here") == "a camera" and made == [(cfg, "here")]


def test_the_simulated_backend_needs_the_simulated_scanner():
    with pytest.raises(CameraError, match=r"simulated camera: needs the simulated scanner's position"):
        open_camera(ScanConfig())
    cam = open_camera(ScanConfig(), pose=lambda: (0.0, 0.0, -50.0))
    assert type(cam).__name__ == "SimulatedCamera"
