"""Masking on synthetic views the edge forest never saw (seeds outside its training range)."""

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from scant_core.evaluate import mask_scores
from scant_core.masking import MaskOptions, mask_image, write_cutouts
from scant_core.masking.edges import MODEL_PATH, EdgeForest
from scant_core.masking.train import TrainOptions, random_view, train
from scant_core.project import read_image

ROOT = Path(__file__).resolve().parents[1]
# The venv running the tests (`make test-latest` runs them from .venv-latest).
SCANT = str(Path(sys.executable).with_name("scant"))
TEST_SEED = 7  # random_view seeds 107000.. : not the shipped forest's 100000..


@pytest.fixture(scope="module")
def views():
    rng = np.random.default_rng(2024)
    return [random_view(rng, i, TEST_SEED) for i in range(4)]


def test_masks_match_ground_truth_on_unseen_specimens(views):
    ious = []
    for img, truth, labels, names, cfg in views:
        result = mask_image(img, MaskOptions(gamma=cfg.camera.gamma))  # the camera's tone curve, as the pipeline
        scores = mask_scores(result.mask, truth.astype(np.uint8) * 255, labels, names)
        # The truth is coverage >= 1/2 (since 2026-12-22; before, any of 2 x 2 rays, where the old share
        # 0.3 scored 0.976-0.997). Measured: 0.9673 / 0.9959 / 0.9716 / 0.9732, the 640 x 480 view with
        # thin legs lowest (the render's own coverage read perfectly scores 0.980 there; 0.3 scores 0.9525).
        assert scores["iou"] > 0.96, scores
        ious.append(scores["iou"])
        assert scores["thin_recall"] > 0.9, scores
        # No specimen pixel farther than 2 px inside the true outline is lost.
        assert scores["lost_inside"] <= 0.0005 * truth.sum(), scores
        assert result.mask.shape == truth.shape  # full resolution, aspect ratio kept
    assert np.mean(ious) > 0.97, ious  # the target


def _enclosed_dome(truth: np.ndarray, min_px: int = 30) -> np.ndarray:
    """Dome the specimen surrounds (not reachable from the border), 2 px clear of its edge,
    in gaps of at least ``min_px`` such pixels (narrower slits are a matter of blur)."""
    bg = (truth == 0).astype(np.uint8)
    n, labels = cv2.connectedComponents(bg, connectivity=4)
    border = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    enclosed = ~np.isin(labels, border) & (bg > 0)
    clear = (enclosed & (cv2.distanceTransform(bg, cv2.DIST_L2, 5) > 2.0)).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(clear, connectivity=4)
    return np.isin(labels, [i for i in range(1, n) if stats[i, cv2.CC_STAT_AREA] >= min_px])


def test_enclosed_background_between_leg_and_body_is_removed(views):
    checked = 0
    for img, truth, *_ in views:
        gaps = _enclosed_dome(truth)
        if not gaps.any():
            continue
        mask = mask_image(img).mask
        assert (mask[gaps] == 0).mean() > 0.95
        checked += gaps.sum()
    assert checked > 100, "these views should show the dome between legs and body"


def test_sixteen_bit_and_alpha_cutouts_keep_the_pixels(tmp_path, views):
    img, truth, *_ = views[0]
    img16 = img.astype(np.uint16) * 257
    m8, m16 = mask_image(img).mask, mask_image(img16).mask
    assert np.mean(m8 != m16) < 0.001
    write_cutouts(img16, m16, tmp_path / "c.png", tmp_path / "c.jpg")
    cut = read_image(tmp_path / "c.png")
    assert cut.dtype == np.uint16 and cut.shape[2] == 4
    on = m16 > 0
    cross = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
    inner = cv2.erode(on.astype(np.uint8), cross) > 0
    outer = cv2.dilate(on.astype(np.uint8), cross) > 0
    # Inside, colour exactly the EDOF's and opaque; beyond the one-pixel outline band, transparent.
    assert np.array_equal(cut[:, :, :3][inner], img16[inner]) and (cut[:, :, 3][inner] == 65535).all()
    assert (cut[:, :, 3][~outer] == 0).all()
    soft = (cut[:, :, 3] > 0) & (cut[:, :, 3] < 65535)
    assert soft.sum() > 0.2 * (outer & ~inner).sum()  # the outline is soft, not a staircase
    jpg = read_image(tmp_path / "c.jpg")
    far = cv2.dilate(on.astype(np.uint8), np.ones((33, 33), np.uint8)) == 0  # a block beyond JPEG ringing
    assert jpg[far].max() <= 2


