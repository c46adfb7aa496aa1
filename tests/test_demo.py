"""`make demo` writes the project-folder layout, and its ground truth agrees with itself."""

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from scant_core.synthetic.demo import demo_config
from scant_core.config import load_config
from scant_core.meshio import read_labelled_ply
from scant_core.project import Manifest, ProjectPaths, parse_slice_name, parse_view_name, read_image, view_name

ROOT = Path(__file__).resolve().parents[1]
# The venv running the tests (`make test-latest` runs them from .venv-latest).
SCANT = str(Path(sys.executable).with_name("scant"))


@pytest.fixture(scope="module")
def project(quick_demo):
    return quick_demo


def test_demo_writes_the_project_layout(project):
    out, log = project
    paths = ProjectPaths(out)
    cfg = load_config(paths.config)
    assert cfg == demo_config(quick=True, seed=0, scene="arthropod")
    views = [view_name(x, y) for x, y in cfg.views()]
    slices = cfg.slices()
    assert sorted(p.name for p in paths.raw.iterdir()) == sorted(views)
    records = Manifest(paths.manifest).read()
    assert len(records) == len(views) * len(slices)
    for rec in records:
        f = out / rec["file"]
        assert f.is_file() and f.parent.name == rec["view"]
        assert parse_view_name(rec["view"]) == (rec["x_deg"], rec["y_deg"])
        assert parse_slice_name(f.name) == pytest.approx(rec["z_mm"])
        assert rec["z_steps"] == cfg.hardware.z.to_microsteps(rec["z_mm"])
    img = read_image(out / records[0]["file"])
    assert img.shape == (cfg.camera.height_px, cfg.camera.width_px, 3) and img.dtype == np.uint8
    # Scan order: X outer, Y inner, Z innermost.
    assert [r["view"] for r in records[:: len(slices)]] == views
    gt = paths.ground_truth
    for v in views:
        assert paths.gt_edof(v).is_file() and paths.gt_mask(v).is_file() and paths.gt_depth(v).is_file()
        assert paths.gt_silhouette(v).is_file()
    assert paths.gt_mesh.is_file() and paths.gt_cameras.is_file()
    spec = json.loads(paths.gt_specimen.read_text())
    assert spec["kind"] == "arthropod" and "leg_hind_left" in spec["joints"]
    assert spec["labels"] == read_labelled_ply(paths.gt_mesh)[3]
    cams = json.loads(paths.gt_cameras.read_text())
    assert [c["view"] for c in cams["views"]] == views
    assert "wrote" in log and str(out) in log.replace("\n", "")
    assert (gt / "edof").is_dir()


def test_ground_truth_files_agree(project):
    out, _ = project
    paths = ProjectPaths(out)
    cams = json.loads(paths.gt_cameras.read_text())
    for entry in cams["views"]:
        v = entry["view"]
        mask = cv2.imread(str(paths.gt_mask(v)), cv2.IMREAD_UNCHANGED)
        silhouette = cv2.imread(str(paths.gt_silhouette(v)), cv2.IMREAD_UNCHANGED)
        depth = np.load(paths.gt_depth(v))
        labels = cv2.imread(str(paths.gt_labels(v)), cv2.IMREAD_UNCHANGED)
        assert set(np.unique(mask)) <= {0, 255} and set(np.unique(silhouette)) <= {0, 255}
        # Depth and labels are the silhouette's; the coverage >= 1/2 mask lies inside it, a visible
        # rim short of it (the pixels covered by a quarter).
        assert np.array_equal(silhouette == 255, np.isfinite(depth))
        assert np.array_equal(silhouette == 255, labels != 255)
        assert not np.any((mask == 255) & (silhouette == 0))
        assert 0.01 * (silhouette == 255).sum() < ((silhouette == 255) & (mask == 0)).sum() < 0.2 * (mask == 255).sum()
        assert np.nanmin(depth) > 0
        edof = read_image(paths.gt_edof(v))
        assert edof.shape[:2] == mask.shape == silhouette.shape


