"""Distortion carried through the COLMAP and Meshroom exports, and COLMAP's own CLI on the export.

The CLI test runs the known-pose workflow of docs/reconstruction.md (feature_extractor with the
exported image list and masks, exhaustive_matcher, point_triangulator on cameras/colmap) as a new
user would, so the export's image numbering, camera and mask names are checked by COLMAP itself.
"""

import json
import os
import shutil
import sqlite3
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from scant_core.cli import main as scant
from scant_core.geometry import distort
from scant_core.poses import COLMAP_IMAGE_LIST, COLMAP_MASKS, PoseResult, estimate_poses, write_colmap, write_sfm
from scant_core.project import ProjectPaths

COLMAP = shutil.which("colmap")
NO_COLMAP = ("COLMAP's CLI (`colmap`) is not on PATH: `make test` installs it as root, or "
             "`apt-get install colmap` (Debian/Ubuntu)")

# In a subprocess: pycolmap before cv2/Pillow breaks PNG writes (platform-notes), and it keeps
# the test process free of it. Reads a model and projects the given world points through it.
PYCOLMAP_PROJECT = """
import json, sys
import cv2, PIL.Image  # before pycolmap (platform-notes: import order)
import numpy as np
import pycolmap
rec = pycolmap.Reconstruction(sys.argv[1])
points = np.array(json.loads(sys.argv[2]), float) if len(sys.argv) > 2 else np.zeros((0, 3))
out = {"images": {}, "cameras": {}}
for cid, cam in rec.cameras.items():
    out["cameras"][str(cid)] = {"model": str(cam.model.name), "params": list(cam.params),
                                "size": [cam.width, cam.height]}
for iid, im in rec.images.items():
    T = im.cam_from_world() if callable(im.cam_from_world) else im.cam_from_world
    cam = rec.cameras[im.camera_id]
    uv = cam.img_from_cam(T * points) if len(points) else np.zeros((0, 2))
    out["images"][im.name] = {"id": int(iid), "camera_id": int(im.camera_id), "uv": np.asarray(uv).tolist(),
                              "R": T.rotation.matrix().tolist(), "t": list(T.translation)}
out["points3D"] = int(rec.num_points3D())
out["reprojection_px"] = float(rec.compute_mean_reprojection_error()) if rec.num_points3D() else None
print(json.dumps(out))
"""


def _pycolmap(folder: Path, points: np.ndarray | None = None) -> dict:
    args = [sys.executable, "-c", PYCOLMAP_PROJECT, str(folder)]
    if points is not None:
        args.append(json.dumps(points.tolist()))
    run = subprocess.run(args, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    return json.loads(run.stdout)


def _with_lens(result: PoseResult, dist, dcx=7.25, dcy=-4.5) -> PoseResult:
    """The scan's cameras with lens distortion and a principal point off the image centre."""
    views = []
    for v in result.views:
        K = v.camera.K.copy()
        K[0, 2] += dcx
        K[1, 2] += dcy
        views.append(replace(v, camera=replace(v.camera, K=K, dist=np.array(dist, float))))
    return replace(result, views=views)


def _points_in_view(cam, n=400, seed=0) -> np.ndarray:
    """World points around the specimen (mm) that the camera sees, out to the image corners."""
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-14.0, 14.0, size=(n, 3))
    uv, z = cam.project(pts)
    inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
    return pts[inside]


