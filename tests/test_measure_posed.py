"""Measurements on the mesh as the user sees it (real bpy): the pose and modifiers applied, named
and per-part rows, volume only when watertight, re-measuring replaces rows."""

import csv
import json

import bpy
import numpy as np
import pytest
import trimesh

from scant_core.synthetic.specimen import make_arthropod


@pytest.fixture(scope="module")
def specimen():
    sp = make_arthropod(seed=3)
    return sp, sp.solid(exclude=("pin",))


def rigged(specimen, tmp_path):
    """The synthetic body in a mm scene, rigged with the ground-truth joints (rig.py), as the add-on does."""
    from blender_addon.postprocess import rig
    from blender_addon.postprocess.scene import use_millimetres
    from scant_core.meshio import write_labelled_ply

    sp, body = specimen
    project = tmp_path / "p"
    write_labelled_ply(project / "ground_truth" / "specimen.ply", sp.vertices, sp.faces, sp.labels, sp.label_names)
    (project / "ground_truth" / "specimen.json").write_text(json.dumps({"labels": sp.label_names, **sp.info}))
    use_millimetres(bpy.context.scene)
    me = bpy.data.meshes.new("specimen")
    me.from_pydata(body.vertices.tolist(), [], body.faces.tolist())
    obj = bpy.data.objects.new("specimen", me)
    bpy.context.scene.collection.objects.link(obj)
    arm, _ = rig.rig_specimen(obj, project=project, use_ground_truth=True)
    bpy.context.view_layer.objects.active = obj
    return obj, arm, project


def posed_by_hand(obj, arm) -> np.ndarray:
    """Each vertex moved by its bone's pose matrix, computed here from the bones, not by Blender's modifier."""
    idx = {g.index: g.name for g in obj.vertex_groups}
    out = np.empty((len(obj.data.vertices), 3))
    A = np.array(arm.matrix_world)
    for v in obj.data.vertices:
        pb = arm.pose.bones[idx[v.groups[0].group]]
        M = A @ np.array(pb.matrix) @ np.linalg.inv(np.array(pb.bone.matrix_local))
        out[v.index] = M[:3, :3] @ np.array(v.co) + M[:3, 3]
    return out


def rows_by_key(rows):
    return {(r["quantity"], r.get("part", "")): r for r in rows}


def test_posing_a_leg_then_measuring_gives_the_posed_span(addon, specimen, tmp_path):
    from blender_addon.postprocess import measure
    from scant_core.postprocess.measure import span

    obj, arm, _ = rigged(specimen, tmp_path)
    rest, _ = measure.measurement_rows(obj)
    pb = arm.pose.bones["leg_front_left_tibia"]  # bend the knee: the span from base to tip changes
    pb.rotation_mode = "XYZ"
    pb.rotation_euler = (np.radians(50), 0, 0)
    bpy.context.view_layer.update()
    posed, _ = measure.measurement_rows(obj)
    key = ("span", "leg_front_left")
    before, after = float(rows_by_key(rest)[key]["value"]), float(rows_by_key(posed)[key]["value"])
    groups = measure.group_vertices(obj)
    by_hand = posed_by_hand(obj, arm)
    want = span(by_hand[groups["leg_front_left_femur"]], by_hand[groups["leg_front_left_tarsus"]])
    assert after == pytest.approx(want, abs=1e-3)
    assert abs(after - before) > 0.3  # the pose changed what is measured (the rest pose did not count)
    # A leg that was not posed measures the same.
    other = ("span", "leg_front_right")
    assert float(rows_by_key(posed)[other]["value"]) == pytest.approx(float(rows_by_key(rest)[other]["value"]), abs=1e-4)
    # Per-part rows: every segment group has its length and area; the parts' areas add up to
    # (a little less than) the whole, the faces across a joint belonging to no one part.
    parts = {r["part"] for r in posed if r["quantity"] == "surface_area" and r.get("part")}
    assert {"head", "thorax", "abdomen", "leg_hind_right_tarsus", "antenna_left_flagellum"} <= parts
    total = float(rows_by_key(posed)[("surface_area", "")]["value"])
    assert 0.9 * total < sum(float(r["value"]) for r in posed if r["quantity"] == "surface_area" and r.get("part")) <= total


