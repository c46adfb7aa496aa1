"""The realistic synthetic scanner: imperfections like a real scanner's, the true cameras in the ground truth."""

import json

import numpy as np
import pytest

from scant_core.config import ScanConfig
from scant_core.geometry import distort, gimbal_camera, reference_slice, undistort
from scant_core.synthetic.imperfections import ScannerImperfections


def test_without_imperfections_it_is_the_ideal_gimbal():
    cfg = ScanConfig()
    ideal = ScannerImperfections()
    for x, y, z in [(0, 0, -50), (30, 45, -40), (-30, 200, -60)]:
        a, b = ideal.camera(cfg, x, y, z), gimbal_camera(cfg, x, y, z)
        assert np.allclose(a.R, b.R, atol=1e-12) and np.allclose(a.t, b.t, atol=1e-9) and np.allclose(a.K, b.K)
        assert not a.distorted


@pytest.mark.parametrize("seed", range(8))
def test_drawn_imperfections_stay_within_a_real_scanners_magnitudes(seed):
    cfg = ScanConfig()
    imp = ScannerImperfections.draw(seed)
    assert abs(imp.focal_scale - 1) <= 0.03
    assert max(abs(v) for v in imp.principal_offset) <= 0.04
    assert np.hypot(*imp.pin_offset_mm) <= 1.0 + 1e-9 and np.hypot(*imp.x_axis_tilt_deg) <= 1.5 + 1e-9
    assert np.hypot(*imp.rail_tilt_deg) <= 0.5 + 1e-9
    assert all(v > 0 for v in imp.backlash.values()) and 0 < imp.flicker < 0.05
    # The optical axis misses the rotation centre by at most 2 deg (plus what the axis offsets add).
    cam = imp.camera(cfg, 0.0, 0.0, -50.0)
    to_centre = -cam.center / np.linalg.norm(cam.center)
    axis = cam.R.T @ np.array([0.0, 0.0, 1.0])
    miss = np.degrees(np.arccos(np.clip(axis @ to_centre, -1, 1)))
    assert miss <= 2.0 + np.degrees(1.0 / np.linalg.norm(cam.center)) + 0.1
    # And far enough from ideal to matter: centres off by more than 0.5 % somewhere on the sphere.
    errs = [np.linalg.norm(imp.camera(cfg, x, y, -50).center - gimbal_camera(cfg, x, y, -50).center)
            for x in (-30, 0, 30) for y in range(0, 360, 45)]
    assert max(errs) / np.linalg.norm(cam.center) > 0.005


def test_distortion_round_trips():
    dist = np.array(ScannerImperfections.draw(3).dist)
    xy = np.random.default_rng(0).uniform(-0.2, 0.2, (100, 2))
    assert np.abs(undistort(distort(xy, dist), dist) - xy).max() < 1e-9


def test_the_renderer_draws_through_the_true_distorted_camera():
    """A specimen vertex projected through the true camera lands on the rendered silhouette."""
    from scant_core.synthetic.camera import SyntheticCamera

    cfg = ScanConfig()
    cfg.camera.width_px, cfg.camera.height_px = 320, 240
    cfg.simulation.scanner = "realistic"
    cfg.simulation.seed = 5
    cfg = ScanConfig.model_validate(cfg.model_dump())
    sc = SyntheticCamera(cfg)
    cam = sc.camera(20.0, 60.0, -50.0)
    assert cam.distorted and abs(cam.K[0, 2] - 160) > 0.1
    mask, depth, _ = sc.coverage(cam, samples=2)
    uv, z = cam.project(sc.specimen.vertices)
    inside = (uv[:, 0] >= 1) & (uv[:, 0] < 319) & (uv[:, 1] >= 1) & (uv[:, 1] < 239)
    cols, rows = uv[inside].astype(int).T
    assert mask[rows, cols].mean() > 0.98
    # The ideal camera's projection of the same vertices misses the silhouette noticeably more.
    ideal = gimbal_camera(cfg, 20.0, 60.0, -50.0)
    uv2, _ = ideal.project(sc.specimen.vertices)
    ok = (uv2[:, 0] >= 1) & (uv2[:, 0] < 319) & (uv2[:, 1] >= 1) & (uv2[:, 1] < 239)
    c2, r2 = uv2[ok].astype(int).T
    assert mask[r2, c2].mean() < mask[rows, cols].mean() - 0.02



