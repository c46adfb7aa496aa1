"""Live-view tools on real frames from the simulated camera."""

import numpy as np
import pytest

from scant_core.config import ScanConfig
from scant_core.hardware.cameras.simulated import SimulatedCamera
from scant_core.liveview import auto_expose, focus_score, histogram, overexposure_mask, overexposure_overlay


def camera(pose=(20.0, 60.0, -50.0), **cam):
    cfg = ScanConfig()
    cfg.camera.width_px, cfg.camera.height_px, cfg.camera.sensor_height_mm = 480, 360, 9.825
    for k, v in cam.items():
        setattr(cfg.camera, k, v)
    c = SimulatedCamera(cfg, pose=lambda: pose)
    c.open()
    return c


def test_overexposure_mask_overlay_and_histogram():
    img = np.full((10, 20, 3), 100, np.uint8)
    img[2:4, 5:9, 1] = 255
    img[7, 0] = 251
    mask = overexposure_mask(img)
    assert mask.sum() == 8 + 1 and mask[2, 5] and mask[7, 0] and not mask[0, 0]
    over = overexposure_overlay(img)
    assert tuple(over[2, 5]) == (255, 0, 255) and tuple(over[0, 0]) == (100, 100, 100)
    h = histogram(img)
    assert h.shape == (3, 256) and (h.sum(axis=1) == 200).all()
    assert h[1, 255] == 8 and h[0, 100] == 199
    h16 = histogram(img.astype(np.uint16) * 257, bins=64)
    assert h16.shape == (3, 64) and h16[1, -1] == 8


def test_focus_score_peaks_at_the_focused_slice():
    cam_near, cam_mid = camera(pose=(0.0, 0.0, -36.0)), camera(pose=(0.0, 0.0, -50.0))
    sharp = focus_score(cam_mid.capture().image)
    blurred = focus_score(cam_near.capture().image)
    assert sharp > 1.5 * blurred
    img = cam_mid.capture().image
    assert focus_score(img, roi=(0, 0, 40, 40)) < sharp  # plain dome corner: little detail


@pytest.mark.parametrize("start_us, start_db", [(1500.0, 0.0), (150_000.0, 6.0)])
def test_auto_exposure_converges_from_dark_and_bright(start_us, start_db):
    cam = camera(gamma=0.6)
    res = auto_expose(cam, start_us, start_db, gamma=0.6, target=0.75, tolerance=0.04)
    assert res.converged, res.history
    assert abs(res.level - 0.75) <= 0.04
    assert res.iterations <= 8
    assert res.gain_db == 0.0  # exposure alone reaches the target, so no gain (noise) is added
    assert res.history[0][0] == start_us


def test_auto_exposure_uses_gain_only_when_exposure_runs_out():
    cam = camera(gamma=0.6)
    res = auto_expose(cam, 500.0, gamma=0.6, max_exposure_us=10000.0)
    assert res.exposure_us == 10000.0 and 0 < res.gain_db <= 12.0
    assert res.converged and abs(res.level - 0.75) <= 0.04


def test_auto_exposure_stops_after_bounded_iterations():
    cam = camera(gamma=0.6)
    res = auto_expose(cam, 100.0, gamma=0.6, max_exposure_us=200.0, max_gain_db=3.0, max_iterations=5)
    assert not res.converged and res.iterations <= 5
