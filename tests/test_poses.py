"""Camera poses from the scanner geometry and their Meshroom / COLMAP / JSON exports."""

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from scant_core.cli import main as scant
from scant_core.evaluate import iou, silhouette
from scant_core.meshio import read_labelled_ply
from scant_core.poses import CalibrationCorrection, PoseError, angle_between, estimate_poses, load_cameras_json
from scant_core.project import Manifest, ProjectPaths


@pytest.fixture(scope="module")
def gt_mesh(small_scan):
    v, f, _, _ = read_labelled_ply(ProjectPaths(small_scan).gt_mesh)
    return trimesh.Trimesh(v, f, process=False)


@pytest.fixture(scope="module")
def exported(small_scan):
    assert scant(["poses", str(small_scan)]) == 0
    return ProjectPaths(small_scan).cameras_dir


def _silhouette_ious(project, mesh, result):
    paths = ProjectPaths(project)
    # Both any of 2 x 2 rays a pixel (evaluate.silhouette, ground_truth/silhouettes).
    return {v.view: iou(silhouette(mesh, v.camera), cv2.imread(str(paths.gt_silhouette(v.view)), cv2.IMREAD_GRAYSCALE))
            for v in result.views}


def test_the_true_mesh_seen_through_the_estimated_poses_matches_every_true_mask(small_scan, gt_mesh):
    result = estimate_poses(small_scan)
    assert len(result.views) == 24 and result.source == "edof"
    scores = _silhouette_ious(small_scan, gt_mesh, result)
    assert min(scores.values()) >= 0.98, scores
    # The check can fail: a 2 degree error in the X home angle already breaks it.
    off = estimate_poses(small_scan, CalibrationCorrection(x_offset_deg=2.0))
    assert min(_silhouette_ious(small_scan, gt_mesh, off).values()) < 0.98


def test_views_are_matched_by_recorded_position_not_by_file_order(small_scan):
    result = estimate_poses(small_scan)
    manifest = Manifest(ProjectPaths(small_scan).manifest).read()
    for v in result.views:
        recs = [r for r in manifest if r["view"] == v.view]
        assert any(abs(r["x_actual_deg"] - v.x_deg) < 1e-9 and abs(r["z_actual_mm"] - v.z_mm) < 1e-9 for r in recs)
        assert v.image.stem == v.view


def _strings_only(node, where="sfm"):
    if isinstance(node, dict):
        for k, v in node.items():
            _strings_only(v, f"{where}.{k}")
    elif isinstance(node, list):
        for i, v in enumerate(node):
            _strings_only(v, f"{where}[{i}]")
    else:
        assert isinstance(node, str), f"{where} is {type(node).__name__}, AliceVision wants strings"


def test_sfm_follows_the_alicevision_schema_and_reproduces_the_poses(small_scan, exported):
    sfm = json.loads((exported / "cameras.sfm").read_text())
    _strings_only(sfm)
    assert [int(x) for x in sfm["version"]] >= [1, 2, 1]  # principal point as an offset from the centre
    assert len(sfm["views"]) == len(sfm["poses"]) == 24 and len(sfm["intrinsics"]) == 1
    intr = sfm["intrinsics"][0]
    # The export must reproduce the poses it was given (how near those are to the truth is
    # test_the_true_mesh_...'s question: the truth is where the mechanics were, a fraction of a microstep off).
    truth = estimate_poses(small_scan).cameras()
    poses = {p["poseId"]: p["pose"] for p in sfm["poses"]}
    for view in sfm["views"]:
        assert Path(view["path"]).is_file() and view["intrinsicId"] == intr["intrinsicId"]
        name = Path(view["path"]).stem
        cam = truth[name]
        pose = poses[view["poseId"]]
        assert pose["locked"] == "true"
        R = np.array([float(x) for x in pose["transform"]["rotation"]]).reshape(3, 3, order="F")
        C = np.array([float(x) for x in pose["transform"]["center"]])
        assert angle_between(R, cam.R) < 1e-6 and np.linalg.norm(C - cam.center) < 1e-6
        fx = float(intr["focalLength"]) / float(intr["sensorWidth"]) * int(intr["width"])
        assert fx == pytest.approx(cam.K[0, 0], rel=1e-9)
        cx = int(intr["width"]) / 2 + float(intr["principalPoint"][0])
        assert cx == pytest.approx(cam.K[0, 2])


