"""Masking on drawn insects made without scant_core.synthetic (benchmarks/independent_masks.py).

The truth is each pixel's coverage from a 4x rendering (specimen where coverage >= 0.5), so an
outline that is systematically too wide shows, and dome enclosed by crossing legs is known.
"""

import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from scant_core.masking import MaskOptions, fit_background, mask_image

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from independent_masks import enclosed_background, make_view  # noqa: E402
from masking_worlds import outline_bias, outline_length  # noqa: E402


@pytest.fixture(scope="module")
def views():
    # One of each variant (normal, pale on pale, dark on dark), at 800 x 600.
    return [make_view(seed, (800, 600)) for seed in (2000, 2001, 2002)]


def test_enclosed_background_stays_background(views):
    kept, total = 0, 0
    for v in views:
        enc = enclosed_background(v.truth)
        assert enc.sum() > 500  # the loop, the crossings and the gaps next to the thorax
        mask = mask_image(v.image).mask
        kept += int((mask[enc] == 0).sum())
        total += int(enc.sum())
    assert kept / total > 0.95, kept / total


def test_outlines_are_within_half_a_pixel_on_average(views):
    biases = []
    for v in views:
        mask = mask_image(v.image).mask > 0
        # Only near the specimen: far errors (dark corners) are not the outline's.
        near = cv2.dilate(v.truth.astype(np.uint8), np.ones((17, 17), np.uint8)) > 0
        biases.append(outline_bias(mask & near, float(v.coverage.sum()), outline_length(v.truth)))
    assert abs(np.mean(biases)) < 0.5, biases
    assert max(abs(b) for b in biases) < 0.8, biases


def _legs_and_pinhole(h=1200, w=1600, seed=5):
    """A dark body with two legs crossing next to it (a small pocket of dome, about 6 x 6 px,
    between them and the body: under the 38 px that min_hole_fraction calls a pinhole at this size) and, on a wide leg, a pale spot that the local-contrast test
    drops (a pinhole in the mask that must fill)."""
    rng = np.random.default_rng(seed)
    dome = np.array([200.0, 196.0, 188.0])
    img = np.tile(dome, (h, w, 1))
    spec = np.zeros((h, w), np.uint8)
    cv2.ellipse(spec, (400, 300), (160, 70), 0, 0, 360, 1, -1)
    cv2.line(spec, (380, 370), (420, 395), 1, 3)  # two legs crossing below the body:
    cv2.line(spec, (420, 370), (380, 395), 1, 3)  # a small triangle of dome above the crossing
    cv2.line(spec, (560, 300), (700, 300), 1, 6)  # a wide leg with a pale spot
    img[spec > 0] = (60.0, 40.0, 25.0)
    spot = np.zeros((h, w), np.uint8)
    cv2.rectangle(spot, (640, 299), (641, 300), 1, -1)
    img[spot > 0] = 0.35 * np.array([60.0, 40.0, 25.0]) + 0.65 * dome
    img = cv2.GaussianBlur(img, (0, 0), 0.6) + rng.normal(0, 1.5, img.shape)
    pocket = np.zeros((h, w), np.uint8)
    cv2.fillPoly(pocket, [np.array([[388, 370], [412, 370], [400, 378]], np.int32)], 1)
    pocket &= 1 - cv2.dilate(spec, np.ones((5, 5), np.uint8))
    return np.clip(img, 0, 255).astype(np.uint8), pocket > 0, spot > 0


def test_a_small_pocket_between_legs_stays_dome_and_a_pinhole_fills():
    img, pocket, spot = _legs_and_pinhole()
    assert pocket.sum() >= 4
    mask = mask_image(img).mask > 0
    assert (~mask[pocket]).all(), int(mask[pocket].sum())
    assert mask[spot].all()


def outline_band(v) -> np.ndarray:
    """Pixels the specimen's outline partly covers as rendered (true opacity strictly between 0 and 1,
    grown by a pixel), away from the semi-transparent wing, whose inside is partial everywhere."""
    off_wing = cv2.dilate(v.wing, np.ones((5, 5), np.uint8)) == 0
    edge = ((v.opacity > 0.02) & (v.opacity < 0.98) & off_wing).astype(np.uint8)
    return (cv2.dilate(edge, np.ones((3, 3), np.uint8)) > 0) & off_wing


