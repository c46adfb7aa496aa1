"""The large-frame path of the stacker (from 3000 px wide: half-size index map, grey decoding in
pass 1, the half-resolution blend resampled only near each slice's mask)."""

import cv2
import numpy as np
import pytest

from scant_core.project import write_image
from scant_core.stacking import StackingError, StackOptions, focus_stack
from scant_core.stacking import blend as blend_mod
from scant_core.stacking.stacker import GREY_DECODE_WIDTH, FocusStacker


def test_the_half_resolution_blend_sees_nothing_beyond_the_masks_reach():
    """A slice resampled only within the pyramid's reach of the blocks its mask touches (zero
    elsewhere): its pyramid, weighed by the mask's Gaussian pyramid, is the whole box's exactly
    once the resampling is the same, and the resampled pixels are the whole box's to OpenCV's
    1/32 px rounding of the sub-pixel position (which moves with a tile's offset)."""
    rng = np.random.default_rng(0)
    h, w = 768, 1536  # full resolution; the blocks (64 px) are at full, the box at half resolution
    half = cv2.GaussianBlur(rng.uniform(0, 255, (h // 2, w // 2, 3)).astype(np.uint8), (0, 0), 3.0)
    idx_half = np.zeros((h // 2, w // 2), np.uint8)
    idx_half[40:90, 60:150] = 1  # the slice's mask: two patches far apart
    idx_half[250:300, 600:700] = 1
    full_idx = cv2.resize(idx_half, (w, h), interpolation=cv2.INTER_NEAREST)
    mine = blend_mod._presence(full_idx, 2, blend_mod._BLOCK)[:, :, 1]
    levels = 4
    Th = np.array([[1.01, 0.002, -3.3], [-0.002, 1.01, -2.1], [0, 0, 1.0]])
    whole = cv2.warpAffine(half.astype(np.float32), Th[:2].astype(np.float32), (w // 2, h // 2),
                           flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    near = blend_mod._warp_near(half, Th, mine, (0, h // 2, 0, w // 2), 4 * 2 ** levels)
    done = near != 0
    assert 0.3 < (~done).mean() < 0.9  # most of the box was left out, the masks' surroundings not
    assert np.abs(whole - near)[done].max() < 0.3  # 8-bit levels: the 1/32 px rounding only
    mask = cv2.sepFilter2D((idx_half == 1).astype(np.float32), -1, blend_mod._PAIRED, blend_mod._PAIRED)
    weights = blend_mod.gaussian_pyramid(mask, levels)
    for a, b, m in zip(blend_mod.laplacian_pyramid(whole.copy(), levels),
                       blend_mod.laplacian_pyramid(whole * done, levels), weights):
        assert np.array_equal(a * m[..., None], b * m[..., None])  # nothing left out reaches the output


def _slices(w: int, h: int, n: int = 5) -> list[np.ndarray]:
    """n slices of one texture, each sharp in its own vertical band and blurred elsewhere."""
    rng = np.random.default_rng(1)
    tex = cv2.GaussianBlur(rng.uniform(0, 255, (h, w, 3)).astype(np.float32), (0, 0), 1.2)
    blurred = cv2.GaussianBlur(tex, (0, 0), 4.0)
    out = []
    for k in range(n):
        img = blurred.copy()
        band = slice(k * w // n, (k + 1) * w // n)
        img[:, band] = tex[:, band]
        img += rng.normal(0, 1.0, img.shape).astype(np.float32)
        out.append(np.clip(np.rint(img), 0, 255).astype(np.uint8))
    return out


@pytest.fixture(scope="module")
def wide_files(tmp_path_factory):
    slices = _slices(GREY_DECODE_WIDTH + 8, 640)
    folder = tmp_path_factory.mktemp("wide")
    files = []
    for k, s in enumerate(slices):
        files.append(folder / f"s{k}.tif")
        write_image(files[-1], s)
    return slices, files


def test_wide_files_are_decoded_to_grey_in_pass_one_and_fuse_as_the_arrays_do(wide_files, monkeypatch):
    slices, files = wide_files
    greys = []
    load_grey = FocusStacker._load_grey

    def counted(src):
        out = load_grey(src)
        greys.append(out is not None and out.ndim == 2)
        return out

    monkeypatch.setattr(FocusStacker, "_load_grey", staticmethod(counted))
    from_files = focus_stack(files, StackOptions(reference=0))
    # The first three are decoded in colour (asked for before the first showed the stack's width), the rest to grey.
    assert greys and all(greys) and len(greys) == len(files) - 3, greys
    from_arrays = focus_stack(slices, StackOptions(reference=0))
    assert from_files.kept == from_arrays.kept == list(range(len(files)))
    diff = from_files.edof.astype(float) - from_arrays.edof.astype(float)
    assert 10 * np.log10(255 ** 2 / max(np.mean(diff ** 2), 1e-12)) > 45.0  # grey rounding only
    assert np.mean(from_files.depth == from_arrays.depth) > 0.99


def test_a_wide_slice_with_other_channels_is_named(wide_files, tmp_path):
    """Pass 1 read it as grey (the fourth slice from the reference), so its channels show in pass 2:
    a one-line error naming it."""
    slices, files = wide_files
    odd = tmp_path / "grey.tif"
    write_image(odd, cv2.cvtColor(slices[3], cv2.COLOR_RGB2GRAY))
    with pytest.raises(StackingError, match=r"grey\.tif: .* channels differs from the stack's"):
        focus_stack([*files[:3], odd], StackOptions(reference=0))


def test_a_finest_level_tile_resampled_from_its_own_source_pixels_is_the_whole_frames():
    """Large frames resample each finest-level tile in float from the source pixels it reads (with
    the border's reflection where it reads beyond the slice): the same values as resampling the
    whole slice, to OpenCV's 1/32 px rounding of the sub-pixel position, inside, at the borders
    and where the tile lies wholly outside the slice."""
    rng = np.random.default_rng(2)
    src = cv2.GaussianBlur(rng.uniform(0, 255, (600, 900, 3)).astype(np.uint8), (0, 0), 3.0)
    T = np.array([[0.95, 0.003, 30.2], [-0.003, 0.95, 21.7], [0, 0, 1.0]])  # the slice smaller than the frame
    whole = cv2.warpAffine(src.astype(np.float32), T[:2].astype(np.float32), (900, 600), flags=cv2.INTER_CUBIC,
                           borderMode=cv2.BORDER_REFLECT)
    for r0, r1, c0, c1 in ((200, 280, 300, 444), (0, 80, 0, 80), (520, 600, 820, 900), (0, 16, 0, 16)):
        tile = blend_mod._warp_tile_float(src, T, (r0, r1, c0, c1))
        assert tile.shape == (r1 - r0, c1 - c0, 3)
        assert np.abs(tile - whole[r0:r1, c0:c1]).max() < 0.3, (r0, c0)
