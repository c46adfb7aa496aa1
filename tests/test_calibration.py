"""Calibration from a ChArUco board on the gimbal (`scant calibrate`), on the realistic synthetic scanner."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from scant_core.calibration_target import SYNTHETIC_TARGET, CharucoTarget, TargetError, detect, write_printable


def test_the_board_scene_draws_each_corner_where_its_true_pose_puts_it():
    """Real renderer, real OpenCV detection: corners found (refined on their saddles) within a fraction of
    a pixel of the true corners projected through the true (distorted) camera, front and back."""
    from scant_core.geometry import reference_slice
    from scant_core.synthetic.camera import SyntheticCamera
    from scant_core.synthetic.demo import demo_config

    cfg = demo_config(True, 7, "charuco", "realistic")
    sc = SyntheticCamera(cfg)
    poses = sc.specimen.info["board_to_specimen"]
    z = reference_slice(cfg)
    sides = set()
    for x, y in ((0, 0), (30, 40), (-30, 200)):
        cap = sc.all_in_focus(x, y, z)
        det = detect(cap.image, SYNTHETIC_TARGET)
        assert det is not None and det.count >= 30
        R, t = (np.array(poses[det.side][k]) for k in ("R", "t"))
        uv, _ = cap.trace.camera.project(SYNTHETIC_TARGET.corners(det.side)[det.ids] @ R.T + t)
        err = np.hypot(*(uv - det.image_xy).T)
        assert np.median(err) < 0.35 and err.max() < 1.0, (x, y, err.max())  # unbiased; aliasing at 640 px
        sides.add(det.side)
    assert sides == {"front", "back"}
    # Edge-on, nothing is found rather than something wrong.
    assert detect(sc.all_in_focus(0, 90, z).image, SYNTHETIC_TARGET) is None


def test_a_board_that_cannot_exist_is_refused_and_the_printable_one_has_its_size(tmp_path):
    import cv2

    with pytest.raises(TargetError, match="marker_mm"):
        CharucoTarget(square_mm=2.0, marker_mm=2.0)
    with pytest.raises(TargetError, match="dictionary"):
        CharucoTarget(dictionary="DICT_9X9_1")
    with pytest.raises(TargetError, match="holds 50 markers"):
        CharucoTarget(dictionary="DICT_4X4_50", back_first_id=31)
    png = write_printable(SYNTHETIC_TARGET, tmp_path / "board.png", dpi=600)
    img = cv2.imread(str(png), cv2.IMREAD_GRAYSCALE)
    ppm = 600 / 25.4
    w, h = SYNTHETIC_TARGET.size_mm
    m = 2 * round(SYNTHETIC_TARGET.square_mm * ppm)
    assert img.shape[0] == round(h * ppm) + m
    # The printed pattern is found again, with every corner.
    det = detect(cv2.cvtColor(img[:, : round(w * ppm) + m], cv2.COLOR_GRAY2RGB), SYNTHETIC_TARGET)
    assert det.side == "front" and det.count == (SYNTHETIC_TARGET.squares[0] - 1) * (SYNTHETIC_TARGET.squares[1] - 1)


def test_approach_directions_follow_the_capture_order():
    from scant_core.calibrate import approach_signs

    recs = [{"view": f"v{i}", "slice": "s", "x_deg": x, "y_deg": y}
            for i, (x, y) in enumerate([(0, 0), (0, 90), (0, 180), (30, 0), (30, 90)])]
    s = approach_signs(recs)
    assert [s[(f"v{i}", "s")] for i in range(5)] == [(0, 0), (0, 1), (0, 1), (1, -1), (1, 1)]


@pytest.fixture(scope="module")
def board_scan(tmp_path_factory):
    """The quick board scan on the realistic scanner: 3 pitches x 8 yaws x 6 slices at 640 x 480, stacked."""
    from scant_core.synthetic.demo import demo_config
    from scant_core.synthetic.scan import simulate_scan

    cfg = demo_config(True, 5, "charuco", "realistic")
    root = tmp_path_factory.mktemp("board")
    simulate_scan(cfg, root)
    return root


def test_scant_calibrate_recovers_the_scanner_and_poses_use_it(board_scan, tmp_path):
    from scant_core.config import load_config, save_config
    from scant_core.evaluate import camera_errors, evaluate_project
    from scant_core.poses import estimate_poses, load_cameras_json
    from scant_core.project import ProjectPaths
    from scant_core.synthetic.demo import demo_config

    paths = ProjectPaths(board_scan)
    assert load_config(paths.config).hardware.geometry.calibrated is False
    truth_cams = load_cameras_json(paths.gt_cameras)
    scanner = json.loads(paths.gt_scanner.read_text())
    ideal = camera_errors(estimate_poses(board_scan).cameras(), truth_cams, scanner)
    # A second config (the scanner's own, for the scans to come) receives the calibration too.
    other = tmp_path / "scanner.yaml"
    save_config(demo_config(True, 5, "arthropod", "realistic"), other)
    scant = Path(sys.executable).with_name("scant")
    done = subprocess.run([str(scant), "calibrate", str(board_scan), "--write-to", str(other), "--json"],
                          capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr
    rec = json.loads(done.stdout.strip().splitlines()[-1])
    assert rec["reprojection_px"] < 0.5 and rec["views"] >= 16 and rec["slices"] > 0
    for cfg_path in (paths.config, other):
        geo = load_config(cfg_path).hardware.geometry
        assert geo.calibrated and geo.model is not None and geo.model.sigma["log_focal"] > 0
    ev = evaluate_project(board_scan)["calibration"]
    assert abs(ev["focal_error_pct"]) < 0.5, ev
    # 3 px at 640 px wide: the 2 px is not met on every scan (docs/calibration.md: the principal
    # point trades with the camera's tilt at a narrow field; 2.2 px here with captures weighted by their
    # own scatter, 4.2 px with equal weights; 3.0 px on the 1024 px, 60-view board scan).
    assert ev["principal_point_error_px"] < 3.0, ev
    assert ev["x_axis_error_deg"] < 0.1 and ev["y_axis_error_deg"] < 0.1, ev
    assert ev["distortion_error_px_max"] < 1.0, ev
    # Poses now come from the calibrated model, and are far nearer the truth than the ideal gimbal's.
    cal = camera_errors(estimate_poses(board_scan).cameras(), truth_cams, scanner)
    assert cal["centre_error_pct_max"] < 0.5 * ideal["centre_error_pct_max"], (cal, ideal)
    assert cal["centre_error_pct_max"] < 0.4, cal


def test_calibrate_names_what_is_wrong(tmp_path):
    from scant_core.config import save_config
    from scant_core.synthetic.demo import demo_config

    scant = Path(sys.executable).with_name("scant")
    # A config for another camera is refused before anything is measured or written.
    board = tmp_path / "board"
    board.mkdir()
    save_config(demo_config(True, 5, "charuco", "realistic"), board / "scan.yaml")
    other_cfg = demo_config(False, 5, "arthropod", "realistic")
    save_config(other_cfg, tmp_path / "other.yaml")
    before = (tmp_path / "other.yaml").read_text()
    done = subprocess.run([str(scant), "calibrate", str(board), "--write-to", str(tmp_path / "other.yaml")],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "other.yaml" in done.stderr and "width_px 1024" in done.stderr, done.stderr
    assert (tmp_path / "other.yaml").read_text() == before and not (board / "calibration").exists()
    done = subprocess.run([str(scant), "calibrate", str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "not a scan project" in done.stderr
    done = subprocess.run([str(scant), "calibrate", str(tmp_path), "--squares", "9by7"], capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 2 and "--squares" in done.stderr
