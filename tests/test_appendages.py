"""Thin parts whole (issue 18, item 5): legs and antennae one piece with the body, their length and reach
(`scant_core.evaluate.appendage_scores`), and pin fragments removed by the core clean-up."""

import numpy as np
import pytest
import trimesh

from scant_core.evaluate import appendage_scores
from scant_core.reconstruct.cleanup import CleanupOptions, clean_mesh

TAU = 0.1


def _cyl(a, b, r=0.3):
    return trimesh.creation.cylinder(radius=r, segment=[a, b], sections=24)


@pytest.fixture(scope="module")
def scene():
    """A body ellipsoid (10 x 4 x 4 mm) with three legs and an antenna, 6.5 mm from base (inside the body)
    to tip; the model: the same, but leg_b cut in two (gap y 3.5..4.5), leg_c 2 mm short, and a floating
    pin head above the body on the pin axis."""
    body = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    body.apply_scale([5.0, 2.0, 2.0])
    legs = {"leg_a": ([-3.0, 0.5, 0.0], [-3.0, 7.0, 0.0]), "leg_b": ([0.0, 0.5, 0.0], [0.0, 7.0, 0.0]),
            "leg_c": ([3.0, 0.5, 0.0], [3.0, 7.0, 0.0]), "antenna_d": ([3.0, -0.5, 0.0], [3.0, -7.0, 0.0])}
    names = ["thorax"] + list(legs) + ["pin"]
    parts = [body] + [_cyl(a, b) for a, b in legs.values()] + [_cyl([0, 0, 1.5], [0, 0, 6.0], 0.25)]
    off = np.cumsum([0] + [len(p.vertices) for p in parts])
    tv = np.vstack([p.vertices for p in parts])
    tf = np.vstack([p.faces + o for p, o in zip(parts, off)])
    tl = np.concatenate([np.full(len(p.faces), i) for i, p in enumerate(parts)])
    joints = {k: {"base": a, "tip": b} for k, (a, b) in legs.items()}
    model = body
    for p in [_cyl(*legs["leg_a"]), _cyl([0, 0.5, 0], [0, 3.5, 0]), _cyl([0, 4.5, 0], [0, 7.0, 0]),
              _cyl([3.0, 0.5, 0.0], [3.0, 5.0, 0.0]), _cyl(*legs["antenna_d"])]:
        model = model.union(p)
    pin_head = trimesh.creation.icosphere(2, radius=0.5).apply_translation([0, 0, 4.0])
    model = trimesh.util.concatenate([model, pin_head])
    return model, (tv, tf, tl, names), joints


@pytest.mark.parametrize("with_joints", [True, False])  # joint chains, or each part's principal axis
def test_a_cut_leg_is_not_connected_and_a_short_one_is_measured_short(scene, with_joints):
    model, (tv, tf, tl, names), joints = scene
    r = appendage_scores(model, tv, tf, tl, names, TAU, joints if with_joints else None)
    assert set(r) == {"leg_a", "leg_b", "leg_c", "antenna_d"}
    for whole in ("leg_a", "antenna_d"):
        assert r[whole]["connected"] and abs(r[whole]["length_error"]) < 0.02 and r[whole]["reach"] > 0.98
    assert not r["leg_b"]["connected"]
    assert r["leg_b"]["reach"] == pytest.approx(3.0 / 6.5, abs=0.06)  # up to the cut
    assert abs(r["leg_b"]["length_error"]) < 0.02  # both pieces are there: the length is right
    assert r["leg_c"]["connected"]
    assert r["leg_c"]["length_error"] == pytest.approx(-2.0 / 6.5, abs=0.02)
    assert r["leg_c"]["reach"] == pytest.approx(4.5 / 6.5, abs=0.06)


def test_a_missing_leg_is_not_connected(scene):
    model, (tv, tf, tl, names), joints = scene
    bare = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    bare.apply_scale([5.0, 2.0, 2.0])
    r = appendage_scores(bare, tv, tf, tl, names, TAU, joints)
    assert not any(a["connected"] for a in r.values()) and all(a["length_error"] < -0.6 for a in r.values())


def test_cleanup_removes_the_floating_pin_fragment_and_keeps_the_legs(scene):
    model, _, _ = scene
    c = clean_mesh(model.vertices, model.faces, CleanupOptions(taubin_steps=0, target_faces=0))
    step = next(s for s in c.steps if s["step"] == "remove pin fragments")
    assert step["faces_before"] - step["faces_after"] == 320  # the pin head's icosphere
    m = trimesh.Trimesh(c.vertices, c.faces)
    pieces = m.split(only_watertight=False)
    assert len(pieces) == 2 and c.watertight  # the body with its legs, and leg_b's cut-off end (off the pin axis)
    assert np.allclose(m.bounds, [[-5, -7, -2], [5, 7, 2]], atol=0.01)  # every leg to its tip
    assert m.vertices[:, 2].max() < 2.01  # nothing above the body
    off = clean_mesh(model.vertices, model.faces, CleanupOptions(taubin_steps=0, target_faces=0,
                                                                 pin_fragment_radius_mm=0))
    assert len(trimesh.Trimesh(off.vertices, off.faces).split(only_watertight=False)) == 3


def test_clean_up_mends_a_patch_whose_faces_run_against_their_neighbours():
    # A closed sphere with the fan round one vertex flipped: each edge of the fan's rim is then
    # traversed twice the same way (what a hole filled across a self-touching rim left on the demo).
    from scant_core.reconstruct.cleanup import _misoriented

    s = trimesh.creation.icosphere(subdivisions=4, radius=2.0)
    f = np.array(s.faces)
    fan = np.flatnonzero((f == 0).any(axis=1))
    f[fan] = f[fan][:, ::-1]
    assert _misoriented(f).sum() >= len(fan) and not trimesh.Trimesh(s.vertices, f, process=False).is_winding_consistent
    c = clean_mesh(s.vertices, f, CleanupOptions(taubin_steps=0, target_faces=0, pin_fragment_radius_mm=0))
    out = trimesh.Trimesh(c.vertices, c.faces, process=False)
    assert c.watertight and out.is_winding_consistent and not _misoriented(c.faces).any()
    assert out.volume == pytest.approx(s.volume, rel=0.005)  # the patch replaced, outward facing
    assert any(st["step"].startswith("remove misoriented patches") for st in c.steps)