@pytest.mark.parametrize("dist, model", [
    ((-0.8, 1.2, 0.0012, -0.0018, 0.0), "OPENCV"),
    ((-0.8, 1.2, 0.0012, -0.0018, 150.0), "FULL_OPENCV"),  # k3 moves the corners by about a pixel
    ((0.0, 0.0, 0.0, 0.0, 0.0), "PINHOLE"),
])
def test_pycolmap_projects_world_points_through_the_export_as_the_camera_does(small_scan, tmp_path, dist, model):
    result = _with_lens(estimate_poses(small_scan), dist)
    write_colmap(result, tmp_path / "colmap")
    # Far enough out that the distortion matters: the corners move by several pixels.
    probe = result.views[0].camera
    corner = np.array([[probe.width - 0.5, probe.height - 0.5]])
    if model != "PINHOLE":
        xy = (corner - probe.K[:2, 2]) / probe.K[[0, 1], [0, 1]]
        assert np.abs((distort(xy, np.array(dist)) - xy) * probe.K[0, 0]).max() > 2.0
    points = np.concatenate([_points_in_view(v.camera, seed=i) for i, v in enumerate(result.views[:6])])
    loaded = _pycolmap(tmp_path / "colmap", points)
    assert len(loaded["cameras"]) == 1
    cam = loaded["cameras"]["1"]
    c0 = result.views[0].camera
    assert cam["model"] == model and cam["size"] == [c0.width, c0.height]
    assert np.allclose(cam["params"][:4], [c0.K[0, 0], c0.K[1, 1], c0.K[0, 2], c0.K[1, 2]])  # cx, cy from K
    lens = {"PINHOLE": [], "OPENCV": list(dist[:4]), "FULL_OPENCV": [*dist, 0.0, 0.0, 0.0]}[model]
    assert cam["params"][4:] == lens
    by_name = {Path(v.image).name: v for v in result.views}
    worst = 0.0
    for name, im in loaded["images"].items():
        ours, depth = by_name[name].camera.project(points)
        seen = depth > 0
        err = np.linalg.norm(np.array(im["uv"])[seen] - ours[seen], axis=1)
        worst = max(worst, float(err.max()))
    assert worst < 0.5, f"pycolmap's projection differs from PinholeCamera.project by up to {worst:.3f} px"
    # Numbered as COLMAP numbers them: 1..N by sorted file name, not in scan order.
    ids = sorted((im["id"], name) for name, im in loaded["images"].items())
    assert [i for i, _ in ids] == list(range(1, len(ids) + 1))
    assert [n for _, n in ids] == sorted(by_name, key=str.encode)
    assert [n for _, n in ids] != [Path(v.image).name for v in result.views]  # scan order differs here
    assert (tmp_path / "colmap" / COLMAP_IMAGE_LIST).read_text().split() == [n for _, n in ids]


@pytest.mark.parametrize("dist, kind, params", [
    ((-0.35, 1.2, 0.0, 0.0, 9.0), "radialk3", [-0.35, 1.2, 9.0]),
    ((-0.35, 1.2, 0.0012, -0.0018, 0.0), "brown", [-0.35, 1.2, 0.0, 0.0012, -0.0018]),
    ((0.0, 0.0, 0.0, 0.0, 0.0), "none", []),
])
def test_sfm_carries_the_distortion_and_the_principal_point(small_scan, tmp_path, dist, kind, params):
    result = _with_lens(estimate_poses(small_scan), dist)
    sfm = json.loads(write_sfm(result, small_scan, tmp_path / "cameras.sfm").read_text())
    intr = sfm["intrinsics"][0]
    values = [x for v in intr.values() for x in (v if isinstance(v, list) else [v])]
    assert all(isinstance(x, str) for x in values), intr  # AliceVision wants strings throughout
    assert intr["type"] == "pinhole" and intr["distortionType"] == kind
    assert [float(x) for x in intr["distortionParams"]] == params
    c0 = result.views[0].camera
    assert float(intr["principalPoint"][0]) == pytest.approx(c0.K[0, 2] - c0.width / 2)
    assert float(intr["principalPoint"][1]) == pytest.approx(c0.K[1, 2] - c0.height / 2)


@pytest.fixture()
def project_copy(small_scan, tmp_path):
    dst = tmp_path / "project"
    shutil.copytree(small_scan, dst, ignore=shutil.ignore_patterns("raw", "cutouts", "ground_truth", "cameras",
                                                                   "model", "report"))
    return dst


