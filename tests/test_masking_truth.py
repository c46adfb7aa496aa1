"""The masking benchmarks' project-world truth: each pixel's coverage, estimated with rays where it
matters (SyntheticCamera.coverage_fraction), and the mask at coverage >= 1/2."""

import numpy as np
import pytest
import trimesh

from scant_core.config import ScanConfig
from scant_core.synthetic import SyntheticCamera


@pytest.fixture(scope="module")
def scene():
    cfg = ScanConfig()
    cfg.camera.width_px, cfg.camera.height_px = 320, 240
    cfg.simulation.seed = 3
    cfg = ScanConfig.model_validate(cfg.model_dump())
    sc = SyntheticCamera(cfg)
    return sc, sc.camera(20.0, 60.0, cfg.slices()[3])


def brute_force_coverage(sc: SyntheticCamera, cam, n: int) -> np.ndarray:
    """n x n rays in every pixel of the specimen's box: the answer the adaptive estimate saves rays on."""
    r0, r1, c0, c1 = sc._footprint(cam)
    rows, cols = np.mgrid[r0:r1, c0:c1]
    count = np.zeros(rows.shape, np.int32)
    offsets = (np.arange(n) + 0.5) / n - 0.5
    for dr in offsets:
        for dc in offsets:
            _, hit = sc._cast(cam, rows + dr, cols + dc)
            count += (hit["primID"] >= 0).reshape(rows.shape)
    out = np.zeros((cam.height, cam.width), np.float32)
    out[r0:r1, c0:c1] = count / n**2
    return out


def test_half_coverage_mask_is_the_brute_force_one(scene):
    sc, cam = scene
    frac, depth, label = sc.coverage_fraction(cam)
    brute = brute_force_coverage(sc, cam, 8)
    mask = frac >= 0.5
    assert mask.sum() > 2000
    # Rays only on the outline, yet the same mask to a pixel or two.
    assert np.sum(mask ^ (brute >= 0.5)) <= 2
    # A continuous estimate, not 2 x 2 quarters: on pixels a finer grid calls partial, the mean error
    # is small and the levels many.
    fine = brute_force_coverage(sc, cam, 16)
    edge = (fine > 0) & (fine < 1)
    assert np.abs(frac - fine)[edge].mean() < 0.04
    assert len(np.unique(frac[(frac > 0) & (frac < 1)])) > 20
    assert abs(frac.sum() - fine.sum()) < 0.005 * fine.sum()  # 0.2 % measured: what slips between rays
    # Depth and label where a ray hit, and only there.
    assert np.array_equal(np.isfinite(depth), label >= 0) and np.isfinite(depth[mask]).all()


def test_mask_at_half_coverage_within_the_any_ray_silhouette_and_off_its_depth(scene):
    sc, cam = scene
    any_ray, any_depth, _ = sc.coverage(cam, samples=2)  # the default: every pixel any of 2 x 2 rays hits
    half, half_depth, half_label = sc.coverage(cam, samples=2, level=0.5)
    assert np.array_equal(any_ray, np.isfinite(any_depth))
    assert (half & ~any_ray).sum() <= 2  # a half-covered pixel 2 x 2 rays missed: one measured
    # A quarter-covered rim is what the old truth added: a visible share of the outline, not of the body.
    added = (any_ray & ~half).sum()
    assert 0.01 * any_ray.sum() < added < 0.1 * any_ray.sum()
    assert np.array_equal(half, np.isfinite(half_depth)) and np.array_equal(half, half_label >= 0)


def _count_rays(sc, monkeypatch) -> list[int]:
    """The rays each of the scene's casts traces, appended as it runs."""
    rays = []
    cast = sc._cast

    def counting(cam, rows, cols, box=None):
        dirs, hit = cast(cam, rows, cols, box)
        rays.append(len(dirs))
        return dirs, hit

    monkeypatch.setattr(sc, "_cast", counting)
    return rays


def test_the_estimate_casts_no_more_rays_than_two_by_two_everywhere(scene, monkeypatch):
    sc, cam = scene
    rays = _count_rays(sc, monkeypatch)
    sc.coverage(cam, samples=2)
    old = sum(rays)
    rays.clear()
    sc.coverage(cam, samples=2, level=0.5)
    assert sum(rays) < 1.1 * old, (sum(rays), old)


def test_against_half_coverage_the_half_share_outline_fits_better():
    """The default MaskOptions (edge_fraction 0.5 since 2026-12-22) in linear light (the camera's gamma)
    against the coverage >= 1/2 truth, beside the old default 0.3 (measured on these two views: 0.9673 /
    0.9959 against 0.9525 / 0.9963)."""
    from scant_core.evaluate import iou
    from scant_core.masking import MaskOptions, mask_image
    from scant_core.masking.train import random_view

    rng = np.random.default_rng(2024)
    half, old = [], []
    for i in range(2):
        img, truth, _, _, cfg = random_view(rng, i, 7, truth_level=0.5)
        g = cfg.camera.gamma
        half.append(iou(mask_image(img, MaskOptions(gamma=g)).mask > 0, truth))
        old.append(iou(mask_image(img, MaskOptions(gamma=g, edge_fraction=0.3)).mask > 0, truth))
    assert MaskOptions().edge_fraction == 0.5
    assert np.mean(half) > np.mean(old) + 0.003, (half, old)
    assert min(half) > 0.96, half


