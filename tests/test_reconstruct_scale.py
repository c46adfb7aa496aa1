"""Reconstruction at scale: the working resolution, the cropped silhouettes, the matching views and
the streamed texture (scant_core/reconstruct/working.py; docs/scaling.md).

The projects here are rendered directly (all-in-focus images and coverage masks written as the
project's EDOFs and masks, no stacks), small, and enlarged by whole pixels: an image enlarged k
times and reduced k times by area is the original again, so the large project reconstructed at
1/k must make exactly the small project's geometry.
"""

import weakref

import cv2
import numpy as np
import pytest
import trimesh

from scant_core.config import ScanConfig, save_config
from scant_core.geometry import reference_slice
from scant_core.poses import estimate_poses, export_poses
from scant_core.project import Manifest, ProjectPaths, slice_name, view_name, write_image, write_json
from scant_core.reconstruct import working
from scant_core.reconstruct.carve import CarveOptions
from scant_core.reconstruct.cleanup import CleanupOptions
from scant_core.reconstruct.hull import HullOptions, Silhouette, hull_field, signed_distance
from scant_core.reconstruct.model import ReconstructOptions, reconstruct_project
from scant_core.reconstruct.photo import PhotoOptions

SMALL = (256, 192)


def _config(size, x=(-30.0, 30.0, 60.0), step_y=60.0) -> ScanConfig:
    from scant_core.synthetic.demo import demo_config

    cfg = demo_config(True, 0, "arthropod")
    cfg.camera.width_px, cfg.camera.height_px = size
    cfg.scan.x = {"min_deg": x[0], "max_deg": x[1], "step_deg": x[2]}
    cfg.scan.y = {"min_deg": 0.0, "max_deg": 360.0, "step_deg": step_y}
    return ScanConfig.model_validate(cfg.model_dump())


def _write_project(root, cfg, images: dict, masks: dict, gt_mesh=None):
    """A project folder whose EDOFs and masks are given (one manifest line and stack record a view)."""
    paths = ProjectPaths(root)
    root.mkdir(parents=True)
    save_config(cfg, paths.config)
    z = reference_slice(cfg)
    records = []
    for (x, y) in cfg.views():
        name = view_name(x, y)
        raw = paths.raw_image(name, slice_name(z))
        records.append({"view": name, "slice": slice_name(z), "x_deg": x, "y_deg": y, "z_mm": z,
                        "x_actual_deg": x, "y_actual_deg": y, "z_actual_mm": z,
                        "file": str(raw.relative_to(root)), "camera": "synthetic"})
        write_image(paths.edof_image(name), images[name])
        write_json(paths.edof_record(name), {"reference": 0, "slices": [{"source": str(raw.relative_to(root))}]})
        write_image(paths.mask(name), masks[name])
    Manifest(paths.manifest).rewrite(records)
    if gt_mesh is not None:
        from scant_core.meshio import write_labelled_ply

        sp = gt_mesh
        write_labelled_ply(paths.gt_mesh, sp.vertices, sp.faces, sp.labels, sp.label_names)
    export_poses(root, estimate_poses(root))
    return root


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """12 views at 256 x 192 rendered all in focus, and the specimen."""
    from scant_core.synthetic.camera import SyntheticCamera

    cfg = _config(SMALL)
    sc = SyntheticCamera(cfg)
    z = reference_slice(cfg)
    images, masks = {}, {}
    for x, y in cfg.views():
        cap = sc.all_in_focus(x, y, z)
        images[view_name(x, y)] = cap.image
        masks[view_name(x, y)] = ((cap.trace.alpha > 0) * 255).astype(np.uint8)
    return cfg, images, masks, sc.specimen


def _enlarged(images: dict, k: int) -> dict:
    return {n: cv2.resize(a, None, fx=k, fy=k, interpolation=cv2.INTER_NEAREST) for n, a in images.items()}


def _options(**kw) -> ReconstructOptions:
    # Small and quick; every stage on.
    base = dict(hull=HullOptions(resolution=96), carve=CarveOptions(), photo=PhotoOptions(rounds=1),
                cleanup=CleanupOptions(target_faces=4000), texture_px=256)
    return ReconstructOptions(**{**base, **kw})


@pytest.fixture(scope="module")
def projects(rendered, tmp_path_factory):
    cfg, images, masks, specimen = rendered
    base = tmp_path_factory.mktemp("scale")
    small = _write_project(base / "small", cfg, images, masks, specimen)
    k = 4
    big_cfg = _config((SMALL[0] * k, SMALL[1] * k))
    big = _write_project(base / "big", big_cfg, _enlarged(images, k), _enlarged(masks, k), specimen)
    return small, big, k


@pytest.fixture(scope="module")
def small_model(projects):
    small, _, _ = projects
    r = reconstruct_project(small, _options())
    return r, _mesh(small)