def test_the_export_writes_the_image_list_and_the_masks_under_colmaps_names(project_copy):
    assert scant(["poses", str(project_copy)]) == 0
    paths = ProjectPaths(project_copy)
    names = (paths.colmap_dir / COLMAP_IMAGE_LIST).read_text().split()
    assert names == sorted((p.name for p in paths.edof_images()), key=str.encode) and len(names) == 24
    masks = paths.colmap_dir / COLMAP_MASKS
    assert sorted(p.name for p in masks.iterdir()) == sorted(f"{n}.png" for n in names)
    for n in names:  # COLMAP looks for <image name>.png; the bytes are the mask's silhouette (the superset
        # the hull and the poses read, as cameras.json lists it), which masking writes beside the mask.
        grown = paths.mask_silhouette(Path(n).stem)
        assert grown.is_file() and (masks / f"{n}.png").read_bytes() == grown.read_bytes()


def _colmap(*args: str, cwd: Path) -> None:
    env = {**os.environ, "QT_QPA_PLATFORM": "offscreen"}
    run = subprocess.run([COLMAP, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=240)
    assert run.returncode == 0, (f"colmap {args[0]} failed ({run.returncode}):\n"
                                 f"{run.stdout[-3000:]}\n{run.stderr[-3000:]}")


@pytest.mark.skipif(COLMAP is None, reason=NO_COLMAP)
def test_colmaps_known_pose_workflow_triangulates_on_the_export(project_copy):
    """docs/reconstruction.md's commands, run from the project folder as written there."""
    assert scant(["poses", str(project_copy)]) == 0
    work = project_copy / "colmap_known_poses"
    (work / "sparse").mkdir(parents=True)
    db = "colmap_known_poses/database.db"
    # As documented, with one extraction thread: COLMAP then stores the images in the list's order,
    # so the export's IDs must already be the database's (what the run tripped over).
    _colmap("feature_extractor", "--database_path", db, "--image_path", "edof",
            "--image_list_path", "cameras/colmap/image-list.txt", "--ImageReader.mask_path", "cameras/colmap/masks",
            "--ImageReader.single_camera", "1", "--SiftExtraction.use_gpu", "0",
            "--SiftExtraction.num_threads", "1", cwd=project_copy)
    with sqlite3.connect(project_copy / db) as con:
        in_db = dict(con.execute("SELECT name, image_id FROM images").fetchall())
        cameras = con.execute("SELECT camera_id FROM cameras").fetchall()
    exported = {name: im["id"] for name, im in _pycolmap(ProjectPaths(project_copy).colmap_dir)["images"].items()}
    assert in_db == exported and cameras == [(1,)]
    _colmap("exhaustive_matcher", "--database_path", db, "--SiftMatching.use_gpu", "0", cwd=project_copy)
    # The command, without --clear_points: it aborted on the scan-order numbering.
    (work / "plain").mkdir()
    _colmap("point_triangulator", "--database_path", db, "--image_path", "edof", "--input_path", "cameras/colmap",
            "--output_path", "colmap_known_poses/plain", cwd=project_copy)
    # The documented one: --clear_points 1 renumbers by name, whatever order the threads stored.
    _colmap("point_triangulator", "--database_path", db, "--image_path", "edof", "--input_path", "cameras/colmap",
            "--output_path", "colmap_known_poses/sparse", "--clear_points", "1", cwd=project_copy)
    before = _pycolmap(ProjectPaths(project_copy).colmap_dir)["images"]
    for out in ("plain", "sparse"):
        model = _pycolmap(work / out)
        assert len(model["images"]) == 24
        assert model["points3D"] >= 150, model["points3D"]
        assert model["reprojection_px"] < 1.0, model["reprojection_px"]
        for name, im in model["images"].items():  # the known poses stay as exported
            assert np.allclose(im["R"], before[name]["R"], atol=1e-9) and np.allclose(im["t"], before[name]["t"])