def test_cached_sub_pixel_rays_are_the_lens_own_rays_and_large_frames_take_no_cache(monkeypatch):
    """The distorted lens's rays at the outline's sub-pixel shifts come from cached grids: bit for bit
    what the camera's own undistortion gives at those points; a frame over the cache's limit casts
    through the camera itself and keeps no grid."""
    from scant_core.synthetic import camera as camera_module

    cfg = ScanConfig()
    cfg.camera.width_px, cfg.camera.height_px = 320, 240
    cfg.simulation.scanner = "realistic"
    cfg.simulation.seed = 5
    cfg = ScanConfig.model_validate(cfg.model_dump())
    sc = camera_module.SyntheticCamera(cfg)
    cam = sc.camera(20.0, 60.0, -50.0)
    assert cam.distorted
    rng = np.random.default_rng(1)
    rows = rng.integers(0, 240, 500) + rng.choice([-0.25, 0.25], 500)
    cols = rng.integers(0, 320, 500) + rng.choice([-0.25, 0.25], 500)
    cached = sc._shifted_rays_cam(cam, rows, cols)
    assert cached is not None and np.array_equal(cached, cam.rays_camera(rows, cols))
    assert len(sc._subrays_cam) == 4
    monkeypatch.setattr(camera_module, "_MAX_CACHED_RAY_PIXELS", 320 * 240 - 1)
    fresh = camera_module.SyntheticCamera(cfg)
    assert fresh._shifted_rays_cam(cam, rows, cols) is None and not fresh._subrays_cam
    assert np.array_equal(fresh._cast(cam, rows, cols)[0], sc._cast(cam, rows, cols)[0])

@pytest.fixture(scope="module")
def realistic_scan(tmp_path_factory):
    """A small scan through the realistic scanner (seed 0): 3 X rings x 8 yaws x 3 slices at 512 x 384."""
    from scant_core.synthetic.demo import demo_config
    from scant_core.synthetic.scan import simulate_scan

    cfg = demo_config(True, 0, "arthropod", scanner="realistic")
    cfg.camera.width_px, cfg.camera.height_px = 512, 384
    cfg.scan.x = {"min_deg": -30.0, "max_deg": 30.0, "step_deg": 30.0}
    cfg.scan.y = {"min_deg": 0.0, "max_deg": 360.0, "step_deg": 45.0}
    cfg.scan.z = {"min_mm": -58.0, "max_mm": -42.0, "step_mm": 8.0}
    cfg = ScanConfig.model_validate(cfg.model_dump())
    root = tmp_path_factory.mktemp("realistic")
    simulate_scan(cfg, root)
    return root, cfg


def test_a_realistic_scan_records_the_true_scanner_and_ideal_poses_miss_it(realistic_scan):
    from scant_core.evaluate import camera_errors
    from scant_core.poses import estimate_poses, load_cameras_json
    from scant_core.project import Manifest, ProjectPaths

    root, cfg = realistic_scan
    assert cfg.hardware.geometry.calibrated is False  # nobody measured this scanner
    paths = ProjectPaths(root)
    truth = json.loads(paths.gt_scanner.read_text())
    assert truth["scanner"] == "realistic" and ScannerImperfections.from_dict(truth) == ScannerImperfections.draw(0)
    gt = json.loads(paths.gt_cameras.read_text())
    assert all("dist" in v["camera"] for v in gt["views"])
    # Backlash: the mechanics are not where the Tics count, and the ground truth is where they are.
    records = Manifest(paths.manifest).read()
    z_play = truth["backlash"]["z"]
    lag = [abs(r["simulated_true_pose"]["z_mm"] - r["z_actual_mm"]) for r in records]
    assert max(lag) > 0.25 * z_play and max(lag) <= z_play + 1.0 / cfg.hardware.z.microsteps_per_unit
    err = camera_errors(estimate_poses(root).cameras(), load_cameras_json(paths.gt_cameras))
    assert err["centre_error_pct_max"] > 1.0  # the ideal gimbal is not this scanner


