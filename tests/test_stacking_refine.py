"""The full-resolution refinement of a neighbour step (alignment.refine_full_resolution) on a pair
with a known similarity transform, where part of the picture moves differently: the robust
(Tukey-weighted) fit must keep to the motion most of the picture has."""

import cv2
import numpy as np

from scant_core.stacking.alignment import refine_full_resolution, refinement_windows


def _corner_error(a, b, w, h):
    c = np.array([[0, 0, 1], [w - 1, 0, 1], [0, h - 1, 1], [w - 1, h - 1, 1]], float).T
    return float(np.linalg.norm(np.asarray(a)[:2] @ c - np.asarray(b)[:2] @ c, axis=0).max())


def _pair(w=1200, h=800, seed=2):
    """A textured frame and its neighbour (moving -> fixed: 0.3 % larger, shifted 0.4, -0.3 px),
    in which a fifth of the refinement windows see content that moved 3.6 px further (what an
    occlusion edge or a layer coming into focus looks like to the alignment)."""
    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), 1.2)
    tex += cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), 6.0) * 2
    s = 1.003
    true = np.array([[s, 0.0, (1 - s) * (w - 1) / 2 + 0.4], [0.0, s, (1 - s) * (h - 1) / 2 - 0.3]])
    fixed = cv2.warpAffine(tex, true, (w, h), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    other = cv2.warpAffine(tex, true + np.array([[0, 0, 3.0], [0, 0, 2.0]]), (w, h), flags=cv2.INTER_CUBIC,
                           borderMode=cv2.BORDER_REFLECT)
    moving = tex
    windows = refinement_windows(moving - cv2.GaussianBlur(moving, (0, 0), 3.0), 1.0, (h, w), grid=(6, 4),
                                 window=96)
    fixed = fixed.copy()
    for x0, y0 in windows[::5]:  # every fifth window: the neighbour's content there moved apart
        sl = (slice(y0 - 8, y0 + 96 + 8), slice(x0 - 8, x0 + 96 + 8))
        fixed[sl] = other[sl]
    noise = np.random.default_rng(seed + 1)
    fixed += noise.normal(0, 0.004, fixed.shape).astype(np.float32)
    moving = moving + noise.normal(0, 0.004, moving.shape).astype(np.float32)
    return moving, fixed, true, windows


def test_robust_refinement_keeps_to_the_majority_motion():
    moving, fixed, true, windows = _pair()
    h, w = moving.shape
    start = true.copy()
    start[:, 2] += (0.6, -0.5)  # a coarse estimate's error, as from quarter-size alignment images
    robust = refine_full_resolution(moving, fixed, start, windows, 96, 3.0, "similarity", robust=3.0)
    plain = refine_full_resolution(moving, fixed, start, windows, 96, 3.0, "similarity", robust=0.0)
    e_robust, e_plain = _corner_error(robust, true, w, h), _corner_error(plain, true, w, h)
    # Measured: least squares 1.5 px at the corners (pulled a third of the way to the fifth that
    # moved apart), the robust fit 0.36.
    assert e_plain > 1.0 and e_robust < 0.45 and e_plain > 3 * e_robust, (e_robust, e_plain)
    a = robust[:, :2]
    assert abs(a[0, 0] - a[1, 1]) < 1e-9 and abs(a[0, 1] + a[1, 0]) < 1e-9  # still one scale


def test_robust_refinement_matches_least_squares_on_a_clean_pair():
    """With no content that moves apart, the weights change nothing that matters."""
    moving, _, true, windows = _pair()
    h, w = moving.shape
    fixed = cv2.warpAffine(moving, true, (w, h), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    start = true.copy()
    start[:, 2] += (0.6, -0.5)
    robust = refine_full_resolution(moving, fixed, start, windows, 96, 3.0, "similarity", robust=3.0)
    plain = refine_full_resolution(moving, fixed, start, windows, 96, 3.0, "similarity", robust=0.0)
    assert _corner_error(robust, true, w, h) < 0.05 and _corner_error(plain, true, w, h) < 0.05


def test_predicted_deviation_grows_with_noise_and_weights_follow_it():
    """The refinement's predicted corner deviation (from its residuals and Gauss-Newton matrix) is
    larger on a noisier pair, and the step then leans more on the reduced images' estimate. (Only
    a lower bound of the error: on the clean pair 0.001 px predicted, 0.03 px found, from the
    resampling.)"""
    from scant_core.stacking.alignment import COARSE_FLOOR, weigh_refinement

    moving, _, true, windows = _pair()
    h, w = moving.shape
    clean = cv2.warpAffine(moving, true, (w, h), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    rng = np.random.default_rng(7)
    sds = []
    for noise in (0.004, 0.04):
        fixed = clean + rng.normal(0, noise, clean.shape).astype(np.float32)
        unc: dict = {}
        refine_full_resolution(moving, fixed, true, windows, 96, 3.0, "similarity", uncertainty=unc)
        sds.append(unc["corner_sd"])
    assert sds[1] > 3 * sds[0], sds
    coarse = np.vstack([true + np.array([[0, 0, 0.2], [0, 0, 0]]), [0, 0, 1]])
    fine = np.vstack([true, [0, 0, 1]])
    shift = [weigh_refinement(coarse, 0.01, fine, sd, 0.25)[0, 2] - true[0, 2] for sd in sds]
    assert 0 <= shift[0] < shift[1] < 0.2, shift  # towards the coarse estimate as the refinement gets less sure
    assert np.array_equal(weigh_refinement(coarse, None, fine, sds[0], 0.25), fine)  # no deviation: refined
    assert COARSE_FLOOR > 0