def test_straighten_changes_the_body_length_by_the_bend_it_removed(addon, specimen, tmp_path):
    from blender_addon.postprocess import measure, rig
    from scant_core.postprocess.measure import diameter

    obj, arm, _ = rigged(specimen, tmp_path)
    groups = measure.group_vertices(obj)
    body = np.concatenate([groups[g] for g in ("head", "thorax", "abdomen")])
    pb = arm.pose.bones["abdomen"]
    pb.rotation_mode = "XYZ"
    pb.rotation_euler = (np.radians(35), 0, 0)  # curl the abdomen
    bpy.context.view_layer.update()
    bent = float(rows_by_key(measure.measurement_rows(obj)[0])[("body_length", "")]["value"])
    bent_by_hand = diameter(posed_by_hand(obj, arm)[body])
    rig.straighten(arm, "abdomen")
    straight = float(rows_by_key(measure.measurement_rows(obj)[0])[("body_length", "")]["value"])
    straight_by_hand = diameter(posed_by_hand(obj, arm)[body])
    assert straight - bent == pytest.approx(straight_by_hand - bent_by_hand, abs=1e-3)
    assert straight - bent > 0.3  # the curl shortened it; straightening gave the length back


def test_remeasuring_replaces_rows_and_an_open_mesh_gets_no_volume(addon, specimen, tmp_path):
    from blender_addon.postprocess import measure

    sp, body = specimen
    s = bpy.context.scene
    from blender_addon.postprocess.scene import use_millimetres

    use_millimetres(s)
    me = bpy.data.meshes.new("body")
    me.from_pydata(body.vertices.tolist(), [], body.faces.tolist())
    obj = bpy.data.objects.new("body", me)
    s.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    s.scant.project_dir, s.scant.project_name = str(tmp_path), "weevil_0042"
    assert bpy.ops.scant.fill_holes() == {"FINISHED"}  # a clean-up step, recorded for the rows
    assert bpy.ops.scant.measure() == {"FINISHED"}
    first = list(csv.DictReader(open(tmp_path / "measurements.csv")))
    assert bpy.ops.scant.measure() == {"FINISHED"}
    second = list(csv.DictReader(open(tmp_path / "measurements.csv")))
    keys = [(r["specimen"], r["quantity"], r["part"]) for r in second]
    assert len(second) == len(first) and len(set(keys)) == len(keys)  # replaced, not appended
    vol = next(r for r in second if r["quantity"] == "volume" and not r["part"])
    assert float(vol["value"]) == pytest.approx(body.volume, rel=1e-4)
    assert all(r["date"] and r["software"].startswith("scant ") and r["steps"] == "fill_holes" for r in second)
    # Another specimen's rows stay.
    s.scant.project_name = "weevil_0043"
    assert bpy.ops.scant.measure() == {"FINISHED"}
    third = list(csv.DictReader(open(tmp_path / "measurements.csv")))
    assert len(third) == 2 * len(first)
    # Open the mesh: no volume number, a message instead.
    import bmesh

    bm = bmesh.new()
    bm.from_mesh(obj.data)
    bm.faces.ensure_lookup_table()
    bmesh.ops.delete(bm, geom=[bm.faces[0]], context="FACES_ONLY")
    bm.to_mesh(obj.data)
    bm.free()
    assert measure.area_and_volume(obj)[1] is None
    assert bpy.ops.scant.measure() == {"FINISHED"}
    assert "not watertight" in s.scant.status and s.scant.volume_mm3 < 0
    rows = list(csv.DictReader(open(tmp_path / "measurements.csv")))
    vol = next(r for r in rows if r["specimen"] == "weevil_0043" and r["quantity"] == "volume" and not r["part"])
    assert vol["value"] == "" and "not watertight" in vol["detail"]
    assert trimesh.Trimesh(body.vertices, body.faces).is_watertight  # the input was closed: the hole made the difference


def test_gauge_groups_sort_by_number():
    from scant_core.postprocess.measure import natural_sorted

    assert natural_sorted(["gauge_10", "gauge_2", "gauge_0", "gauge_1"]) == ["gauge_0", "gauge_1", "gauge_2", "gauge_10"]