def _mesh(root):
    m = trimesh.load(ProjectPaths(root).model_file("ply"), process=False)
    return np.asarray(m.vertices), np.asarray(m.faces)


def test_a_large_project_is_reconstructed_at_the_working_resolution(projects, small_model, monkeypatch):
    _, big, k = projects
    rs, _ = small_model
    assert rs.record["working"]["downsample"] == 1  # 256 px: a voxel is about 1.7 px, nothing to reduce
    assert rs.record["working"]["size_px"] == list(SMALL)

    # The images enlarged 4 times: "auto" reduces them by the factor the voxel size calls for.
    reads = []
    real = working.read_rgb
    monkeypatch.setattr(working, "read_rgb", lambda p, c: reads.append(p.name) or real(p, c))
    rb = reconstruct_project(big, _options())
    w = rb.record["working"]
    assert w["full_size_px"] == [SMALL[0] * k, SMALL[1] * k]
    # The rule: floor(voxel px at full resolution / 3), the voxel that of the hull it then builds.
    cams = [v.camera for v in estimate_poses(big).views]
    vox = rb.record["hull"]["voxel_mm"]
    centre = np.mean(rb.record["hull"]["bounds_mm"], axis=0)
    assert w["voxel_px_full"] == pytest.approx(working.voxel_px(vox, cams, centre), rel=0.05)
    assert w["downsample"] == int(w["voxel_px_full"] // 3) >= 2
    f = w["downsample"]
    assert w["size_px"] == [round(SMALL[0] * k / f), round(SMALL[1] * k / f)]
    # The masks' growth in working pixels: the configured 1 (HullOptions.dilate_to_voxel is off).
    assert w["dilate_px"] == rs.record["working"]["dilate_px"] == 1
    # Only working pixels are held: the distance fields and greys are those of the reduced frames.
    assert w["grey_mb"] == pytest.approx(len(cams) * np.prod(w["size_px"]) * 4 / 2**20, abs=0.06)
    assert w["distance_field_mb"] <= len(cams) * np.prod(w["size_px"]) * 4 / 2**20
    # Each EDOF is read twice: at the working resolution for matching, at full resolution for the texture.
    assert sorted(reads) == sorted([p.name for p in ProjectPaths(big).edof_images()] * 2)
    assert rb.record["texture"]["depth_map_downsample"] == f
    # The texture is baked from the full-resolution images: as well covered as the small one's.
    assert rb.record["texture"]["coverage"] > 0.9 * rs.record["texture"]["coverage"]


def test_reduced_by_the_enlargement_the_large_project_makes_the_small_ones_geometry(projects, small_model,
                                                                                   monkeypatch):
    _, big, k = projects
    _, (v_small, f_small) = small_model
    # ... and the texture reads every full-resolution view once, holding at most two at a time.
    alive, peak, loads = set(), [0], []
    real = working.texture_loader

    def tracked(view):
        load = real(view)

        def go():
            cam, img, m = load()
            loads.append(view.name)
            key = len(loads)
            alive.add(key)
            weakref.finalize(img, alive.discard, key)
            peak[0] = max(peak[0], len(alive))
            return cam, img, m

        return go

    import scant_core.reconstruct.model as model

    monkeypatch.setattr(model, "texture_loader", tracked)
    rb = reconstruct_project(big, _options(working_downsample=k))
    assert rb.record["working"]["size_px"] == list(SMALL)
    v_big, f_big = _mesh(big)
    # Hull, carving, clean-up and photo-consistency saw the same pixels through the same cameras.
    assert np.array_equal(f_small, f_big) and np.array_equal(v_small, v_big)
    views = [p.stem for p in ProjectPaths(big).edof_images()]
    assert sorted(loads) == sorted(views)  # every view, once
    assert peak[0] <= 2  # the one being sampled and the one read ahead
    assert rb.record["texture"]["views"] == len(views)


def test_depth_maps_at_the_working_resolution_see_what_full_resolution_ones_see(projects, small_model):
    from scant_core.reconstruct.texture import TextureOptions, TextureView, bake_texture

    _, big, k = projects
    _, (v, f) = small_model
    views = [TextureView(p.camera, cv2.cvtColor(cv2.imread(str(big / p.image)), cv2.COLOR_BGR2RGB),
                         cv2.imread(str(big / p.mask), cv2.IMREAD_GRAYSCALE) > 127, p.view)
             for p in estimate_poses(big).views]
    full = bake_texture(v, f, views, TextureOptions(size=256))
    work = bake_texture(v, f, views, TextureOptions(size=256, depth_downsample=k))
    assert work.stats["rays"] < full.stats["rays"] / 4  # the depth maps have 1/16 of the pixels
    assert np.mean(full.seen == work.seen) > 0.995  # the same texels are seen ...
    both = full.seen & work.seen
    diff = np.abs(full.texture.astype(int) - work.texture.astype(int))[both]
    assert np.mean(diff) < 0.5  # ... with the same colours (measured: 99.99 % and 0.08 levels)


def test_matching_views_are_a_spread_subset_and_every_view_keeps_its_silhouette(projects, monkeypatch):
    small, _, _ = projects
    seen = {}
    import scant_core.reconstruct.model as model

    real_carve = model.carve_free_space

    def carve(hf, views, opt):
        seen["carve"] = views
        return real_carve(hf, views, opt)

    monkeypatch.setattr(model, "carve_free_space", carve)
    r = reconstruct_project(small, _options(match_views=6, photo=None))
    n = len(estimate_poses(small).views)
    assert r.record["views"] == n == 12  # the hull: every silhouette
    assert r.record["working"]["matching_views"] == len(seen["carve"]) == 6
    assert r.record["working"]["grey_mb"] == pytest.approx(6 * SMALL[0] * SMALL[1] * 4 / 2**20, abs=0.06)


def test_spread_views_covers_the_sphere_evenly():
    from scant_core.geometry import gimbal_camera

    cfg = _config(SMALL, x=(-40.0, 50.0, 11.25), step_y=9.0)
    cams = [gimbal_camera(cfg, x, y, reference_slice(cfg)) for x, y in cfg.views()]
    assert len(cams) == 360
    pick = working.spread_views(cams, 72)
    assert len(set(pick)) == 72 and pick == sorted(pick) and working.spread_views(cams, 72) == pick
    d = np.array([c.center / np.linalg.norm(c.center) for c in cams])
    ang = np.degrees(np.arccos(np.clip(d @ d[pick].T, -1, 1)))
    nearest = ang.min(axis=1)  # every view's angle to the nearest chosen one
    own = np.sort(ang[pick], axis=1)[:, 1]  # chosen views' nearest chosen neighbour
    assert nearest.max() < 20 and own.min() > 8  # no hole wider than a 20 deg step, no two chosen close
    assert working.spread_views(cams[:24], 72) == list(range(24))


def test_cropped_silhouettes_give_the_full_frames_hull_exactly(rendered):
    cfg, _, masks, _ = rendered
    from scant_core.geometry import gimbal_camera

    cams = [gimbal_camera(cfg, x, y, reference_slice(cfg)) for x, y in cfg.views()]
    ms = [masks[view_name(x, y)] for x, y in cfg.views()]
    hf = hull_field(cams, ms, HullOptions(resolution=96))

    class Full(Silhouette):  # the field over the whole frame, as before the crop
        def __init__(self, camera, mask, dilate_px):
            super().__init__(camera, mask, dilate_px)
            self.box = (0, 0, camera.width, camera.height)
            self.sdf = signed_distance(mask > 0, dilate_px)

    import scant_core.reconstruct.hull as hull

    orig = hull.Silhouette
    try:
        hull.Silhouette = Full
        full = hull_field(cams, ms, HullOptions(resolution=96))
    finally:
        hull.Silhouette = orig
    assert np.array_equal(hf.values, full.values) and hf.voxel_mm == full.voxel_mm
    s = Silhouette(cams[0], ms[0], 1)
    assert s.sdf.size < ms[0].size  # the crop keeps less than the frame
    # Outside the crop the distance is a lower bound of the full field's, and never below the margin.
    rng = np.random.default_rng(0)
    pts = rng.uniform(-20, 20, (20000, 3))
    d_crop, _, _ = s.classify(pts, 0.0)
    d_full, _, _ = Full(cams[0], ms[0], 1).classify(pts, 0.0)
    ok = ~np.isnan(d_full)
    assert np.all(d_crop[ok] <= d_full[ok] + 1e-4)
    off = ok & (np.abs(d_crop - d_full) > 1e-4)
    assert off.any() and np.all(d_crop[off] >= s.floor)


def test_reduced_masks_keep_every_specimen_pixel_and_cameras_scale_exactly():
    m = np.zeros((30, 45), bool)
    m[7, 11] = True  # one pixel: a tarsus
    r = working.reduce_mask(m, (15, 10))
    assert r.sum() == 1 and r[2, 3]
    from scant_core.geometry import PinholeCamera

    cam = PinholeCamera(np.array([[100.0, 0, 22.5], [0, 100.0, 15.0], [0, 0, 1]]), np.eye(3), np.array([0, 0, 50.0]),
                        45, 30)
    s = working.scaled_camera(cam, 15, 10)
    pts = np.array([[1.0, -2.0, 3.0], [0.0, 0.0, 0.0]])
    (uv, _), (uv_s, _) = cam.project(pts), s.project(pts)
    assert np.allclose(uv_s, uv / 3.0)  # edges onto edges: pixel-edge coordinates scale