def test_cutout_alpha_follows_the_rendered_opacity_on_the_outline(views, tmp_path):
    """The cut-out's soft alpha against the image's true opacity on the outline: less than half the
    hard mask's error (measured: 0.17-0.18 hard, 0.07-0.08 soft), so no dome-coloured rim."""
    from scant_core.masking import write_cutouts
    from scant_core.project import read_image

    for v in views:
        band = outline_band(v)
        mask = mask_image(v.image).mask
        write_cutouts(v.image, mask, tmp_path / "c.png", tmp_path / "c.jpg")
        alpha = read_image(tmp_path / "c.png")[:, :, 3].astype(np.float32) / 255.0
        hard_err = float(np.abs((mask > 0) - v.opacity)[band].mean())
        soft_err = float(np.abs(alpha - v.opacity)[band].mean())
        assert band.sum() > 2000 and soft_err < 0.5 * hard_err, (v.seed, v.variant, soft_err, hard_err)


def test_on_a_green_screen_cast_shadows_stay_background():
    """A green screen with the specimen's soft shadow cast on it (variant chroma): the auto background
    model switches to chroma and the shadow stays background (measured IoU 0.96-0.97; the dome model
    takes the shadow for specimen: 0.59-0.66), while on the white dome auto stays the dome's."""
    from scant_core.masking import MaskOptions

    v = make_view(2003, (800, 600), variant="chroma")
    auto, dome = mask_image(v.image), mask_image(v.image, MaskOptions(background="dome"))
    iou = lambda m: ((m > 0) & v.truth).sum() / ((m > 0) | v.truth).sum()  # noqa: E731
    assert auto.mode == "chroma" and auto.record()["background"] == "chroma"
    assert iou(auto.mask) > 0.95 and iou(dome.mask) < 0.8, (iou(auto.mask), iou(dome.mask))
    assert mask_image(make_view(2000, (400, 300)).image).mode == "dome"


def test_membranes_are_kept_whole_and_labelled_apart(views):
    """The semi-transparent wing: the main mask holds at least as much of it as without the membrane
    step (the faint one of seed 2001: 0.757 -> 0.782 measured), and the membrane label covers the bare
    membrane (IoU measured 0.60, 0.40, 0.67 on the three views; precision 0.998-1.0: neither the
    pale body of the pale-on-pale view nor the outline's partial pixels are taken for membrane). Otsu
    on the distance (the benchmark's baseline) keeps less of the membrane (0.64 against 0.998 on the
    benchmark's views)."""
    from masking import otsu_mask

    from scant_core.masking import MaskOptions

    gains, ious, otsu, ours = [], [], [], []
    for v in views:
        wing = v.wing >= 0.5
        before = mask_image(v.image, MaskOptions(membrane=None)).mask > 0
        res = mask_image(v.image)
        after = res.mask > 0
        assert res.membrane is not None, (v.seed, v.variant)
        mem = res.membrane > 0
        assert not (mem & ~after).any()  # the membrane is specimen too
        assert after[wing].mean() >= before[wing].mean(), (v.seed, before[wing].mean(), after[wing].mean())
        gains.append(after[wing].mean() - before[wing].mean())
        ours.append(after[wing].mean())
        otsu.append((otsu_mask(v.image) > 0)[wing].mean())
        assert (mem & wing).sum() / mem.sum() > 0.97, (v.seed, v.variant)
        ious.append((mem & wing).sum() / (mem | wing).sum())
    assert max(gains) > 0.01, gains
    assert min(ious) > 0.3 and np.mean(ious) > 0.5, ious
    assert np.mean(ours) > np.mean(otsu) + 0.05, (ours, otsu)


def test_no_membrane_is_reported_on_an_opaque_specimen():
    """The leg-and-pinhole scene has no membrane: no label, the record says 0 px."""
    img, _, _ = _legs_and_pinhole()
    res = mask_image(img)
    assert res.membrane is None and res.record()["membrane_px"] == 0


def test_scant_mask_writes_the_membrane_label_beside_the_mask(tmp_path):
    from scant_core.cli import main as scant

    v = make_view(2000, (400, 300))
    src = tmp_path / "view.png"
    cv2.imwrite(str(src), cv2.cvtColor(v.image, cv2.COLOR_RGB2BGR))
    assert scant(["mask", str(src), "-o", str(tmp_path / "m.png")]) == 0
    mem = cv2.imread(str(tmp_path / "m.membrane.png"), cv2.IMREAD_GRAYSCALE)
    mask = cv2.imread(str(tmp_path / "m.png"), cv2.IMREAD_GRAYSCALE)
    assert mem is not None and mem.shape == mask.shape and (mem > 0).sum() > 200
    assert ((mem > 0) & (v.wing >= 0.5)).sum() / (mem > 0).sum() > 0.95 and not ((mem > 0) & (mask == 0)).any()


