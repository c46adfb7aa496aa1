"""Camera RAW slices (DNG here; CR2, NEF, ARW go the same way through LibRaw) stack as linear 16-bit.

The DNGs are Bayer mosaics written with tifffile, decoded by the real rawpy/LibRaw."""

import io
import json

import cv2
import numpy as np
import pytest

from scant_core.cli import main as scant
from scant_core.project import ProjectError, read_image
from scant_core.rawimage import to_display8
from scant_core.stacking import StackOptions, focus_stack

tifffile = pytest.importorskip("tifffile")
pytest.importorskip("rawpy")

WHITE = 4095


def dng_bytes(linear: np.ndarray) -> bytes:
    """An RGGB mosaic DNG of a linear RGB image in [0, 1] (12-bit, identity colour matrix, neutral white balance)."""
    h, w, _ = linear.shape
    v = np.clip(linear * WHITE + 0.5, 0, WHITE).astype(np.uint16)
    cfa = np.empty((h, w), np.uint16)
    cfa[0::2, 0::2] = v[0::2, 0::2, 0]
    cfa[0::2, 1::2] = v[0::2, 1::2, 1]
    cfa[1::2, 0::2] = v[1::2, 0::2, 1]
    cfa[1::2, 1::2] = v[1::2, 1::2, 2]
    identity = (1, 1, 0, 1, 0, 1, 0, 1, 1, 1, 0, 1, 0, 1, 0, 1, 1, 1)
    buf = io.BytesIO()
    tifffile.imwrite(buf, cfa, photometric=32803, extratags=[
        (50706, "B", 4, (1, 4, 0, 0), True), (50707, "B", 4, (1, 1, 0, 0), True),  # DNG version
        (50708, "s", 0, "scant test", True), (33421, "H", 2, (2, 2), True), (33422, "B", 4, (0, 1, 1, 2), True),
        (50714, "H", 1, 0, True), (50717, "H", 1, WHITE, True), (50721, "2i", 9, identity, True),
        (50728, "2I", 3, (1, 1, 1, 1, 1, 1), True)])
    return buf.getvalue()


def scene(h=256, w=384, seed=0):
    """A grey 1/f-ish texture between 5 % and 45 % of white: linear light, as a sensor records it."""
    rng = np.random.default_rng(seed)
    t = sum(cv2.resize(rng.random((h // s, w // s)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC) / s
            for s in (1, 2, 4, 8))
    t = (t - t.min()) / (t.max() - t.min())
    return np.repeat((0.05 + 0.4 * t)[..., None], 3, axis=2)


@pytest.fixture(scope="module")
def raw_stack(tmp_path_factory):
    """Three slices: the left, middle and right thirds sharp in slices 0, 1 and 2, the rest defocused."""
    folder = tmp_path_factory.mktemp("raw")
    truth = scene()
    blurred = cv2.GaussianBlur(truth, (0, 0), 4.0)
    w = truth.shape[1]
    paths = []
    for k in range(3):
        img = blurred.copy()
        img[:, k * w // 3:(k + 1) * w // 3] = truth[:, k * w // 3:(k + 1) * w // 3]
        p = folder / f"IMG_{k:04d}.DNG"
        p.write_bytes(dng_bytes(img))
        paths.append(p)
    return folder, paths, truth


def test_a_raw_slice_reads_as_linear_16_bit_rgb():
    flat = np.zeros((64, 96, 3))
    flat[:, :48], flat[:, 48:] = 0.1, 0.4  # four times the light on the right
    img = read_image_bytes(dng_bytes(flat))
    assert img.dtype == np.uint16 and img.shape == (64, 96, 3)
    left, right = img[8:-8, 8:40].astype(float).mean(), img[8:-8, 56:-8].astype(float).mean()
    assert right / left == pytest.approx(4.0, rel=0.03)  # linear: no tone curve, no auto-brightening


def read_image_bytes(data: bytes, tmp=None):
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "x.dng"
        p.write_bytes(data)
        return read_image(p)


def test_raw_slices_stack_into_a_16_bit_linear_edof_with_each_third_from_its_sharp_slice(raw_stack):
    _, paths, truth = raw_stack
    res = focus_stack(paths, StackOptions(drop_blurred=False))
    assert res.edof.dtype == np.uint16 and res.edof.shape == truth.shape
    w = truth.shape[1]
    for k in range(3):
        third = res.depth[16:-16, k * w // 3 + 16:(k + 1) * w // 3 - 16]
        assert np.mean(third == k) > 0.9, (k, np.bincount(third.ravel()))
    # The fused detail is the sharp slices' detail: high-pass energy near the truth's, far above the blur's.
    grey = res.edof[..., 1].astype(np.float32) / 65535.0
    hp = lambda g: float(np.std(g - cv2.GaussianBlur(g, (0, 0), 2.0)))  # noqa: E731
    sharp, soft = hp(read_image(paths[0])[..., 1][:, : w // 3].astype(np.float32) / 65535.0), \
        hp(read_image(paths[1])[..., 1][:, : w // 3].astype(np.float32) / 65535.0)
    assert hp(grey[16:-16, 16:-16]) > 0.8 * sharp > 2 * soft


def test_scant_stack_writes_raw_slices_as_a_16_bit_tiff_or_an_srgb_jpeg(raw_stack, capsys):
    folder, paths, _ = raw_stack
    tif, jpg = folder / "edof.tif", folder / "edof.jpg"
    assert scant(["stack", *map(str, paths), "-o", str(tif), "--keep-all"]) == 0
    assert scant(["stack", *map(str, paths), "-o", str(jpg), "--keep-all", "--json"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["kept"] == 3
    t = cv2.imread(str(tif), cv2.IMREAD_UNCHANGED)[..., ::-1]
    j = cv2.imread(str(jpg))[..., ::-1]
    assert t.dtype == np.uint16 and j.dtype == np.uint8
    # The JPEG is the TIFF through sRGB's curve (not OpenCV's saturation of 16 bits into 8: all white),
    # compared smoothed: JPEG's chroma subsampling takes the demosaiced mosaic's colour noise.
    smooth = lambda a: cv2.GaussianBlur(a.astype(np.float32), (0, 0), 3.0)  # noqa: E731
    assert np.abs(smooth(j) - smooth(to_display8(t))).mean() < 2.5 and 60 < j.mean() < 200


def test_a_truncated_raw_slice_is_named_and_left_out_and_the_rest_stacks(raw_stack, tmp_path, capfd):
    _, paths, _ = raw_stack
    broken = tmp_path / "IMG_9999.DNG"
    broken.write_bytes(paths[1].read_bytes()[:300])
    with pytest.raises(ProjectError, match=r"IMG_9999.DNG: cannot be decoded by rawpy"):
        read_image(broken)
    assert scant(["stack", str(paths[0]), str(broken), str(paths[2]), "-o", str(tmp_path / "e.tif"), "--keep-all"]) == 0
    # The console is stderr; rich wraps long lines, and folds a long path anywhere (a worker's tmp path
    # is longer): compared without any whitespace.
    out = "".join(capfd.readouterr().err.split())
    assert "notused:" in out and "IMG_9999.DNG:cannotbedecodedbyrawpy" in out and "2of3slices" in out