def test_empty_dome_gives_an_empty_mask_and_a_warning():
    rng = np.random.default_rng(1)
    yy = np.linspace(1.05, 0.95, 240)[:, None, None]
    img = np.clip(np.full((240, 320, 3), 180.0) * yy + rng.normal(0, 2, (240, 320, 3)), 0, 255).astype(np.uint8)
    result = mask_image(img)
    assert result.mask.max() == 0
    assert any("no specimen" in w for w in result.warnings)


def test_shipped_forest_loads_and_separates_outline_from_texture(views):
    forest = EdgeForest.load()
    assert MODEL_PATH.stat().st_size < 4 * 2**20 and forest.note["samples"] > 10000
    from scant_core.masking import edge_features, fit_background, relative_distance
    from scant_core.masking.train import outline_band

    img, truth, *_ = views[1]
    bg = fit_background(img)
    feats, cand = edge_features(img, bg.image, relative_distance(img, bg), max(1.25 * bg.noise, 0.03))
    p = forest.probability(feats, cand)
    band = outline_band(truth)
    inside = cv2.erode(truth.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool) & cand
    outside = ~cv2.dilate(truth.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool) & cand
    on, off = p[band & cand], p[inside | outside]
    assert len(on) > 200 and len(off) > 50
    # Ranking: an outline candidate scores above a non-outline one in most pairs (ROC AUC).
    from scipy.stats import mannwhitneyu

    auc = mannwhitneyu(on, off).statistic / (len(on) * len(off))
    assert auc > 0.8 and on.mean() > 0.6, (auc, on.mean(), off.mean())  # chance is 0.5


def test_retraining_is_reproducible_from_a_seed(tmp_path):
    opts = TrainOptions(seed=3, images=2, samples_per_class=400, trees=5, max_depth=6)
    a = train(opts, tmp_path / "a" / "edge_forest.yml.gz", log=lambda *_: None)
    b = train(opts, tmp_path / "b" / "edge_forest.yml.gz", log=lambda *_: None)
    assert a["samples"] == b["samples"] and a["importance"] == b["importance"]
    rng = np.random.default_rng(0)
    x = rng.uniform(0, 5, (500, 12)).astype(np.float32)
    fa = EdgeForest.load(tmp_path / "a" / "edge_forest.yml.gz")
    fb = EdgeForest.load(tmp_path / "b" / "edge_forest.yml.gz")
    cand = np.ones((500,), bool)
    np.testing.assert_array_equal(fa.probability(x, cand), fb.probability(x, cand))


