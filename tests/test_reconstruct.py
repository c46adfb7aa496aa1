"""Reconstruction on the CPU: visual hull, photo-consistency, clean-up, texture, exports, evaluation."""

import json
import shutil

import cv2
import numpy as np
import pytest
import trimesh

from scant_core.cli import main as scant
from scant_core.evaluate import mesh_scores
from scant_core.meshio import read_labelled_ply
from scant_core.poses import estimate_poses
from scant_core.project import ProjectPaths
from scant_core.reconstruct.hull import HullOptions, ReconstructionError, visual_hull
from scant_core.reconstruct.photo import PhotoView, refine_surface


@pytest.fixture(scope="module")
def truth(small_scan):
    v, f, labels, names = read_labelled_ply(ProjectPaths(small_scan).gt_mesh)
    return trimesh.Trimesh(v, f, process=False), labels, names


@pytest.fixture(scope="module")
def inputs(small_scan):
    poses = estimate_poses(small_scan)
    masks = [cv2.imread(str(small_scan / v.mask), cv2.IMREAD_GRAYSCALE) for v in poses.views]
    return poses, masks


@pytest.fixture(scope="module")
def reconstructed(small_model):
    return small_model / "model"


def test_hull_contains_the_specimen_and_fits_it_closely(small_scan, inputs, truth):
    # The true masks: this tests the carving; what our masks miss (sub-pixel tarsi at 512 px) is
    # the masking's business, and the end-to-end tests below score it.
    poses, _ = inputs
    masks = [cv2.imread(str(ProjectPaths(small_scan).gt_mask(v.view)), cv2.IMREAD_GRAYSCALE) for v in poses.views]
    mesh, labels, names = truth
    from scant_core.reconstruct.cleanup import CleanupOptions, clean_mesh

    hull = visual_hull([v.camera for v in poses.views], masks, HullOptions(resolution=256))
    c = clean_mesh(hull.vertices, hull.faces, CleanupOptions(taubin_steps=0, target_faces=0))
    h = trimesh.Trimesh(c.vertices, c.faces)
    assert h.is_watertight
    # A visual hull is a superset: true surface points (away from the pin the frame cuts) lie inside.
    pin = names.index("pin")
    pts, face = trimesh.sample.sample_surface(mesh, 4000, seed=3)
    pts = pts[np.asarray(labels)[face] != pin]
    from scant_core.evaluate import surface_distances

    inside = h.contains(pts)
    d = surface_distances(pts, h)
    assert np.mean(d < 2 * hull.voxel_mm) > 0.55  # most of the truth is on the hull (rims) ...
    assert inside.mean() > 0.995 and np.percentile(d[~inside], 99) < 2 * hull.voxel_mm  # ... none far outside


def test_photo_consistency_moves_the_hull_towards_the_truth(small_scan, inputs, truth):
    from scant_core.project import read_image
    from scant_core.reconstruct.cleanup import CleanupOptions, clean_mesh

    poses, masks = inputs
    mesh, labels, names = truth
    hull = visual_hull([v.camera for v in poses.views], masks, HullOptions(resolution=256))
    c = clean_mesh(hull.vertices, hull.faces, CleanupOptions(target_faces=30000))
    views = []
    for v, m in zip(poses.views, masks):
        g = cv2.cvtColor(read_image(small_scan / v.image), cv2.COLOR_RGB2GRAY).astype(np.float32)
        views.append(PhotoView(v.camera, g / g.max(), cv2.dilate(m, np.ones((5, 5), np.uint8)) > 0))
    refined = refine_surface(c.vertices, c.faces, views)
    before = mesh_scores(trimesh.Trimesh(c.vertices, c.faces), mesh, 0.1, truth_labels=labels, label_names=names)
    after = mesh_scores(trimesh.Trimesh(refined.vertices, refined.faces), mesh, 0.1, truth_labels=labels,
                        label_names=names)
    assert after["f_score"] > before["f_score"] + 0.05, (before["f_score"], after["f_score"])
    assert abs(after["volume_error"]) < abs(before["volume_error"])
    assert trimesh.Trimesh(refined.vertices, refined.faces).is_watertight