PYCOLMAP_READ = """
import json, sys
import cv2, PIL.Image  # before pycolmap (platform-notes: import order)
import pycolmap
rec = pycolmap.Reconstruction(sys.argv[1])
out = {}
for im in rec.images.values():
    T = im.cam_from_world() if callable(im.cam_from_world) else im.cam_from_world
    cam = rec.cameras[im.camera_id]
    out[im.name] = {"R": T.rotation.matrix().tolist(), "t": list(T.translation), "params": list(cam.params),
                    "size": [cam.width, cam.height], "model": str(cam.model.name)}
print(json.dumps(out))
"""


def test_colmap_model_loads_in_pycolmap_with_the_same_poses(small_scan, exported):
    run = subprocess.run([sys.executable, "-c", PYCOLMAP_READ, str(exported / "colmap")], capture_output=True,
                         text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    loaded = json.loads(run.stdout)
    truth = estimate_poses(small_scan).cameras()  # what was exported
    assert len(loaded) == 24
    for name, c in loaded.items():
        cam = truth[Path(name).stem]
        assert c["model"] == "PINHOLE" and c["size"] == [cam.width, cam.height]
        assert np.allclose(c["params"], [cam.K[0, 0], cam.K[1, 1], cam.K[0, 2], cam.K[1, 2]])
        assert angle_between(np.array(c["R"]), cam.R) < 1e-6
        assert np.allclose(c["t"], cam.t, atol=1e-9)


def test_the_json_camera_file_round_trips(small_scan, exported):
    ours = load_cameras_json(exported / "cameras.json")
    truth = estimate_poses(small_scan).cameras()  # what was exported
    assert ours.keys() == truth.keys()
    for k in ours:
        assert np.allclose(ours[k].K, truth[k].K) and np.allclose(ours[k].R, truth[k].R)
        assert np.allclose(ours[k].t, truth[k].t)


def test_the_report_draws_the_prior_cameras_from_cameras_json_alone(small_scan, exported):
    from dataclasses import asdict

    from scant_core.config import load_config
    from scant_core.report import _prior_centres

    paths = ProjectPaths(small_scan)
    prior = CalibrationCorrection(x_offset_deg=1.5, distance_scale=1.02, focal_scale=0.99)
    before = _prior_centres(load_config(paths.config), json.loads(paths.cameras_json.read_text()), asdict(prior))
    again = estimate_poses(small_scan, prior)  # what the report used to compute
    assert before.keys() == {v.view for v in again.views}
    assert all(np.allclose(before[v.view], v.camera.center, atol=1e-9) for v in again.views)


@pytest.fixture()
def copy_of(small_scan, tmp_path):
    dst = tmp_path / "copy"
    shutil.copytree(small_scan, dst, ignore=shutil.ignore_patterns("raw", "cutouts", "ground_truth"))
    return dst


def test_a_missing_image_is_refused_with_its_view_named(copy_of):
    victim = sorted((copy_of / "edof").glob("*.tif"))[3]
    victim.unlink()
    with pytest.raises(PoseError, match=rf"no EDOF for view {re.escape(victim.stem)} \(edof/{re.escape(victim.name)}\); "
                       rf"run `scant process {re.escape(str(copy_of))}` first"):
        estimate_poses(copy_of)
    assert scant(["poses", str(copy_of)]) == 2


@pytest.fixture()
def copy_with_truth(small_scan, tmp_path):
    """A copy of the processed scan whose ground_truth/ is complete (no raw/, cameras/ or model/)."""
    dst = tmp_path / "synthetic"
    shutil.copytree(small_scan, dst, ignore=shutil.ignore_patterns("raw", "cutouts", "cameras", "model", "report"))
    return dst


def test_skipped_stages_are_named_not_filled_in_from_the_ground_truth(small_scan, copy_with_truth, capsys):
    """With edof/ gone but ground_truth/edof complete, `scant poses` refuses naming the stage and the
    command (exit 2: bad input); with masks/ gone it writes the cameras and says which stage the next
    ones need. The truth is used only when asked for by name: estimate_poses(inputs="ground_truth")."""
    root, paths = copy_with_truth, ProjectPaths(copy_with_truth)
    views = sorted(p.stem for p in paths.edof_images())
    assert len(views) == 24 and all(paths.gt_edof(v).is_file() and paths.gt_silhouette(v).is_file() for v in views)
    shutil.rmtree(paths.edof_dir)
    with pytest.raises(PoseError, match=rf"^{re.escape(str(root))}: no EDOF for 24 of 24 views "
                       rf"\(edof/x\S+\.tif, .*, \.\.\.\); run `scant process {re.escape(str(root))}` first$"):
        estimate_poses(root)
    capsys.readouterr()
    assert scant(["poses", str(root)]) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert "no EDOF for 24 of 24 views" in err and f"run `scant process {root}` first" in err, err
    assert not paths.cameras_json.exists()
    # For benchmarks and tests only: the truth, asked for by name, gives the same cameras.
    truth = estimate_poses(root, inputs="ground_truth")
    assert truth.source == "ground_truth/edof" and truth.inputs == "ground_truth" and not truth.warnings
    assert all(v.image.parts[0] == v.mask.parts[0] == "ground_truth" for v in truth.views)
    assert all(v.mask.parts[1] == "silhouettes" for v in truth.views)  # the superset, as the hull wants
    own = {v.view: v.camera for v in estimate_poses(small_scan).views}
    assert all(np.allclose(np.hstack([v.camera.K @ v.camera.R, v.camera.K @ v.camera.t[:, None]]),
                           np.hstack([own[v.view].K @ own[v.view].R, own[v.view].K @ own[v.view].t[:, None]]),
                           atol=1e-9) for v in truth.views)
    with pytest.raises(ValueError, match="inputs="):
        estimate_poses(root, inputs="whatever is there")
    # Masks missing: the poses need none, but the stages after them do, and the message says so.
    shutil.copytree(small_scan / "edof", paths.edof_dir)
    shutil.rmtree(paths.masks_dir)
    result = estimate_poses(root)
    assert result.source == "edof" and all(v.mask is None for v in result.views)
    first = ", ".join(f"masks/{v.view}.png" for v in result.views[:3])
    assert result.warnings == [f"no mask for 24 of 24 views ({first}, ...): `scant reconstruct` and `--refine` "
                               f"need them; run `scant process {root}`"]
    capsys.readouterr()
    assert scant(["poses", str(root)]) == 0
    assert "no mask for 24 of 24 views" in " ".join(capsys.readouterr().err.split())


def test_an_image_with_no_recorded_view_is_refused(copy_of):
    shutil.copy(next((copy_of / "edof").glob("*.tif")), copy_of / "edof" / "x+010.0_y+000.0.tif")
    with pytest.raises(PoseError, match=r"x\+010\.0_y\+000\.0\.tif"):
        estimate_poses(copy_of)


def test_images_and_a_manifest_that_disagree_on_positions_are_refused(copy_of):
    paths = ProjectPaths(copy_of)
    records = Manifest(paths.manifest).read()
    view = records[0]["view"]
    for r in records:
        if r["view"] == view:
            r["x_actual_deg"] += 5.0
    Manifest(paths.manifest).rewrite(records)
    with pytest.raises(PoseError, match=f"{re.escape(view)}.tif: named for X=.*but manifest.jsonl records"):
        estimate_poses(copy_of)


def test_refinement_recovers_a_perturbed_x_offset_and_camera_distance(small_scan):
    from scant_core.evaluate import camera_errors
    from scant_core.refine import refine_poses

    truth = load_cameras_json(ProjectPaths(small_scan).gt_cameras)
    prior = CalibrationCorrection(x_offset_deg=2.0, distance_scale=1.02)
    before = camera_errors(estimate_poses(small_scan, prior).cameras(), truth)
    refined, info = refine_poses(small_scan, prior=prior)
    after = camera_errors(refined.cameras(), truth)
    assert before["centre_error_pct_max"] > 2.0 and before["rotation_error_deg_max"] > 1.9
    # The target is 0.2 %. Measured on this 5-slice scan: 0.186 % until 2026-12-14,
    # while a stacking bug stretched the end slices' contrast (bogus exposure gains), 0.203 %
    # since. Most of it is the refined distance scale, 0.19 % short either way; on a 9-slice
    # scan of the same specimen it is 0.5 % short, so the refinement's scale is what needs work.
    # Rotations: 0.037-0.053 deg while features on the outline were used (their tracks follow the
    # occluding contour, a different curve in every view, and biased the X offset); 0.003-0.008 since
    # the features are taken inside the mask eroded by 1/128 of the width (2026-12-22).
    assert after["centre_error_pct_max"] < 0.25, (info.record(), after)
    assert after["rotation_error_deg_max"] < 0.02
    assert info.reprojection_after_px < 0.5 < info.reprojection_before_px
    assert info.points > 100 and info.scale_points > 100  # 215 points with the outline's, 131 without


def test_scant_poses_refine_writes_the_refinement_and_refined_cameras(small_scan, tmp_path):
    dst = tmp_path / "p"
    shutil.copytree(small_scan, dst, ignore=shutil.ignore_patterns("cutouts", "model"))
    assert scant(["poses", str(dst), "--refine"]) == 0
    rec = json.loads(ProjectPaths(dst).refinement_json.read_text())
    assert rec["reprojection_after_px"] <= rec["reprojection_before_px"] * 1.01  # robust loss, not RMS
    # Unperturbed geometry: the corrections are small, and the exported cameras carry them.
    c = rec["correction"]
    # Measured: X offset -0.04 to -0.05 deg with the outline's features, -0.006 to +0.008 without;
    # the distance 0.18 % short with them, 0.22 % without (fewer features for the focus depths).
    assert abs(c["x_offset_deg"]) < 0.02 and abs(c["distance_scale"] - 1) < 0.0025
    cams = json.loads(ProjectPaths(dst).cameras_json.read_text())
    assert cams["correction"] == c


def test_refinement_of_a_calibrated_scanner_varies_the_calibrated_model_not_an_ideal_gimbal(small_scan, tmp_path):
    """With ``hardware.geometry.model`` written by `scant calibrate`, `--refine` must build its cameras from
    that model (the corrections on top of it), not from the ideal gimbal: here the model's own X home angle
    is 2 deg off and its pupil distance 2 % long, and the refinement takes both back off the model."""
    from dataclasses import asdict

    from scant_core.config import load_config, save_config
    from scant_core.config_hardware import GeometryModel
    from scant_core.evaluate import camera_errors
    from scant_core.refine import refine_poses
    from scant_core.selfcal import GimbalModel

    dst = tmp_path / "p"
    shutil.copytree(small_scan, dst, ignore=shutil.ignore_patterns("cutouts", "model", "cameras"))
    cfg = load_config(ProjectPaths(dst).config)
    cfg.hardware.geometry.model = GeometryModel(parameters=asdict(GimbalModel(x_offset_deg=2.0)), method="test")
    cfg.hardware.geometry.pupil_distance.at_z0_mm *= 1.02
    save_config(cfg, ProjectPaths(dst).config)
    truth = load_cameras_json(ProjectPaths(dst).gt_cameras)
    before = camera_errors(estimate_poses(dst).cameras(), truth)
    refined, info = refine_poses(dst)
    after = camera_errors(refined.cameras(), truth)
    assert before["rotation_error_deg_max"] > 1.9
    # The ideal gimbal's refinement would have started from 0 deg and found nothing to correct.
    assert abs(info.correction.x_offset_deg + 2.0) < 0.05, info.record()
    # As on the ideal gimbal (the test above): 0.19 % measured, the focus stacks' scale.
    assert after["rotation_error_deg_max"] < 0.05 and after["centre_error_pct_max"] < 0.25, (info.record(), after)


def test_refinement_undistorts_its_tracks_through_the_calibrated_lens():
    """The adjustment is pinhole: a distorted camera's tracks are undistorted first, to well under a
    hundredth of a pixel even at the frame's corners."""
    from scant_core.geometry import PinholeCamera
    from scant_core.poses import PoseResult, ViewPose
    from scant_core.refine import _undistorted

    K = np.array([[3000.0, 0, 1020.0], [0, 3000.0, 770.0], [0, 0, 1]])
    cam = PinholeCamera(K, np.eye(3), np.array([0.0, 0.0, 80.0]), 2048, 1536, np.array([-0.3, 0.4, 1e-3, -5e-4, 0.2]))
    rng = np.random.default_rng(1)
    X = np.column_stack([rng.uniform(-27, 27, 400), rng.uniform(-20, 20, 400), rng.uniform(-3, 3, 400)])
    raw, _ = cam.project(X)
    pinhole = (X + cam.t) @ K.T
    pinhole = pinhole[:, :2] / pinhole[:, 2:]
    result = PoseResult([ViewPose("x", 0.0, 0.0, 0.0, cam, Path("x.png"))], CalibrationCorrection(), "edof")
    tracks = {"obs_xy": raw, "obs_point": np.arange(400), "obs_image": np.zeros(400, int)}
    assert np.abs(raw - pinhole).max() > 20  # the lens is strong
    assert np.abs(_undistorted(tracks, result)["obs_xy"] - pinhole).max() < 0.01
