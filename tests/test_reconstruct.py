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
    return ProjectPaths(small_model).model_dir


def test_hull_contains_the_specimen_and_fits_it_closely(small_scan, inputs, truth):
    # The true silhouettes: this tests the carving; what our masks miss (sub-pixel tarsi at 512 px) is
    # the masking's business, and the end-to-end tests below score it.
    poses, _ = inputs
    masks = [cv2.imread(str(ProjectPaths(small_scan).gt_silhouette(v.view)), cv2.IMREAD_GRAYSCALE)
             for v in poses.views]
    mesh, labels, names = truth
    from scant_core.reconstruct.cleanup import CleanupOptions, clean_mesh

    hull = visual_hull([v.camera for v in poses.views], masks, HullOptions(resolution=256))
    c = clean_mesh(hull.vertices, hull.faces, CleanupOptions(taubin_steps=0, target_faces=0))
    # As written: the clean-up splits a pinched vertex into copies, one per sheet, so every edge has
    # two faces; merging them by position (trimesh's default processing) would join the sheets again.
    h = trimesh.Trimesh(c.vertices, c.faces, process=False)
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


def _truth_points(truth, n=4000, seed=3):
    mesh, labels, names = truth
    pts, face = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return pts[np.asarray(labels)[face] != names.index("pin")]  # the pin runs out of the frame


