"""An independent renderer (Blender Cycles) sees the specimen where our ground-truth camera says.

The cameras file is what every later stage (poses, reconstruction) trusts, so
its convention is checked against Blender's camera model, not against our
own projection code.
"""

import cv2
import numpy as np
import pytest

from blender_addon.helpers.reference_render import render_with_cycles
from scant_core.config import ScanConfig
from scant_core.synthetic import SyntheticCamera



@pytest.mark.parametrize("view", [(0.0, 0.0), (30.0, 120.0), (-30.0, 250.0)])
def test_cycles_silhouette_matches_ground_truth_mask(tmp_path, view):
    cfg = ScanConfig()
    cfg.camera.width_px, cfg.camera.height_px = 320, 240
    sc = SyntheticCamera(cfg)
    x, y = view
    z = cfg.slices()[3]
    cam = sc.camera(x, y, z)
    (png,), _ = render_with_cycles(cfg, sc.specimen, [cam], tmp_path, samples=16, transparent=True)
    alpha = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)[:, :, 3] / 255.0
    ours_alpha = sc.trace(cam).alpha
    theirs, ours = alpha > 0.5, ours_alpha > 0.5  # more than half covered
    iou = (theirs & ours).sum() / (theirs | ours).sum()
    assert iou > 0.97, f"IoU with Cycles {iou:.3f}"
    # Same place, not just same area: coverage-weighted centroids agree well inside
    # half a pixel (a half-pixel convention slip would show as 0.5).
    grid = np.indices(alpha.shape).reshape(2, -1)
    c_ours = grid @ ours_alpha.ravel() / ours_alpha.sum()
    c_theirs = grid @ alpha.ravel() / alpha.sum()
    assert np.abs(c_ours - c_theirs).max() < 0.35