def test_mask_cli_writes_mask_and_cutout(tmp_path, views):
    from scant_core.project import write_image

    img, truth, *_ = views[2]
    src = write_image(tmp_path / "edof.tif", img)
    run = subprocess.run([SCANT, "mask", str(src), "--output", str(tmp_path / "m.png"),
                          "--cutout", str(tmp_path / "c.png"), "--jpeg"], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert cv2.imread(str(tmp_path / "m.png"), cv2.IMREAD_UNCHANGED).shape == truth.shape
    assert (tmp_path / "c.png").is_file() and (tmp_path / "c.jpg").is_file()
    bad = tmp_path / "broken.tif"
    bad.write_bytes(src.read_bytes()[:500])
    run = subprocess.run([SCANT, "mask", str(bad), "-o", str(tmp_path / "x.png")],
                         capture_output=True, text=True)
    assert run.returncode == 2 and "broken.tif" in run.stdout + run.stderr


def test_structured_detector_without_a_model_file_is_a_clear_error(views, tmp_path):
    opts = MaskOptions(detector="structured", structured_model=str(tmp_path / "model.yml.gz"))
    with pytest.raises(FileNotFoundError, match="model.yml.gz: structured-edge model not found"):
        mask_image(views[0][0], opts)


def test_config_masking_options_convert_the_reference_pixel_sizes():
    from scant_core.config import MaskingOptions

    m = MaskingOptions.model_validate({"min_artifact_white_px": 2250, "threshold_min": 175})
    assert m.min_speck_fraction == pytest.approx(2250 / 1500**2) and m.detector == "threshold"
    with pytest.raises(ValueError, match="structured_model"):
        MaskingOptions(detector="structured")


def _pinned_body(h: int = 2000, w: int = 3000, seed: int = 3):
    """A drawn view: a polished pin whose highlight matches the dome, leaving the frame at the top,
    over a dark body with a leg looping back to it round a pocket of dome. Returns the image, the
    pin's highlight stripe and the pocket. Drawn in proportion to the width (3000 px: as given)."""
    rng = np.random.default_rng(seed)
    k = w / 3000.0

    def px(v):
        return int(round(v * k))

    dome = np.array([182.0, 172.0, 176.0])
    img = np.tile(dome, (h, w, 1))
    cx = w // 2
    xs = np.arange(w)
    # The pin, 80 px wide: grey at its sides, shading up to exactly the dome's colour on its axis.
    u = np.clip((xs - cx) / (40.0 * k), -1, 1)
    shade = np.cos(u * np.pi / 2) ** 2  # 1 on the axis, 0 at the sides
    pin_rows = slice(0, h // 2)
    on_pin = np.abs(xs - cx) < 40 * k
    col = (1 - shade)[:, None] * np.array([95.0, 95.0, 100.0]) + shade[:, None] * dome
    img[pin_rows, on_pin] = col[on_pin]
    body = np.zeros((h, w), np.uint8)
    cv2.ellipse(body, (cx, h // 2 + px(250)), (px(500), px(300)), 0, 0, 360, 1, -1)
    leg = np.zeros((h, w), np.uint8)
    loop = (cx + px(650), h // 2 + px(250))
    cv2.ellipse(leg, loop, (px(300), px(200)), 0, 0, 360, 1, px(40))  # a loop touching the body
    pocket = np.zeros((h, w), np.uint8)
    cv2.ellipse(pocket, loop, (px(260), px(160)), 0, 0, 360, 1, -1)
    pocket &= 1 - body
    img[(body | leg) > 0] = (70.0, 45.0, 30.0)
    img = cv2.GaussianBlur(img, (0, 0), 1.0) + rng.normal(0, 1.5, img.shape)
    stripe = np.zeros((h, w), bool)
    stripe[0:h // 2 - px(20), np.abs(xs - cx) < 8 * k] = True
    inner_pocket = cv2.erode(pocket, np.ones((9, 9), np.uint8)) > 0
    return np.clip(img, 0, 255).astype(np.uint8), stripe, inner_pocket


# 3000 px: the outline is traced at under half the resolution and enclosed regions are decided
# at full resolution; 1200 px: at the working resolution.
@pytest.mark.parametrize("size", [(2000, 3000), (800, 1200)])
def test_a_pin_highlight_the_colour_of_the_dome_stays_while_a_pocket_of_dome_goes(size):
    img, stripe, pocket = _pinned_body(*size)
    assert stripe.sum() > 1000 and pocket.sum() > 10000
    mask = mask_image(img).mask > 0
    assert mask[stripe].mean() > 0.99, mask[stripe].mean()
    assert (~mask[pocket]).mean() > 0.99, (~mask[pocket]).mean()
    # Without the rim rule (every enclosed dome-coloured region is dome), the highlight is cut out;
    # so it is without closing the frame's edge, where the stripe leaves the frame.
    for off in (MaskOptions(pocket_slope=0.0), MaskOptions(frame_gap_fraction=0.0)):
        plain = mask_image(img, off).mask > 0
        assert plain[stripe].mean() < 0.5, (off, plain[stripe].mean())


def test_on_a_frame_four_times_softer_the_pocket_still_goes_and_the_highlight_stays():
    """The scene above drawn at 600 x 800 and enlarged 4x (edges four times wider, as on the 20 MP
    benchmark view): the rim's slope per pixel is a quarter, so the rim rule scales it by the image's
    measured edge sharpness (MaskOptions.pocket_sharpness). The highlight's shading softens alike
    and stays; without the scaling the pocket of dome is filled at the old outline share 0.3 (at the
    default 0.5 the pocket goes without it too: the share keeps less of the soft rim)."""
    small, stripe, pocket = _pinned_body(600, 800)
    img = cv2.resize(small, (3200, 2400), interpolation=cv2.INTER_CUBIC)
    big = lambda m: cv2.resize(m.astype(np.uint8), (3200, 2400), interpolation=cv2.INTER_NEAREST) > 0  # noqa: E731
    stripe, pocket = big(stripe), big(cv2.erode(pocket.astype(np.uint8), np.ones((3, 3), np.uint8)))
    mask = mask_image(img).mask > 0
    assert mask[stripe].mean() > 0.99, mask[stripe].mean()
    assert (~mask[pocket]).mean() > 0.99, (~mask[pocket]).mean()
    quarter = mask_image(img, MaskOptions(edge_fraction=0.3)).mask > 0
    assert quarter[stripe].mean() > 0.99 and (~quarter[pocket]).mean() > 0.99, (~quarter[pocket]).mean()
    per_pixel = mask_image(img, MaskOptions(edge_fraction=0.3, pocket_sharpness=0.0)).mask > 0
    assert (~per_pixel[pocket]).mean() < 0.5, (~per_pixel[pocket]).mean()