def test_mesh_vertices_project_inside_the_silhouette(project):
    out, _ = project
    paths = ProjectPaths(out)
    verts, faces, labels, names = read_labelled_ply(paths.gt_mesh)
    assert "pin" in names and len(labels) == len(faces)
    tm = trimesh.load(paths.gt_mesh, process=False)  # any PLY reader gets the geometry
    np.testing.assert_allclose(np.asarray(tm.vertices), verts, atol=1e-5)
    body = np.unique(faces[labels != names.index("pin")])
    cams = json.loads(paths.gt_cameras.read_text())
    for entry in cams["views"]:
        c = entry["camera"]
        K, R, t = np.array(c["K"]), np.array(c["R"]), np.array(c["t"])
        # The silhouette (any of 2 x 2 rays): the half-coverage mask leaves out a leg's quarter-covered rim.
        mask = cv2.imread(str(paths.gt_silhouette(entry["view"])), cv2.IMREAD_UNCHANGED) > 0
        # A vertex on the silhouette may sit just outside the pixel centres.
        grown = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        pc = verts @ R.T + t
        uv = pc[:, :2] / pc[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]
        ij = np.floor(uv).astype(int)
        inside = (ij[:, 0] >= 0) & (ij[:, 0] < c["width"]) & (ij[:, 1] >= 0) & (ij[:, 1] < c["height"])
        assert inside[body].all(), f"{entry['view']}: the specimen leaves the frame"
        hits = grown[ij[inside, 1], ij[inside, 0]]
        assert hits.all(), f"{entry['view']}: {np.sum(~hits)} vertices project outside the silhouette"


def test_demo_refuses_to_overwrite_a_scan(project):
    out, _ = project
    run = subprocess.run([SCANT, "demo", "--quick", "--out", str(out)],
                         capture_output=True, text=True)
    assert run.returncode == 2
    assert f"{out}: already holds a scan" in " ".join(run.stderr.split())


def test_overwrite_never_touches_real_captures(tmp_path):
    from scant_core.synthetic.scan import render_synthetic_scan

    cfg = demo_config(quick=True, seed=0, scene="arthropod")
    paths = ProjectPaths(tmp_path)
    real = paths.raw_image("x+000.0_y+000.0", "z-050.000")
    real.parent.mkdir(parents=True)
    real.write_bytes(b"a real capture")
    Manifest(paths.manifest).append({"view": "x+000.0_y+000.0", "slice": "z-050.000", "camera": "FLIR BFS"})
    with pytest.raises(FileExistsError, match="holds 1 real captures"):
        render_synthetic_scan(cfg, tmp_path, workers=1, overwrite=True)
    assert real.read_bytes() == b"a real capture"


def test_demo_ends_with_edof_images_better_than_their_reference_slice(project):
    out, _ = project
    paths = ProjectPaths(out)
    cams = json.loads(paths.gt_cameras.read_text())
    gains = []
    for entry in cams["views"]:
        v = entry["view"]
        edof = read_image(paths.edof_image(v))
        depth = cv2.imread(str(paths.depth_map(v)), cv2.IMREAD_UNCHANGED)
        rec = json.loads(paths.edof_record(v).read_text())
        gt = read_image(paths.gt_edof(v)).astype(float)
        ref_file = out / "raw" / v / f"{entry['slices'][rec['reference']]['slice']}.tif"
        psnr = lambda a: 10 * np.log10(255**2 / np.mean((a.astype(float) - gt) ** 2))  # noqa: E731
        gains.append(psnr(edof) - psnr(read_image(ref_file)))
        assert edof.shape == gt.shape and depth.shape == gt.shape[:2]
        assert rec["view"] == v and len(rec["slices"]) == 6
    assert np.mean(gains) > 1.0, gains  # fusing the stack beats its best-aligned slice on average


def test_process_skips_done_views_and_redoes_on_force(project):
    out, _ = project
    scant = SCANT
    run = subprocess.run([scant, "process", str(out)], capture_output=True, text=True)
    assert run.returncode == 0 and "0 views stacked (edof/), 0 masked and tagged (masks/, cutouts/), 8 already done" in " ".join(run.stderr.split())
    first = out / "edof" / "x+020.0_y+000.0.tif"
    before = first.stat().st_mtime_ns
    run = subprocess.run([scant, "process", str(out), "--force"], capture_output=True, text=True)
    assert run.returncode == 0 and "8 views stacked" in " ".join(run.stderr.split())
    assert first.stat().st_mtime_ns > before


