"""Remove Pin and Fill Holes on the pipeline's own reconstructed models (real bpy), scored against the
true specimen without its pin. A reconstructed pin wanders, breaks up and flares into a fillet where
it meets the body, unlike the clean modelled pin of tests/test_blender_postprocess.py."""

import bpy
import numpy as np
import pytest
import trimesh


def _project(request, name):
    p = request.getfixturevalue(name)
    return p[0] if isinstance(p, tuple) else p


@pytest.mark.parametrize("fixture", ["small_model", "quick_demo"])
def test_remove_pin_takes_all_of_a_reconstructed_pin_and_leaves_it_watertight(addon, request, fixture):
    from blender_addon.postprocess import mesh as pm
    from blender_addon.postprocess import scene as sc
    from scant_core.evaluate_pin import pin_removal_scores, truth_body

    project = _project(request, fixture)
    body, pin = truth_body(project)
    obj = sc.import_model(project)
    before = pin_removal_scores(*pm.mesh_arrays(obj), body, pin)
    assert before["pin_vertices_outside"] > 100  # the model has its pin, several mm of it
    bpy.context.view_layer.objects.active = obj
    assert bpy.ops.scant.remove_pin() == {"FINISHED"}
    status = bpy.context.scene.scant.status
    assert "2 place(s)" in status and "watertight: yes" in status  # above and below the body
    v, f = pm.mesh_arrays(obj)
    after = pin_removal_scores(v, f, body, pin)
    assert after["watertight"] and pm.is_watertight(obj)
    # All of the pin outside the body went, cut flush with it: of the pin itself (within 0.5 mm of
    # the true pin) at most 2 % of what stood; beside it at most a few more vertices of a coarse
    # hull's fat, which no pin cut should take (8 views: measured 0 to 11 of ~600, 6 of the 11 1.3 mm
    # out from the pin; none on 24-view models).
    assert after["pin_stub_vertices"] <= 0.02 * before["pin_vertices_outside"]
    assert after["pin_vertices_outside"] <= 0.04 * before["pin_vertices_outside"]
    # Nothing hangs below the body where the pin was (the "wavy grey column").
    lowest_truth = body.vertices[:, 2].min()
    assert v[:, 2].min() > lowest_truth - 0.3
    # The pin's share of the volume went and no more: the volume moves towards the true body's.
    assert after["volume_mm3"] < before["volume_mm3"]
    assert after["volume_mm3"] > body.volume  # the reconstruction is a little fat; never cut into the body
    # Fill Holes afterwards has nothing left to close.
    res = pm.fill_holes_report(obj)
    assert res.filled == 0 and res.watertight and not res.left


def test_fill_holes_closes_pinched_holes_and_says_why_it_left_one(addon):
    from blender_addon.postprocess import mesh as pm

    s = trimesh.creation.icosphere(subdivisions=3, radius=5.0)
    # Two faces that share only a vertex: their holes touch there (a pinch the old walk dropped).
    f0 = 0
    shared = s.faces[f0]
    f1 = next(i for i, face in enumerate(s.faces)
              if len(set(face) & set(shared)) == 1 and i != f0)
    keep = np.ones(len(s.faces), bool)
    keep[[f0, f1]] = False
    me = bpy.data.meshes.new("pinched")
    me.from_pydata(s.vertices.tolist(), [], s.faces[keep].tolist())
    obj = bpy.data.objects.new("pinched", me)
    bpy.context.scene.collection.objects.link(obj)
    assert not pm.is_watertight(obj)
    res = pm.fill_holes_report(obj)
    assert res.filled == 2 and res.watertight and not res.left
    # A hole larger than the limit stays open, and the report says where and why.
    big = s.triangles_center[:, 2] > 4.0
    me2 = bpy.data.meshes.new("capless")
    me2.from_pydata(s.vertices.tolist(), [], s.faces[~big].tolist())
    obj2 = bpy.data.objects.new("capless", me2)
    bpy.context.scene.collection.objects.link(obj2)
    res2 = pm.fill_holes_report(obj2, max_sides=4)
    assert res2.filled == 0 and not res2.watertight
    assert len(res2.left) == 1 and "more sides than the limit 4" in res2.left[0]
    bpy.context.view_layer.objects.active = obj2
    assert bpy.ops.scant.fill_holes() == {"FINISHED"}
    assert "1 hole(s) filled; watertight: yes" in bpy.context.scene.scant.status