def test_one_cast_gives_both_truths_the_silhouette_of_two_by_two_rays_and_the_half_coverage_mask(scene, monkeypatch):
    """What a scan writes (ground_truth/silhouettes and ground_truth/masks) from the render's own rays:
    the silhouette is the old any-of-2-x-2-rays one, the mask the estimate's coverage >= 1/2, for fewer
    new rays than the old 2 x 2 silhouette alone cast."""
    sc, cam = scene
    tr = sc.trace(cam)
    rays = _count_rays(sc, monkeypatch)
    truth = sc.ground_truth(tr, level=0.5)
    new_rays = sum(rays)
    rays.clear()
    any_ray, any_depth, any_label = sc.coverage(cam, samples=2)
    old_rays = sum(rays)
    half = sc.coverage(cam, level=0.5)[0]
    monkeypatch.undo()
    assert not (any_ray & ~truth.silhouette).any()  # every pixel the old truth held
    assert (truth.silhouette & ~any_ray).sum() <= 2  # and at most a centre or half-covered hit it missed
    assert (truth.mask ^ half).sum() <= 2 and truth.mask.sum() > 2000
    assert not (truth.mask & ~truth.silhouette).any()
    assert np.array_equal(np.isfinite(truth.depth), truth.silhouette)
    assert np.array_equal(truth.label >= 0, truth.silhouette)
    both = any_ray & truth.silhouette
    # Nearest depth among more rays: the same surface nearly everywhere.
    assert np.median(np.abs(truth.depth[both] - any_depth[both])) < 0.1
    assert (truth.label[both] == any_label[both]).mean() > 0.97
    assert new_rays < 0.5 * old_rays, (new_rays, old_rays)


def test_the_silhouette_keeps_a_strip_thinner_than_a_pixel_between_pixel_centres():
    """A rod 0.3 px wide running between two rows of pixel centres: no centre ray hits it, so the
    render sees nothing, yet the old truth's 2 x 2 rays do; the silhouette's rays off the render's band
    (cast where a projected triangle lies) keep it; covering under half a pixel, it is not in the mask."""
    from scant_core.synthetic import Material, Specimen

    cfg = ScanConfig()
    cfg.camera.width_px, cfg.camera.height_px = 320, 240
    cfg = ScanConfig.model_validate(cfg.model_dump())
    z = cfg.slices()[2]
    probe = SyntheticCamera(cfg)
    cam = probe.camera(0.0, 0.0, z)
    depth = cam.t[2]  # the rotation centre's depth
    fx, fy, cx, cy = cam.K[0, 0], cam.K[1, 1], cam.K[0, 2], cam.K[1, 2]
    # Pixel row 120 has its centre at v = 120.5 and its lower sub-rays at v = 120.75: the rod spans
    # v = 120.6-120.9, columns 100-200, so it holds the sub-rays and no centre.
    corners = [(u, v) for u in (100.0, 200.0) for v in (120.6, 120.9)]
    pts = []
    for dz in (0.0, 0.01):
        for u, v in corners:
            pts.append([(u - cx) / fx * (depth + dz), (v - cy) / fy * (depth + dz), depth + dz])
    box = trimesh.convex.convex_hull(np.array(pts))
    world = (np.asarray(box.vertices) - cam.t) @ cam.R  # camera frame -> world: R^T (p - t)
    rod = Specimen(world, np.asarray(box.faces), np.zeros(len(box.faces), np.int32), ["rod"],
                   [Material((0.1, 0.1, 0.1), contrast=0.0, micro=0.0, smooth=False)])
    sc = SyntheticCamera(cfg, rod)
    tr = sc.trace(sc.camera(0.0, 0.0, z))
    assert not tr.centre.any() and not tr.mask.any()
    truth = sc.ground_truth(tr)
    old = sc.coverage(tr.camera, samples=2)[0]
    assert old.sum() >= 95 and np.array_equal(truth.silhouette, old)
    assert not truth.mask.any()


def test_the_silhouette_beside_the_mask_is_a_superset_that_keeps_what_the_hull_needs():
    """MaskResult.silhouette (masks/<view>.silhouette.png, what the poses and the hull read): the
    half-coverage mask grown into the outline at the share 0.3, so it holds the mask, and against the
    any-ray truth (ground_truth/silhouettes) it recalls the thin parts better than the mask does,
    as the old 0.3 mask did (measured: the same pixels on these views). Off at 0, as the option says."""
    from scant_core.evaluate import recall, thin_mask
    from scant_core.masking import MaskOptions, mask_image
    from scant_core.masking.train import random_view

    rng = np.random.default_rng(2024)
    gained = []
    for i in range(2):
        state = rng.bit_generator.state
        img, truth, labels, names, cfg = random_view(rng, i, 7, truth_level=None)
        rng.bit_generator.state = state
        img2, _, _, _, _ = random_view(rng, i, 7, truth_level=0.5)  # the same view: only the truth differs
        assert np.array_equal(img, img2)
        result = mask_image(img, MaskOptions(gamma=cfg.camera.gamma))
        mask, sil = result.mask > 0, result.silhouette > 0
        assert not (mask & ~sil).any()
        thin = thin_mask(labels, names) & truth
        assert recall(sil, thin) >= recall(mask, thin), (recall(sil, thin), recall(mask, thin))
        gained.append(recall(sil, thin) - recall(mask, thin))
        old = mask_image(img, MaskOptions(gamma=cfg.camera.gamma, edge_fraction=0.3)).mask > 0
        assert (sil ^ old).sum() <= 0.002 * old.sum(), (sil ^ old).sum()
        assert result.record()["silhouette_px"] == int(sil.sum())
    assert max(gained) > 0.005, gained
    assert mask_image(img, MaskOptions(gamma=cfg.camera.gamma, silhouette_fraction=0)).silhouette is None