def test_demo_ends_with_masks_and_cutouts_that_match_ground_truth(project):
    from scant_core.evaluate import mask_scores
    from scant_core.metadata import read_metadata

    out, _ = project
    paths = ProjectPaths(out)
    cfg = load_config(paths.config)
    names = json.loads(paths.gt_specimen.read_text())["labels"]
    listed_masks = {e["view"]: e["mask"] for e in json.loads(paths.cameras_json.read_text())["views"]}
    ious = []
    for x, y in cfg.views():
        v = view_name(x, y)
        mask = cv2.imread(str(paths.mask(v)), cv2.IMREAD_UNCHANGED)
        truth = cv2.imread(str(paths.gt_mask(v)), cv2.IMREAD_UNCHANGED)
        labels = cv2.imread(str(paths.gt_labels(v)), cv2.IMREAD_UNCHANGED).astype(np.int16)
        scores = mask_scores(mask, truth, labels, names)
        # Against coverage >= 1/2 (since 2026-12-22): measured 0.945-0.983 on the eight views, the
        # masks 1-5 % larger than the truth (the stacked EDOFs' outlines are soft); before, 0.3 against
        # any of 2 x 2 rays, the silhouette's 0.957-0.987 now.
        assert scores["iou"] > 0.94 and scores["thin_recall"] > 0.9, (v, scores)
        ious.append(scores["iou"])
        cut = read_image(paths.cutout_png(v))
        cross = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
        inner, outer = cv2.erode(mask, cross) > 0, cv2.dilate(mask, cross) > 0
        # Alpha is the mask, soft only in the one-pixel band round its outline (matting).
        assert cut.shape[2] == 4 and (cut[:, :, 3][inner] == 255).all() and (cut[:, :, 3][~outer] == 0).all()
        assert paths.cutout_jpg(v).is_file()
        rec = json.loads(paths.mask_record(v).read_text())
        assert rec["source"] == f"edof/{v}.tif"
        # The silhouette beside it: a superset, and what the cameras list for the hull.
        sil = cv2.imread(str(paths.mask_silhouette(v)), cv2.IMREAD_UNCHANGED)
        assert rec["silhouette"] == f"masks/{v}.silhouette.png" and not np.any((mask > 0) & (sil == 0))
        assert listed_masks[v] == f"masks/{v}.silhouette.png"
    assert np.mean(ious) > 0.965, ious
    assert paths.masks() == sorted(paths.mask(view_name(x, y)) for x, y in cfg.views())
    tags = read_metadata(paths.edof_image(v))
    assert tags["IFD0:Make"] == cfg.camera.make and tags["ExifIFD:SerialNumber"] == cfg.camera.serial


def test_demo_ends_with_cameras_a_textured_model_and_its_evaluation(project):
    root, _ = project
    for name in ("cameras/cameras.json", "cameras/cameras.sfm", "cameras/colmap/images.txt", "model/specimen.glb",
                 "model/specimen.obj", "model/specimen.png", "model/specimen.ply", "model/evaluation.json"):
        assert (root / name).is_file(), name
    ev = json.loads((root / "model" / "evaluation.json").read_text())
    # Eight views of the quick demo make a coarse model; it must still be the specimen, in mm.
    assert ev["mesh"]["f_score"] > 0.3 and ev["mesh"]["watertight"]
    # The demo ran its own stages: cameras from its stacks and masks, not from ground_truth/ ...
    cams = json.loads((root / "cameras" / "cameras.json").read_text())
    assert cams["images"] == "edof" and all(v["mask"].startswith("masks/") for v in cams["views"])
    # ... and its texture, baked from them, is scored against the true all-in-focus images.
    assert ev["texture"]["against"] == "ground_truth/edof" and ev["texture"]["samples"] > 1000
    assert ev["texture"]["colour_error_mean"] < 12  # measured 6.7 (median 2.6); the baking alone: 3.0
    assert ev["masks"]["views"] == 8 and ev["masks"]["iou_mean"] > 0.9
    # The ideal scanner: estimated from the recorded positions, the truth from where the mechanics were
    # (the home switch trips between microsteps): apart by a fraction of a microstep, 0.225 deg on X.
    assert ev["cameras"]["centre_error_mm_max"] < 0.01 and ev["cameras"]["rotation_error_deg_max"] < 0.01
    glb = trimesh.load(root / "model" / "specimen.glb", force="mesh")
    truth = trimesh.Trimesh(*read_labelled_ply(root / "ground_truth" / "specimen.ply")[:2], process=False)
    assert abs(1000 * glb.extents[0] / truth.extents[0] - 1) < 0.15  # the GLB in metres, the truth in mm
