"""Photo-consistency carving (reconstruct/photo_carve.py): surface voxels the views disagree on are peeled."""

import numpy as np
import trimesh

import test_reconstruct
from scant_core.reconstruct.carve import CarveView
from scant_core.reconstruct.hull import HullOptions, field_to_mesh, hull_field
from scant_core.reconstruct.photo_carve import PhotoCarveOptions, photo_carve

cup_views = test_reconstruct.cup_views  # the fixture: a textured block with a pocket no silhouette shows


def test_photo_carving_opens_a_pocket_no_silhouette_shows_and_keeps_the_block(cup_views):
    cup, cams, greys, masks = cup_views
    hf = hull_field(cams, masks, HullOptions(resolution=64))
    out = photo_carve(hf, [CarveView(c, g, m) for c, g, m in zip(cams, greys, masks)], PhotoCarveOptions(rounds=4))
    inside = hf.values < 0
    gone = inside & (out.field.values >= 0)
    centres = hf.centres(np.argwhere(inside))
    was_carved = gone[inside]
    # The pocket (radius 3, floor 1.5 mm below the top at z = 4): its mouth is opened (measured 9 %
    # of it in 4 rounds: the consensus and the refill of narrow channels keep the peeling slow) ...
    r = np.hypot(centres[:, 0], centres[:, 1])
    in_pocket = (r < 2.5) & (centres[:, 2] > 1.5 + 2 * hf.voxel_mm) & (centres[:, 2] < 4.0)
    assert in_pocket.sum() > 200 and was_carved[in_pocket].mean() > 0.05, was_carved[in_pocket].mean()
    # ... nothing of the block is cut (measured: none of 6 581 freed cells is matter in truth) ...
    real = cup.contains(centres[was_carved])
    assert was_carved.sum() > 1000 and real.mean() < 0.01, (was_carved.sum(), real.mean())
    # ... and the hull's excess volume over the truth shrinks (measured 249 -> 192 mm³).
    v_hull = trimesh.Trimesh(*field_to_mesh(hf)).volume
    v_carved = trimesh.Trimesh(*field_to_mesh(out.field)).volume
    assert v_carved - cup.volume < 0.85 * (v_hull - cup.volume)
    assert out.carved == int(gone.sum())


def test_photo_carving_is_off_by_default_and_leaves_the_field_alone(cup_views):
    cup, cams, greys, masks = cup_views
    hf = hull_field(cams, masks, HullOptions(resolution=32))
    out = photo_carve(hf, [CarveView(c, g, m) for c, g, m in zip(cams, greys, masks)])
    assert out.carved == 0 and np.array_equal(out.field.values, hf.values)


def test_a_skin_over_a_carved_hollow_is_peeled_only_when_the_hull_is_known(cup_views):
    """Free-space carving can hollow a concavity and leave a skin of a few voxels over it (the
    mouth refilled as a narrow channel). Thinner than ``min_depth_voxels``, the skin is never
    peeled by the thickness rule alone; given the hull, the carved hollow behind it counts as depth."""
    cup, cams, greys, masks = cup_views
    hf = hull_field(cams, masks, HullOptions(resolution=64))
    inside = hf.values < 0
    centres = hf.centres(np.argwhere(inside))
    r = np.hypot(centres[:, 0], centres[:, 1])
    vox = hf.voxel_mm
    top = centres[:, 2].max()  # the hull's top layer, the block's top at z = 4
    # The pocket (radius 3, floor at z = 1.5) hollowed out under a 3-voxel skin.
    hollow = (r < 2.7) & (centres[:, 2] > 1.5 + vox) & (centres[:, 2] < top - 2.5 * vox)
    skin = (r < 2.4) & (centres[:, 2] >= top - 2.5 * vox)
    assert hollow.sum() > 500 and skin.sum() > 100
    values = hf.values.copy()
    g = np.argwhere(inside)[hollow]
    values[g[:, 0], g[:, 1], g[:, 2]] = vox
    carved = type(hf)(values, hf.origin, vox, hf.bounds, dict(hf.timings), dict(hf.cells))
    views = [CarveView(c, gr, m) for c, gr, m in zip(cams, greys, masks)]
    with_hull = photo_carve(carved, views, PhotoCarveOptions(rounds=2), hull_inside=inside)
    without = photo_carve(carved, views, PhotoCarveOptions(rounds=2))
    gone_with = (with_hull.field.values >= 0)[inside]
    gone_without = (without.field.values >= 0)[inside]
    assert gone_without[skin].mean() < 0.05, gone_without[skin].mean()
    assert gone_with[skin].mean() > 0.3, gone_with[skin].mean()
    # Nothing of the block is cut either way: the freed cells other than the hollow are not matter.
    freed = gone_with & ~hollow
    assert freed.sum() > 50 and cup.contains(centres[freed]).mean() < 0.02, (freed.sum(),
                                                                             cup.contains(centres[freed]).mean())


def test_scan_yaml_turns_photo_carving_off():
    from scant_core.config import ScanConfig
    from scant_core.reconstruct.model import ReconstructOptions

    cfg = ScanConfig()
    assert ReconstructOptions.from_config(cfg).photo_carve.rounds == 4 == ReconstructOptions().photo_carve.rounds
    cfg.reconstruction.photo_carve_rounds = 0  # off
    assert ReconstructOptions.from_config(cfg).photo_carve.rounds == 0