def test_self_calibration_from_the_specimens_images_closes_most_of_the_gap(realistic_scan):
    """`scant poses --self-calibrate` on the realistic scan: the full model from SIFT tracks between
    gimbal neighbours. Measured on this scan: centres 3.0 % off with the ideal gimbal, about 0.56 %
    after; the issue's 0.2 % target (72 views at 2 MP) is not met yet at this size."""
    import subprocess
    import sys
    from pathlib import Path

    from scant_core.evaluate import camera_errors
    from scant_core.poses import estimate_poses, load_cameras_json
    from scant_core.project import ProjectPaths

    root, cfg = realistic_scan
    paths = ProjectPaths(root)
    truth = load_cameras_json(paths.gt_cameras)
    ideal = camera_errors(estimate_poses(root).cameras(), truth)
    scant = Path(sys.executable).with_name("scant")
    done = subprocess.run([str(scant), "poses", str(root), "--self-calibrate", "--json"], capture_output=True,
                          text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    sc = json.loads(paths.selfcal_json.read_text())
    assert sc["accepted"] and sc["reprojection_after_px"] < 0.8 and sc["observations"] > 1000
    assert all(np.isfinite(v) for v in sc["sigma"].values())
    err = camera_errors(load_cameras_json(paths.cameras_json), truth)
    assert err["centre_error_pct_max"] < 0.4 * ideal["centre_error_pct_max"], (err, ideal)
    assert err["centre_error_pct_max"] < 1.0
    # The parameters it can see well come out near the truth.
    t = ScannerImperfections.from_dict(json.loads(paths.gt_scanner.read_text()))
    m = sc["model"]
    assert abs(m["pin_y_mm"] - t.pin_offset_mm[0]) < 0.2
    assert abs(m["x_axis_a_deg"] - t.x_axis_tilt_deg[0]) < 0.3
    # The gauge freedoms stay at the (nominal) prior: no image tells them, and left free the 72-view
    # scan drifted 2.9 mm along the pin (every camera centre 2.8 mm off).
    assert m["pin_z_mm"] == 0.0 and m["x_axis_b_deg"] == 0.0


def test_reconstruction_undistorts_images_and_masks_of_distorted_cameras():
    """A point drawn where the distorted camera sees it lands, after undistortion, where the pinhole
    camera the reconstruction then uses projects it (a strong k1 so that the check can fail)."""
    import dataclasses

    from scant_core.reconstruct.model import _ViewInput, undistort_views

    cfg = ScanConfig()
    cfg.camera.width_px, cfg.camera.height_px = 640, 480
    cfg = ScanConfig.model_validate(cfg.model_dump())
    imp = dataclasses.replace(ScannerImperfections.draw(1), dist=(15.0, 0.1, 0.003, -0.002, 0.0))
    cam = imp.camera(cfg, 10, 30, -50)
    pts = np.array([[x, 0.0, z] for x in np.linspace(-6, 6, 7) for z in np.linspace(-4, 4, 5)])
    uv, _ = cam.project(pts)
    img, mask = np.zeros((480, 640, 3), np.uint8), np.zeros((480, 640), bool)
    for u, v in uv:
        img[int(v), int(u)], mask[int(v), int(u)] = 255, True  # the pixel holding the point (centres at +0.5)
    views, masks, images = undistort_views([_ViewInput("v", cam, None, None)], [mask], [img])
    pin = views[0].camera
    assert not pin.distorted and np.array_equal(pin.K, cam.K)
    uv2, _ = pin.project(pts)
    assert np.abs(uv - uv2).max() > 10  # the distortion moves them by this much
    lit = np.argwhere(images[0][:, :, 0] > 20)
    on = np.argwhere(masks[0])
    for u, v in uv2:
        assert np.hypot(lit[:, 1] + 0.5 - u, lit[:, 0] + 0.5 - v).min() < 1.0
        assert np.hypot(on[:, 1] + 0.5 - u, on[:, 0] + 0.5 - v).min() < 1.0


def test_the_estimators_model_spans_the_truths_where_they_share_parameters():
    """GimbalModel (the estimator's, in the core) and ScannerImperfections (the simulator's) are written
    apart; set to the same physical scanner they give the same camera at the reference slice."""
    from scant_core.geometry import reference_slice
    from scant_core.selfcal import GimbalModel

    cfg = ScanConfig()
    imp = ScannerImperfections(focal_scale=1.01, principal_offset=(0.01, -0.02), dist=(0.05, 0.01, 0.001, -0.001, 0.003),
                               x_axis_tilt_deg=(0.5, -0.8), pin_offset_mm=(0.4, -0.3), camera_pointing_deg=(0.3, -0.2),
                               camera_lateral_deg=(0.4, -0.6), rail_tilt_deg=(0.3, -0.4))
    d = cfg.hardware.geometry.pupil_distance.at(reference_slice(cfg))
    m = GimbalModel(log_focal=np.log(1.01), cx_px=0.01 * 1024, cy_px=-0.02 * 768, k1=0.05, k2=0.01, p1=0.001,
                    p2=-0.001, k3=0.003, x_axis_a_deg=0.5, x_axis_b_deg=-0.8, pin_y_mm=0.4, pin_z_mm=-0.3,
                    point_x_deg=0.3, point_y_deg=-0.2, shift_x_mm=d * np.tan(np.radians(0.4)),
                    shift_z_mm=d * np.tan(np.radians(-0.6)), rail_a_deg=0.3, rail_b_deg=-0.4)
    # At every slice, not only the reference one: the rail carries the camera beside the line.
    for z in cfg.slices():
        for x, y in ((20, 70), (-30, 200), (0, 0)):
            a, b = imp.camera(cfg, x, y, z), m.camera(cfg, x, y, z)
            assert np.allclose(a.R, b.R, atol=1e-12) and np.allclose(a.t, b.t, atol=1e-9) and np.allclose(a.K, b.K)
            assert np.allclose(a.dist, b.dist)
    z = reference_slice(cfg)
    assert GimbalModel().camera(cfg, 10, 30, z).center == pytest.approx(gimbal_camera(cfg, 10, 30, z).center)


def test_self_calibration_takes_the_camera_distance_from_the_focus_stacks(realistic_scan, tmp_path):
    """Images alone cannot fix the scale: with the configured camera distance 2 mm long, the
    self-calibrated cameras are all 2 mm too far (1.6 %). `--self-calibrate --refine` takes the
    distance from where the features are sharpest in the raw stacks (the rail is metric)."""
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    from scant_core.config import load_config, save_config
    from scant_core.evaluate import camera_errors
    from scant_core.poses import load_cameras_json
    from scant_core.project import ProjectPaths

    src, _ = realistic_scan
    root = tmp_path / "p"
    shutil.copytree(src, root, ignore=shutil.ignore_patterns("model", "cutouts"))
    paths = ProjectPaths(root)
    cfg = load_config(paths.config)
    pd = cfg.hardware.geometry.pupil_distance
    z_ref = reference_slice(cfg)
    d_true = pd.at(z_ref)
    pd.at_z0_mm += 2.0
    save_config(cfg, paths.config)
    truth, scanner = load_cameras_json(paths.gt_cameras), json.loads(paths.gt_scanner.read_text())
    scant = Path(sys.executable).with_name("scant")
    errors = {}
    for flags in ((), ("--refine",)):
        done = subprocess.run([str(scant), "poses", str(root), "--self-calibrate", *flags], capture_output=True,
                              text=True, timeout=600)
        assert done.returncode == 0, done.stderr
        errors[flags] = camera_errors(load_cameras_json(paths.cameras_json), truth, scanner)["centre_error_pct_max"]
    sc = json.loads(paths.selfcal_json.read_text())
    # Measured: 1.66 % without the focus stacks, 0.10 % with them (scale 0.9834 against 0.9839 true,
    # from 783 features; 3 slices a view).
    assert errors[()] > 1.2
    assert errors[("--refine",)] < 0.4, errors
    assert sc["distance_scale"] == pytest.approx(d_true / (d_true + 2.0), abs=0.004)
    assert sc["distance_scale_features"] > 500
    assert sc["pupil_distance_mm"]["per_z_mm"] == pd.per_z_mm  # the lead screw's steps are not rescaled
