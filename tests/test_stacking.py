"""Focus stacking against the synthetic scanner's ground truth."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from scant_core.config import ScanConfig
from scant_core.project import write_image
from scant_core.stacking import StackingError, StackOptions, estimate_transform, focus_stack
from scant_core.synthetic import SyntheticCamera


def psnr(a, b, top=255.0):
    return 10 * np.log10(top**2 / np.mean((a.astype(float) - b.astype(float)) ** 2))


def _stack_config() -> ScanConfig:
    cfg = ScanConfig()
    cfg.camera.width_px, cfg.camera.height_px = 640, 480
    cfg.camera.gamma, cfg.camera.exposure_us = 0.6, 30000.0
    cfg.scan.z = {"min_mm": -62.0, "max_mm": -38.0, "step_mm": 3.0}
    return ScanConfig.model_validate(cfg.model_dump())


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    """A 9-slice stack of one view at 640 x 480, its ground truth, and two far-out-of-focus extras."""
    cfg = _stack_config()
    sc = SyntheticCamera(cfg)
    rng = np.random.default_rng(5)
    folder = tmp_path_factory.mktemp("stack")
    x, y = 20.0, 60.0
    zs = cfg.slices()
    files = []
    for z in zs:
        files.append(write_image(folder / f"z{z:+08.3f}.tif", sc.capture(x, y, z, rng).image))
    gt = sc.all_in_focus(x, y, zs[len(zs) // 2]).image
    # Focused 30 mm in front of and behind the specimen: nothing in focus at all.
    extras = [write_image(folder / f"blur{z}.tif", sc.capture(x, y, z, rng).image) for z in (-95.0, -5.0)]
    return files, gt, extras


def test_alignment_recovers_scale_and_shift():
    rng = np.random.default_rng(0)
    m = 40  # both images cut from one larger texture, as neighbouring slices are: no empty borders
    big = cv2.GaussianBlur(rng.random((480 + 2 * m, 640 + 2 * m)).astype(np.float32), (0, 0), 2.0)
    base = big[m:m + 480, m:m + 640]
    A = np.array([[1.012, 0.0, 3.3], [0.0, 1.012, -2.1]])  # moving -> base pixels
    moving = cv2.warpAffine(big, A + [[0, 0, m], [0, 0, m]], (640, 480), flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP)
    corners = np.array([[0, 0, 1], [639, 0, 1], [0, 479, 1], [639, 479, 1]], float).T
    for found in (estimate_transform(moving, base), estimate_transform(moving, base * 1.3 + 0.1)):
        err = np.abs(found @ corners - A @ corners).max()
        assert err < 0.1, f"corner error {err:.3f} px"


def test_generic_alignment_finds_each_slices_focus_plane_scale(stack):
    """Without the scan geometry, the transforms still land each slice's in-focus plane in the
    reference frame: the camera moves on a rail, so neighbour scales compose in 1/s - 1."""
    from scant_core.stacking import magnifications_for_stack
    from scant_core.stacking.alignment import centre_scaling

    files, _, _ = stack
    cfg = _stack_config()
    zs = cfg.slices()
    ref = len(zs) // 2
    mags = magnifications_for_stack(cfg.camera.focus_distance_mm,
                                    [cfg.hardware.geometry.pupil_distance.at(z) for z in zs], ref)
    corners = np.array([[0, 0, 1], [639, 0, 1], [0, 479, 1], [639, 479, 1]], float).T

    def worst(res):
        return max(np.abs(np.array(s.transform) @ corners - centre_scaling(mags[s.index], (480, 640))[:2]
                          @ corners).max() for s in res.slices if s.kept)

    rail, plain = worst(focus_stack(files)), worst(focus_stack(files, StackOptions(motion="lens")))
    # 9 steps of 3 mm: a 20 % magnification change across the stack.
    assert rail < 2.0 and rail < 0.7 * plain, (rail, plain)


def test_fused_image_beats_every_slice_and_a_naive_pick(stack):
    files, gt, _ = stack
    res = focus_stack(files)
    fused = psnr(res.edof, gt)
    imgs = [cv2.imread(str(f))[:, :, ::-1] for f in files]
    best_slice = max(psnr(i, gt) for i in imgs)
    lap = np.stack([np.abs(cv2.Laplacian(cv2.cvtColor(i, cv2.COLOR_RGB2GRAY).astype(np.float32), cv2.CV_32F))
                    for i in imgs])
    naive = np.take_along_axis(np.stack(imgs), lap.argmax(0)[None, :, :, None], 0)[0]
    assert fused > best_slice + 0.5, (fused, best_slice)
    assert fused > psnr(naive, gt) + 3.0
    assert res.edof.dtype == np.uint8 and res.edof.shape == gt.shape
    assert res.depth.shape == gt.shape[:2] and set(np.unique(res.depth)) <= set(res.kept)
    rec = res.record()
    assert len(rec["slices"]) == len(files) and rec["reference"] == len(files) // 2
    assert all(s["transform"] is not None for s in rec["slices"] if s["kept"])


def test_output_does_not_depend_on_the_threads(stack):
    """Pass 1 folds energies and pass 2 adds pyramids in slice order: one worker or two, the same bytes."""
    files, _, _ = stack
    one, two = focus_stack(files, StackOptions(workers=1)), focus_stack(files, StackOptions(workers=2))
    assert np.array_equal(one.edof, two.edof) and np.array_equal(one.depth, two.depth)


@pytest.mark.parametrize("scale", [0.5, 0.3])
def test_the_half_size_energy_map_of_large_frames_fuses_as_well(stack, scale):
    """From 3000 px wide the energy and index maps are half size (the 20 MP path); forced here on
    the small stack, it must still beat every slice and stay close to the full-size path. Other
    scales (``energy_scale``) go through the whole-frame steps."""
    files, gt, _ = stack
    full, half = focus_stack(files), focus_stack(files, StackOptions(energy_scale=scale))
    imgs = [cv2.imread(str(f))[:, :, ::-1] for f in files]
    assert half.depth.shape == gt.shape[:2] and set(np.unique(half.depth)) <= set(half.kept)
    assert psnr(half.edof, gt) > max(psnr(i, gt) for i in imgs) + 0.5
    assert psnr(half.edof, gt) > psnr(full.edof, gt) - 1.0, (psnr(half.edof, gt), psnr(full.edof, gt))
    x, y, w, h = half.common_rect
    fx, fy, fw, fh = full.common_rect
    assert fx - 2 <= x and fy - 2 <= y and x + w <= fx + fw + 2 and y + h <= fy + fh + 2


def test_prefilter_drops_slices_with_nothing_in_focus(stack):
    files, gt, extras = stack
    res = focus_stack([extras[0], *files, extras[1]])
    kept = [s.kept for s in res.slices]
    assert kept == [False] + [True] * len(files) + [False], [(s.score, s.noise_floor) for s in res.slices]
    assert "below threshold" in res.slices[0].reason
    # A dropped slice's transform was only a link of the chain, never checked: not reported.
    assert all((s.transform is None) == (not s.kept) for s in res.slices)
    assert "transform not reported" in res.slices[-1].reason
    assert psnr(res.edof, gt) > psnr(focus_stack(files).edof, gt) - 0.3  # dropping them costs nothing
    fixed = focus_stack(files, StackOptions(sharpness_threshold=1e9))
    assert fixed.passed_through and sum(s.kept for s in fixed.slices) == 1


def test_sixteen_bit_input_keeps_its_depth(stack):
    files, gt, _ = stack
    imgs16 = [cv2.imread(str(f))[:, :, ::-1].astype(np.uint16) * 257 for f in files]
    res = focus_stack(imgs16)
    assert res.edof.dtype == np.uint16
    assert psnr(res.edof, gt.astype(np.uint16) * 257, top=65535.0) > psnr(imgs16[len(files) // 2],
                                                                          gt.astype(np.uint16) * 257, top=65535.0)


def test_exposure_is_corrected_where_it_changed_and_left_where_only_focus_did(stack):
    """Defocus is not an exposure change: an unchanged stack keeps gain 1 on every slice (the
    percentile matching this replaced read the end slices' lost contrast as gains up to 1.4, and
    their darkest pixels went black). One slice exposed 13 % darker is brought back."""
    files, gt, _ = stack
    imgs = [cv2.imread(str(f))[:, :, ::-1] for f in files]
    plain = focus_stack(imgs)
    assert all(abs(s.gain - 1.0) < 0.01 and s.offset == 0.0 for s in plain.slices), [s.gain for s in plain.slices]
    dark = 2  # a slice away from the reference: its neighbours further out chain through it
    imgs[dark] = np.clip(np.rint(imgs[dark] * 0.87), 0, 255).astype(np.uint8)
    res = focus_stack(imgs)
    gains = [s.gain for s in res.slices]
    assert abs(gains[dark] * 0.87 - 1.0) < 0.01, gains
    assert all(abs(g - 1.0) < 0.01 for i, g in enumerate(gains) if i != dark), gains
    assert psnr(res.edof, gt) > psnr(plain.edof, gt) - 0.2
    assert np.count_nonzero(res.edof.max(axis=2) == 0) == 0


def test_unreadable_slices_are_named_and_skipped(stack, tmp_path):
    files, gt, _ = stack
    broken = tmp_path / "z+000.000.tif"
    broken.write_bytes(Path(files[0]).read_bytes()[:5000])
    res = focus_stack([*files[:4], broken, *files[4:]])
    rec = res.slices[4]
    assert not rec.kept and str(broken) in rec.reason and "truncated" in rec.reason
    assert psnr(res.edof, gt) > 30
    with pytest.raises(StackingError, match="empty stack"):
        focus_stack([])
    with pytest.raises(StackingError, match="no readable image"):
        focus_stack([broken])
    with pytest.raises(StackingError, match="'ring'.*'rail'.*'lens'"):
        StackOptions(motion="ring")


def test_stack_cli_writes_edof_depth_and_record(stack, tmp_path):
    import json
    import subprocess
    import sys

    files, gt, extras = stack
    out = tmp_path / "edof.tif"
    run = subprocess.run([sys.executable, "-m", "scant_core.cli", "stack", *map(str, [extras[0], *files]), "-o",
                          str(out), "--depth-map", str(tmp_path / "d.png"), "--record", str(tmp_path / "r.json")],
                         capture_output=True, text=True, cwd=Path(__file__).resolve().parents[1])
    assert run.returncode == 0, run.stderr
    assert f"not used: {extras[0]}" in " ".join(run.stderr.split())
    assert psnr(cv2.imread(str(out))[:, :, ::-1], gt) > 30
    assert cv2.imread(str(tmp_path / "d.png"), cv2.IMREAD_UNCHANGED).shape == gt.shape[:2]
    record = json.loads((tmp_path / "r.json").read_text())
    assert len(record["slices"]) == len(files) + 1
    # The motion model the default chose, and why, in the record and on the console.
    assert record["motion"]["chosen_by"] == "auto" and record["motion"]["model"] == "rail", record["motion"]
    assert f"motion: {record['motion']['reason']}" in " ".join(run.stderr.split())
    bad = subprocess.run([sys.executable, "-m", "scant_core.cli", "stack", str(tmp_path / "none.tif"), "-o",
                          str(tmp_path / "x.tif")], capture_output=True, text=True,
                         cwd=Path(__file__).resolve().parents[1])
    assert bad.returncode == 2 and "no readable image" in bad.stderr and "none.tif: no such image" in bad.stderr


def test_common_rect_lies_inside_every_slice():
    from scant_core.stacking.alignment import largest_common_rect

    valid = np.zeros((100, 160), bool)
    valid[10:90, 12:150] = True
    valid[10:20, 12:30] = False  # a corner cut off, as a zoomed-out slice leaves
    x, y, w, h = largest_common_rect(valid)
    assert valid[y:y + h, x:x + w].all() and w * h > 0.7 * valid.sum()