def test_the_masking_stage_writes_the_membrane_label_only_where_one_is_found(tmp_path):
    """`pipeline.mask_view`: masks/<view>.membrane.png beside the mask, named in the record; a view
    without membrane gets none, and a stale one from an earlier run goes."""
    from scant_core.config import ScanConfig
    from scant_core.pipeline import mask_view
    from scant_core.project import ProjectPaths, write_image

    paths, cfg = ProjectPaths(tmp_path), ScanConfig()
    paths.edof_dir.mkdir(parents=True)
    write_image(paths.edof_image("winged"), make_view(2000, (400, 300)).image)
    write_image(paths.edof_image("opaque"), _legs_and_pinhole(300, 400)[0])
    rec = mask_view(tmp_path, cfg, "winged")
    label = paths.masks_dir / "winged.membrane.png"
    assert rec["membrane"] == "masks/winged.membrane.png" and rec["membrane_px"] > 200
    assert (cv2.imread(str(label), cv2.IMREAD_GRAYSCALE) > 0).sum() == rec["membrane_px"]
    stale = paths.masks_dir / "opaque.membrane.png"
    stale.write_bytes(label.read_bytes())
    rec = mask_view(tmp_path, cfg, "opaque")
    assert "membrane" not in rec and rec["membrane_px"] == 0 and not stale.exists()


