"""The masking benchmarks' project-world truth: each pixel's coverage, estimated with rays where it
matters (SyntheticCamera.coverage_fraction), and the mask at coverage >= 1/2."""

import numpy as np
import pytest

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


def test_the_estimate_casts_no_more_rays_than_two_by_two_everywhere(scene, monkeypatch):
    sc, cam = scene
    rays = []
    cast = sc._cast

    def counting(cam, rows, cols, box=None):
        dirs, hit = cast(cam, rows, cols, box)
        rays.append(len(dirs))
        return dirs, hit

    monkeypatch.setattr(sc, "_cast", counting)
    sc.coverage(cam, samples=2)
    old = sum(rays)
    rays.clear()
    sc.coverage(cam, samples=2, level=0.5)
    assert sum(rays) < 1.1 * old, (sum(rays), old)


def test_against_half_coverage_the_half_share_outline_fits_better():
    """MaskOptions(edge_fraction=0.5) in linear light (the camera's gamma) against the coverage >= 1/2
    truth, beside the default 0.3 (measured on these two views: 0.9673 / 0.9959 against 0.9525 / 0.9963)."""
    from scant_core.evaluate import iou
    from scant_core.masking import MaskOptions, mask_image
    from scant_core.masking.train import random_view

    rng = np.random.default_rng(2024)
    half, default = [], []
    for i in range(2):
        img, truth, _, _, cfg = random_view(rng, i, 7, truth_level=0.5)
        g = cfg.camera.gamma
        half.append(iou(mask_image(img, MaskOptions(gamma=g, edge_fraction=0.5)).mask > 0, truth))
        default.append(iou(mask_image(img, MaskOptions(gamma=g)).mask > 0, truth))
    assert np.mean(half) > np.mean(default) + 0.003, (half, default)
    assert min(half) > 0.96, half