def test_reconstruction_is_watertight_textured_in_mm_and_roughly_right(reconstructed, truth):
    for name in ("specimen.glb", "specimen.obj", "specimen.mtl", "specimen.png", "specimen.ply",
                 "reconstruction.json"):
        assert (reconstructed / name).stat().st_size > 0, name
    glb = trimesh.load(reconstructed / "specimen.glb", force="mesh")
    assert isinstance(glb.visual, trimesh.visual.TextureVisuals) and glb.visual.material.baseColorTexture
    tex = np.asarray(glb.visual.material.baseColorTexture.convert("RGB"))
    assert tex.shape[0] >= 1024 and np.count_nonzero(tex.max(axis=2) == 0) == 0  # no black texels anywhere
    ply = trimesh.load(reconstructed / "specimen.ply", process=False, force="mesh")
    merged = trimesh.Trimesh(ply.vertices, ply.faces, process=True)
    assert merged.is_watertight
    mesh, labels, names = truth
    # Millimetres: the model spans what the specimen spans (the pin is cut at the frame).
    assert abs(merged.extents[0] - mesh.extents[0]) / mesh.extents[0] < 0.1
    rec = json.loads((reconstructed / "reconstruction.json").read_text())
    assert rec["watertight"] and rec["units"] == "mm" and rec["texture"]["coverage"] > 0.7


def test_evaluation_scores_the_model_and_finds_every_leg_and_antenna(small_scan, reconstructed):
    assert scant(["evaluate", str(small_scan)]) == 0
    ev = json.loads((small_scan / "model" / "evaluation.json").read_text())
    m = ev["mesh"]
    assert m["tau_mm"] == pytest.approx(0.005 * m["specimen_length_mm"])
    # Loose bounds for 24 views at 512 x 384 (the 72-view benchmark holds the real targets).
    assert m["f_score"] > 0.6 and m["accuracy_mm"] < 0.25 and abs(m["volume_error"]) < 0.2
    parts = m["thin_completeness"]
    for prefix in ("leg_front_left", "leg_front_right", "leg_middle_left", "leg_middle_right", "leg_hind_left",
                   "leg_hind_right", "antenna_left", "antenna_right"):
        assert max(v for k, v in parts.items() if k.startswith(prefix)) > 0.5, prefix
    assert ev["cameras"]["centre_error_mm_max"] < 1e-6


def test_the_score_tells_a_wrong_model_apart(small_scan, reconstructed, truth):
    mesh, labels, names = truth
    ply = trimesh.load(reconstructed / "specimen.ply", process=False, force="mesh")
    good = mesh_scores(ply, mesh, 0.1, truth_labels=labels, label_names=names)
    shifted = ply.copy()
    shifted.apply_translation([0.3, 0, 0])
    bad = mesh_scores(shifted, mesh, 0.1, truth_labels=labels, label_names=names)
    assert bad["f_score"] < good["f_score"] - 0.2


def test_bad_inputs_are_clear_errors(small_scan, tmp_path, inputs):
    poses, masks = inputs
    with pytest.raises(ReconstructionError, match="2 cameras but 1 masks"):
        visual_hull([v.camera for v in poses.views[:2]], masks[:1])
    with pytest.raises(ReconstructionError, match="mask is 10 x 10 px"):
        visual_hull([v.camera for v in poses.views[:2]], [np.zeros((10, 10), np.uint8)] * 2)
    with pytest.raises(ReconstructionError, match="leave nothing"):
        visual_hull([v.camera for v in poses.views[:3]], [np.zeros_like(m) for m in masks[:3]])
    dst = tmp_path / "p"
    shutil.copytree(small_scan, dst, ignore=shutil.ignore_patterns("raw", "ground_truth", "model"))
    victim = sorted((dst / "masks").glob("*.png"))[0]
    victim.write_bytes(b"not a png")
    assert scant(["reconstruct", str(dst), "--hull-only"]) == 2


def test_gauge_steps_are_measured_by_plane_fits_on_the_tread_tops():
    from scant_core.evaluate import gauge_steps
    from scant_core.synthetic.specimen import make_gauge_blocks

    sp = make_gauge_blocks()
    truth = trimesh.Trimesh(sp.vertices, sp.faces, process=False)
    exact = gauge_steps(truth, truth, sp.labels, sp.label_names, sp.info["steps_mm"])
    assert [round(s["measured_mm"], 9) for s in exact] == [0.5, 0.1, 0.05]
    # A remeshed, noisy copy (10 um surface noise, a 0.05 deg tilt): the plane fits average the noise out.
    noisy = truth.subdivide_to_size(0.1)
    rng = np.random.default_rng(0)
    noisy.vertices += rng.normal(0, 0.010, noisy.vertices.shape)
    noisy.apply_transform(trimesh.transformations.rotation_matrix(np.radians(0.05), [1, 0, 0]))
    steps = gauge_steps(noisy, truth, sp.labels, sp.label_names, sp.info["steps_mm"])
    assert all(abs(s["error_um"]) < 3 for s in steps), steps
    # ... and a mesh without the step (the tread lowered) is measured as such.
    flat = truth.copy()
    tread = sp.label_names.index("tread_3")
    top = np.unique(truth.faces[np.asarray(sp.labels) == tread])
    flat.vertices[top, 2] -= 0.05
    assert abs(gauge_steps(flat, truth, sp.labels, sp.label_names, sp.info["steps_mm"])[2]["measured_mm"]) < 1e-6