def _dark_corner_and_edge_part(h=600, w=800, seed=7):
    """A dome whose top-left corner alone falls steeply into shadow (the radial rim model cannot
    follow one corner), a brown body in the middle, and a brown part of the specimen cut by the
    frame's bottom-right edge, apart from the body: the shadow goes, the part stays."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    r = np.hypot(xx / w, yy / h)  # 0 at the top-left corner
    gain = 1 - 0.55 * np.clip((0.22 - r) / 0.22, 0, 1) ** 1.5
    img = np.array([200.0, 196.0, 188.0])[None, None, :] * gain[:, :, None]
    spec = np.zeros((h, w), np.uint8)
    cv2.ellipse(spec, (400, 300), (150, 60), 10, 0, 360, 1, -1)
    part = np.zeros((h, w), np.uint8)
    cv2.ellipse(part, (w - 5, h - 40), (40, 14), 30, 0, 360, 1, -1)
    img[(spec | part) > 0] = (95.0, 62.0, 35.0)
    img = cv2.GaussianBlur(img, (0, 0), 0.7) + rng.normal(0, 1.5, img.shape)
    corner = r < 0.15
    return np.clip(img, 0, 255).astype(np.uint8), corner, part > 0


def test_a_dark_frame_corner_is_never_specimen_but_a_part_at_the_frame_edge_stays():
    img, corner, part = _dark_corner_and_edge_part()
    mask = mask_image(img).mask > 0
    assert not mask[corner].any(), int(mask[corner].sum())
    assert mask[part].mean() > 0.95, mask[part].mean()
    # The rule is what does it: without it the shadowed corner is specimen.
    plain = mask_image(img, MaskOptions(rim_max_sine=0.0)).mask > 0
    assert plain[corner].mean() > 0.5, plain[corner].mean()


def test_outline_at_half_coverage_is_within_a_third_of_a_pixel(views):
    """MaskOptions(edge_fraction=0.5), the default since 2026-12-22: the outline where each pixel is
    half covered (this world's truth), with thin legs and antennae kept; closer than the old 0.3."""
    from scant_core.evaluate import recall, thin_mask

    old, half = [], []
    for v in views:
        near = cv2.dilate(v.truth.astype(np.uint8), np.ones((17, 17), np.uint8)) > 0
        length, area = outline_length(v.truth), float(v.coverage.sum())
        old.append(outline_bias((mask_image(v.image, MaskOptions(edge_fraction=0.3)).mask > 0) & near, area, length))
        m = mask_image(v.image, MaskOptions(edge_fraction=0.5)).mask > 0
        half.append(outline_bias(m & near, area, length))
        assert recall(m, thin_mask(v.labels, v.label_names) & v.truth) > 0.95, v.seed
    assert max(abs(b) for b in half) < 0.35, half
    assert np.mean(np.abs(half)) < np.mean(np.abs(old)), (half, old)


def _encoded_dark_specimen(gamma: float, seed: int = 5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A dark body with legs on a bright dome, mixed by coverage in linear light (4x), blurred,
    then encoded as a camera with ``gamma`` would (linear ** gamma), with noise: image, coverage, truth."""
    rng = np.random.default_rng(seed)
    h, w, ss = 240, 320, 4
    shape = np.zeros((h * ss, w * ss), np.uint8)
    cv2.ellipse(shape, (w * ss // 2, h * ss // 2), (90 * ss, 45 * ss), 10, 0, 360, 1, -1)
    for k in range(6):
        x = (100 + 24 * k) * ss
        cv2.line(shape, (x, h * ss // 2), (x + (k - 2) * 12 * ss, (20 if k % 2 else h - 20) * ss), 1, 3 * ss)
    cover = cv2.resize(shape.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
    dome, body = np.array([0.80, 0.78, 0.74], np.float32), np.array([0.05, 0.035, 0.02], np.float32)
    linear = cover[..., None] * body + (1 - cover[..., None]) * dome
    linear = cv2.GaussianBlur(linear, (0, 0), 0.7)
    encoded = 255.0 * np.clip(linear, 0, 1) ** gamma + rng.normal(0, 1.5, linear.shape)
    return np.clip(np.rint(encoded), 0, 255).astype(np.uint8), cover, cover >= 0.5


def test_the_linear_distance_measures_coverage_whatever_the_tone_curve():
    """Encoded as a camera with gamma 0.55 would, a half-covered pixel of a dark leg shows only about
    a third of the leg's encoded contrast (so a share of the encoded contrast is not a coverage);
    in linear light (background.linear_distance, MaskOptions.gamma) it shows half, as on a linear camera."""
    from scant_core.masking.background import linear_distance, relative_distance

    for gamma in (0.55, 1.0):
        img, cover, _ = _encoded_dark_specimen(gamma)
        dome = fit_background(img)
        half = (cover > 0.4) & (cover < 0.6)
        shares = {}
        for name, d in (("encoded", relative_distance(img, dome)), ("linear", linear_distance(img, dome.image, gamma))):
            d = d.astype(np.float32)
            shares[name] = float(np.median((d / np.maximum(cv2.dilate(d, np.ones((5, 5), np.uint8)), 1.0))[half]))
        assert abs(shares["linear"] - 0.5) < 0.05, (gamma, shares)
        if gamma < 1:
            assert shares["encoded"] < 0.42, shares
        else:
            assert abs(shares["encoded"] - shares["linear"]) < 0.01, shares
    # The mask's outline follows: a smaller share in linear light keeps more of the edge (not less).
    img, cover, truth = _encoded_dark_specimen(0.55)
    length, area = outline_length(truth), float(cover.sum())
    plain = outline_bias(mask_image(img, MaskOptions(edge_fraction=0.3)).mask > 0, area, length)
    undone = outline_bias(mask_image(img, MaskOptions(edge_fraction=0.3, gamma=0.55)).mask > 0, area, length)
    assert undone > plain + 0.1, (undone, plain)


def test_mask_options_take_the_tone_curve_from_the_camera_section():
    from scant_core.config import ScanConfig

    cfg = ScanConfig()
    assert MaskOptions.from_config(cfg.masking).gamma == 1.0
    cfg.camera.gamma = 0.6
    assert MaskOptions.from_config(cfg.masking, cfg.camera).gamma == 0.6


def test_the_outline_share_and_the_rim_rule_come_from_the_masking_section(tmp_path):
    import pydantic

    from scant_core.config import ScanConfig

    cfg = ScanConfig()
    assert MaskOptions.from_config(cfg.masking) == MaskOptions()  # the file's defaults are the library's
    cfg.masking.edge_fraction, cfg.masking.rim_max_sine = 0.5, 0.0
    opts = MaskOptions.from_config(cfg.masking)
    assert opts.edge_fraction == 0.5 and opts.rim_max_sine == 0.0
    with pytest.raises(pydantic.ValidationError, match="edge_fraction"):
        ScanConfig.model_validate({"masking": {"edge_fraction": 1.5}})


def test_scant_mask_takes_the_tone_curve_from_the_command_line(tmp_path):
    """`scant mask --gamma` places the outline in linear light as the pipeline does with scan.yaml's
    camera.gamma: on a gamma-0.55 image the outline keeps more of the edge than read as encoded; a
    tone curve out of range is a one-line error naming the option."""
    from scant_core.cli import main

    img, cover, truth = _encoded_dark_specimen(0.55)
    src = tmp_path / "view.png"
    cv2.imwrite(str(src), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    length, area = outline_length(truth), float(cover.sum())
    bias = {}
    for gamma in ("1", "0.55"):
        out = tmp_path / f"mask_{gamma}.png"
        assert main(["mask", str(src), "-o", str(out), "--gamma", gamma]) == 0
        bias[gamma] = outline_bias(cv2.imread(str(out), cv2.IMREAD_GRAYSCALE) > 0, area, length)
    # Measured 0.059 -> 0.135 px at the default share 0.5 (more at the old 0.3, where the share decided
    # more of a sharp edge's outline: docs/masking.md, "Where the share cannot act").
    assert bias["0.55"] > bias["1"] + 0.05, bias
    direct = outline_bias(mask_image(img, MaskOptions(gamma=0.55)).mask > 0, area, length)
    assert abs(direct - bias["0.55"]) < 1e-9  # the same masking as the library's entry point
    assert main(["mask", str(src), "-o", str(tmp_path / "bad.png"), "--gamma", "0"]) != 0
    assert not (tmp_path / "bad.png").exists()