def test_what_a_view_does_not_frame_is_not_carved_by_it(small_scan, truth):
    # At steep pitches the abdomen's tip can leave the frame; that view must not cut it off.
    import dataclasses

    from scant_core.evaluate import surface_distances

    poses = estimate_poses(small_scan)
    # The true silhouettes on purpose, as above: this tests the carving, not the masking.
    masks = [cv2.imread(str(ProjectPaths(small_scan).gt_silhouette(v.view)), cv2.IMREAD_GRAYSCALE)
             for v in poses.views]
    cams = [v.camera for v in poses.views]
    c0, w = cams[0], cams[0].width
    # The same camera with its frame moved half a width to the right: the left half of the
    # specimen it saw is now outside the frame.
    K = c0.K.copy()
    K[0, 2] -= w // 2
    cams[0] = dataclasses.replace(c0, K=K)
    m0 = np.zeros_like(masks[0])
    m0[:, : w - w // 2] = masks[0][:, w // 2:]
    assert masks[0][:, : w // 2].any()  # something really left the frame
    masks[0] = m0
    hull = visual_hull(cams, masks, HullOptions(resolution=256))
    h = trimesh.Trimesh(hull.vertices, hull.faces)
    pts = _truth_points(truth)
    inside = h.contains(pts) | (surface_distances(pts, h) < 2 * hull.voxel_mm)
    assert inside.mean() > 0.995, inside.mean()


@pytest.fixture(scope="module")
def cup_views():
    """A textured block with a round pocket in its top, seen from 32 gimbal views (all in focus).

    No silhouette ever shows the pocket, so the visual hull fills it; the views from above
    look into it.
    """
    from conftest import small_scan_config

    from scant_core.synthetic import SyntheticCamera
    from scant_core.synthetic.specimen import Material, Specimen

    cfg = small_scan_config(views_x=(-40.0, 50.0, 30.0), step_y=45.0, size=(512, 384), slices=3)
    pocket = trimesh.creation.cylinder(radius=3.0, height=5.0, sections=48).apply_translation([0, 0, 4.0])
    cup = trimesh.creation.box(extents=[12.0, 12.0, 8.0]).difference(pocket)
    sp = Specimen(np.asarray(cup.vertices), np.asarray(cup.faces), np.zeros(len(cup.faces), int), ["block"],
                  [Material((0.40, 0.28, 0.16), contrast=0.65, frequency=1.0)])
    sc = SyntheticCamera(cfg, sp)
    z = cfg.slices()[1]
    cams, greys, masks = [], [], []
    for x in (-40.0, -10.0, 20.0, 50.0):
        for y in np.arange(0.0, 360.0, 45.0):
            cam = sc.camera(x, y, z)
            img = sc.all_in_focus(x, y, z).image
            cams.append(cam)
            greys.append(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float32) / np.iinfo(img.dtype).max)
            masks.append(sc.coverage(cam, samples=1)[0])
    return cup, cams, greys, masks


# The default refines the sweep's depth field with windows on its own shape and carves only what a
# neighbour's own depth map agrees on (the cross-check, with best-one scores at 0.5); the sweep
# alone, and the stricter photometric tests without the cross-check (the default before it), must
# keep the matter too.
@pytest.mark.parametrize("variant", [{}, {"refine_iterations": 0},
                                     {"cross_check": False, "score_views": 2, "min_ncc": 0.7},
                                     {"inner_votes": 2}],
                         ids=["default", "sweep-only", "no-cross-check", "two-votes-when-smooth"])
def test_free_space_carving_opens_what_silhouettes_cannot_see_and_keeps_the_matter(cup_views, variant):
    from scant_core.evaluate import surface_distances
    from scant_core.reconstruct.carve import CarveOptions, CarveView, carve_free_space
    from scant_core.reconstruct.hull import field_to_mesh, hull_field

    cup, cams, greys, masks = cup_views
    hf = hull_field(cams, masks, HullOptions(resolution=128))
    # The default search (8 % of the box) suits an insect's concavities; this pocket is 2.5 mm
    # deep, and deeper along an oblique ray.
    carved = carve_free_space(hf, [CarveView(c, g, m) for c, g, m in zip(cams, greys, masks)],
                              CarveOptions(search_mm=6.0, **variant))
    inside = hf.values < 0
    gone = inside & (carved.field.values >= 0)
    centres = hf.centres(np.argwhere(inside))
    was_carved = gone[inside]
    # The pocket (radius 3, floor 1.5 mm below the top at z = 4): most of it is opened ...
    r = np.hypot(centres[:, 0], centres[:, 1])
    in_pocket = (r < 2.8) & (centres[:, 2] > 1.5 + 2 * hf.voxel_mm) & (centres[:, 2] < 4.0)
    assert in_pocket.sum() > 1000 and was_carved[in_pocket].mean() > 0.5, was_carved[in_pocket].mean()
    # ... and almost nothing of the block: what was carved is empty in truth, at most a voxel and a
    # half short of the true surface. (With two votes from a window on one smooth stretch of the hull
    # the pocket opens 95 -> 98.5 %, and 1.4 % of the carved cells, against 0.2 %, lie inside the
    # block, all within 1.4 voxels of its surface.)
    cut = centres[was_carved]
    real = cup.contains(cut)
    assert real.mean() < (0.02 if variant.get("inner_votes", 1) > 1 else 0.01), real.mean()
    assert np.all(surface_distances(cut[real], cup) < 1.5 * hf.voxel_mm)
    v_hull = trimesh.Trimesh(*field_to_mesh(hf)).volume
    v_carved = trimesh.Trimesh(*field_to_mesh(carved.field)).volume
    assert v_carved - cup.volume < 0.8 * (v_hull - cup.volume)
    assert carved.rounds[0]["carved_cells"] == int(gone.sum())


def test_cross_check_supports_a_depth_a_neighbour_agrees_on_and_not_one_it_does_not(cup_views):
    """The geometric cross-check: a pixel's matched surface is supported where a neighbour's own
    map puts its surface at the same 3D point, and not where the pixel's depth is a few steps off."""
    from scant_core.reconstruct.carve import CarveOptions, CarveView, _cross_support, _DepthMap, _Work

    cup, cams, greys, masks = cup_views
    i, j = 8, 9  # one ring (pitch -10), 45 degrees apart in yaw
    works = [_Work(CarveView(c, g, m), 1.0) for c, g, m in zip(cams, greys, masks)]
    maps = {}
    for k in (i, j):
        w = works[k]
        vv, uu = np.nonzero(w.mask)
        d = w.rays(uu.astype(float), vv.astype(float))
        loc, ray, _ = cup.ray.intersects_location(np.repeat(w.center[None], len(uu), 0),
                                                   d / np.linalg.norm(d, axis=1, keepdims=True), multiple_hits=False)
        z = np.full(w.mask.shape, np.nan, np.float32)
        z[vv[ray], uu[ray]] = (loc - w.center) @ w.axis
        hit = ~np.isnan(z)
        # The "hull" 1 mm in front of the true surface, matched 1 mm behind it: the true surface.
        hull = np.where(hit, z - 1.0, 0).astype(np.float32)
        delta = np.full(z.shape, 1.0, np.float16)
        maps[k] = _DepthMap((0, z.shape[0], 0, z.shape[1]), hull, delta, hit, hit.copy(), [j if k == i else i], hit)
    step = CarveOptions().step_voxels * 0.05
    support = _cross_support(i, works, maps, 2 * step)
    seen = maps[i].ok
    assert seen.sum() > 10000
    assert (support[seen] >= 1).mean() > 0.8, (support[seen] >= 1).mean()
    # The same pixels matched 5 steps too deep: the neighbour sees no surface there.
    maps[i].delta[:] = 1.0 + 5 * step
    off = _cross_support(i, works, maps, 2 * step)
    assert (off[seen] >= 1).mean() < 0.05, (off[seen] >= 1).mean()


def test_plane_residual_is_zero_on_a_slope_and_marks_a_depth_jump():
    """A window on a tilted plane is one smooth stretch (two votes); a leg in front of the body is a
    depth jump in the window (one vote)."""
    from scant_core.reconstruct.carve import _plane_residual

    y, x = np.mgrid[0:40, 0:40].astype(float)
    slope = 3.0 + 0.7 * x - 0.2 * y
    assert _plane_residual(slope, 5)[2:-2, 2:-2].max() < 1e-6
    jump = slope + np.where(x >= 20, 1.0, 0.0)
    r = _plane_residual(jump, 5)
    assert np.all(r[2:-2, 18:22] > 0.2) and r[2:-2, 2:16].max() < 1e-6 and r[2:-2, 24:-2].max() < 1e-6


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
    ev = json.loads(ProjectPaths(small_scan).evaluation_json.read_text())
    m = ev["mesh"]
    assert m["tau_mm"] == pytest.approx(0.005 * m["specimen_length_mm"])
    # Loose bounds for 24 views at 512 x 384 (the 72-view benchmark holds the real targets).
    assert m["f_score"] > 0.6 and m["accuracy_mm"] < 0.25 and abs(m["volume_error"]) < 0.2
    parts = m["thin_completeness"]
    for prefix in ("leg_front_left", "leg_front_right", "leg_middle_left", "leg_middle_right", "leg_hind_left",
                   "leg_hind_right", "antenna_left", "antenna_right"):
        assert max(v for k, v in parts.items() if k.startswith(prefix)) > 0.5, prefix
    # Thin parts whole (issue 18.5): every leg and antenna's joint chain scored; the values are what this
    # 24-view, 512 px model gives (see docs/reconstruction.md, Evaluation), only checked for range here.
    apps = m["appendages"]
    assert set(apps) == {"leg_front_left", "leg_front_right", "leg_middle_left", "leg_middle_right",
                         "leg_hind_left", "leg_hind_right", "antenna_left", "antenna_right"}
    for a in apps.values():
        assert isinstance(a["connected"], bool) and -1.0 <= a["length_error"] <= 0.1 and 0.0 <= a["reach"] <= 1.0
    assert m["appendages_connected"] == all(a["connected"] for a in apps.values())
    # The masking stage's masks and the model's texture (baked from the project's own EDOFs and masks)
    # against the truth; measured: IoU 0.969 (worst 0.921), colour error 8.9 / 255 (median 5.2).
    assert ev["masks"]["views"] == 24 and ev["masks"]["iou_mean"] > 0.93 and ev["masks"]["iou_worst"] > 0.85
    assert ev["texture"]["samples"] > 10000 and ev["texture"]["colour_error_mean"] < 14
    # The ideal scanner: estimated from the recorded positions, the truth from where the mechanics were
    # (the home switch trips between microsteps): apart by a fraction of a microstep, 0.225 deg on X.
    assert ev["cameras"]["centre_error_mm_max"] < 0.01 and ev["cameras"]["rotation_error_deg_max"] < 0.01


def test_the_score_tells_a_wrong_model_apart(small_scan, reconstructed, truth):
    mesh, labels, names = truth
    ply = trimesh.load(reconstructed / "specimen.ply", process=False, force="mesh")
    good = mesh_scores(ply, mesh, 0.1, truth_labels=labels, label_names=names)
    shifted = ply.copy()
    shifted.apply_translation([0.3, 0, 0])
    bad = mesh_scores(shifted, mesh, 0.1, truth_labels=labels, label_names=names)
    # Three tolerances off loses over a fifth of the score, whatever the model's own level
    # (measured 0.74 -> 0.54; an absolute margin of 0.2 had been met by 0.0007, so any change
    # to the masks of this small scan flipped it).
    assert bad["f_score"] < 0.8 * good["f_score"], (good["f_score"], bad["f_score"])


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
    victim = sorted((dst / "masks").glob("*.silhouette.png"))[0]  # what the cameras list for the hull
    victim.write_bytes(b"not a png")
    assert scant(["reconstruct", str(dst), "--hull-only"]) == 2


def _copy_with_truth(small_scan, dst):
    """The processed scan with its ground_truth/ complete, but none of the later stages' output."""
    shutil.copytree(small_scan, dst, ignore=shutil.ignore_patterns("raw", "cutouts", "cameras", "model", "report"))
    return dst, ProjectPaths(dst)


def test_skipped_stages_are_named_not_replaced_by_the_ground_truth(small_scan, tmp_path, capsys):
    """edof/ or masks/ missing, ground_truth/ complete: `scant reconstruct` refuses with the stage and the
    command to run (exit 2), and reads the truth only when asked for by name (benchmarks and tests)."""
    from scant_core.poses import export_poses
    from scant_core.reconstruct.model import read_inputs

    for folder, stage in (("edof", "EDOF"), ("masks", "mask")):
        root, paths = _copy_with_truth(small_scan, tmp_path / folder)
        shutil.rmtree(paths.root / folder)
        capsys.readouterr()
        assert scant(["reconstruct", str(root), "--hull-only"]) == 2, folder
        err = " ".join(capsys.readouterr().err.split())
        assert f"{root}: no {stage} for " in err and f"run `scant process {root}` first" in err, err
        assert not paths.model_file("glb").exists()
    # Cameras written from the truth (or by an old version that fell back to it) are refused too ...
    export_poses(root, estimate_poses(root, inputs="ground_truth"))
    capsys.readouterr()
    assert scant(["reconstruct", str(root), "--hull-only"]) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert "is ground_truth/edof/" in err and f"run `scant poses {root}`" in err, err
    # ... unless the truth is what the caller asked for.
    views, masks, images = read_inputs(paths, inputs="ground_truth")
    assert len(views) == 24 and all(v.mask.parent == paths.gt_silhouettes_dir for v in views)


def test_the_texture_score_is_of_the_projects_own_inputs(small_scan, tmp_path):
    """`scant evaluate` scores the texture `scant reconstruct` baked from the project's own EDOFs and masks
    with the estimated cameras, against the true all-in-focus images: darkening the project's EDOFs
    (an exposure gone wrong; the truth untouched) makes it worse. The same hull both times (the masks
    are kept): only the texture changes."""
    from scant_core.evaluate import evaluate_project
    from scant_core.project import read_image, write_image

    root, paths = _copy_with_truth(small_scan, tmp_path / "p")

    def texture_score():
        assert scant(["reconstruct", str(root), "--hull-only", "--resolution", "128", "--faces", "8000"]) == 0
        assert json.loads(paths.cameras_json.read_text())["images"] == "edof"
        return evaluate_project(root)["texture"]

    good = texture_score()
    truth = {p: p.read_bytes() for p in (paths.gt_edof(f.stem) for f in paths.edof_images())}
    for f in paths.edof_images():
        img = read_image(f)
        write_image(f, (img * 0.6).astype(img.dtype))
    dim = texture_score()
    assert good["samples"] > 3000 and good["views"] == 24 and good["against"] == "ground_truth/edof"
    assert dim["colour_error_mean"] > 1.5 * good["colour_error_mean"], (good, dim)
    assert len(truth) == 24 and all(p.read_bytes() == b for p, b in truth.items())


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
