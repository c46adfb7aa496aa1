"""Landmarks from templates: placement on the surface by the rig, the files other tools read, and in
real bpy, empties carried by the bones so that posing moves them and the distances follow."""

import json
import math

import numpy as np
import pytest
import trimesh

from scant_core.landmarks import (LandmarkError, distances, list_templates, load_template, place_landmarks,
                                  read_mrk_json, read_tps, write_landmark_files)
from scant_core.postprocess.rig import skeleton_from_joints
from scant_core.synthetic.specimen import make_arthropod


@pytest.fixture(scope="module")
def specimen():
    sp = make_arthropod(seed=5)
    body = sp.solid(exclude=("pin",))
    bones = {b.name: (np.asarray(b.head), np.asarray(b.tail)) for b in skeleton_from_joints(sp.info["joints"])}
    return sp, body, bones


def test_every_shipped_template_places_every_landmark_on_the_surface(specimen):
    _, body, bones = specimen
    assert set(list_templates()) >= {"insect", "ant", "beetle"}
    for name in list_templates():
        tpl = load_template(name)
        lms = place_landmarks(tpl, bones, body)
        assert [lm.name for lm in lms] == [r.name for r in tpl.landmarks]
        _, dist, _ = trimesh.proximity.closest_point(body, np.array([lm.position for lm in lms]))
        assert dist.max() < 1e-6, (name, dist.max())  # on the surface itself
        assert not [lm.name for lm in lms if lm.note], name  # every rule found its surface


def test_apices_and_tips_are_the_extremes_they_name(specimen):
    sp, body, bones = specimen
    lms = {lm.name: lm.position for lm in place_landmarks(load_template("insect"), bones, body)}
    joints = sp.info["joints"]
    for leg in ("leg_front_left", "leg_hind_right"):
        assert np.linalg.norm(lms[f"{leg}_tip"] - joints[leg]["tip"]) < 0.15  # the tarsus tip
    # The head's apex is the head's front-most surface point along its axis; the abdomen's likewise.
    head, neck = np.asarray(bones["head"][1]), np.asarray(bones["head"][0])
    axis = (head - neck) / np.linalg.norm(head - neck)
    v = body.vertices
    near_axis = np.linalg.norm(np.cross(v - neck, axis), axis=1) < 0.3
    assert (lms["head_apex"] - neck) @ axis == pytest.approx(((v[near_axis] - neck) @ axis).max(), abs=0.05)
    # The dorsal point is the top of the body straight above the thorax's middle (a ray from above).
    top = body.ray.intersects_location([[*lms["thorax_dorsal"][:2], 50.0]], [[0.0, 0.0, -1.0]])[0][:, 2].max()
    assert lms["thorax_dorsal"][2] == pytest.approx(top, abs=1e-6)
    assert np.allclose(lms["thorax_dorsal"][:2], np.mean(bones["thorax"], axis=0)[:2])
    d = dict(distances(load_template("insect"), list(place_landmarks(load_template("insect"), bones, body))))
    assert d["body_length"] == pytest.approx(np.ptp(body.vertices[:, 0][np.abs(body.vertices[:, 1]) < 0.5]), rel=0.03)


def test_landmark_files_read_back_in_the_formats_other_tools_use(specimen, tmp_path):
    _, body, bones = specimen
    tpl = load_template("ant")
    lms = place_landmarks(tpl, bones, body)
    files = write_landmark_files(lms, tmp_path, "CASENT0001", tpl)
    mrk = read_mrk_json(files["mrk"])
    doc = json.loads(files["mrk"].read_text())
    assert doc["markups"][0]["type"] == "Fiducial" and doc["markups"][0]["coordinateSystem"] == "LPS"
    assert list(mrk) == [lm.name for lm in lms]
    assert all(np.allclose(mrk[lm.name], lm.position) for lm in lms)
    tps = read_tps(files["tps"])
    assert tps.shape == (len(lms), 3) and np.allclose(tps, [lm.position for lm in lms], atol=1e-4)
    assert "ID=CASENT0001" in files["tps"].read_text()
    rows = files["csv"].read_text().splitlines()
    assert rows[0] == "specimen,landmark,x_mm,y_mm,z_mm,bone,note" and len(rows) == len(lms) + 1
    dist = files["distances"].read_text().splitlines()
    assert dist[0] == "specimen,template,distance,from,to,mm" and any(r.split(",")[2] == "weber_length" for r in dist)


def test_bad_templates_and_missing_bones_are_one_line_errors(specimen, tmp_path):
    _, body, bones = specimen
    with pytest.raises(LandmarkError, match="not one of scant's"):
        load_template("spider")
    bad = tmp_path / "t.json"
    bad.write_text(json.dumps({"landmarks": [{"name": "a", "bone": "head", "snap": "sideways"}]}))
    with pytest.raises(LandmarkError, match=r"t.json: landmark 'a': snap 'sideways'"):
        load_template(bad)
    bad.write_text("{")
    with pytest.raises(LandmarkError, match=r"t.json: not JSON"):
        load_template(bad)
    partial = {k: v for k, v in bones.items() if not k.startswith("antenna")}
    with pytest.raises(LandmarkError, match=r"needs bone\(s\) antenna_left_flagellum"):
        place_landmarks(load_template("insect"), partial, body)


# ------------------------------------------------------------------ in Blender


@pytest.fixture
def rigged(specimen):
    import bpy

    import blender_addon
    from blender_addon.postprocess import rig

    sp, body, _ = specimen
    bpy.ops.wm.read_factory_settings(use_empty=True)
    blender_addon.register()
    me = bpy.data.meshes.new("specimen")
    me.from_pydata(body.vertices.tolist(), [], body.faces.tolist())
    obj = bpy.data.objects.new("specimen", me)
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    obj.select_set(True)
    arm, _ = rig.rig_specimen(obj, joints=sp.info["joints"])
    bpy.context.view_layer.objects.active = obj
    yield obj, arm
    blender_addon.unregister()


def test_landmarks_follow_the_posed_bone_and_export_where_they_are(rigged, specimen, tmp_path):
    import bpy
    from mathutils import Quaternion

    from blender_addon.postprocess import landmarks

    obj, arm = rigged
    _, body, bones = specimen
    assert bpy.ops.scant.place_landmarks(template="INSECT") == {"FINISHED"}
    placed = landmarks.landmark_objects(obj)
    core = {lm.name: lm.position for lm in place_landmarks(load_template("insect"), bones, body)}
    assert len(placed) == 35
    assert all(np.allclose(np.array(o.matrix_world.translation), core[o["scant_landmark"]], atol=1e-4) for o in placed)
    # Placing again replaces them.
    assert bpy.ops.scant.place_landmarks(template="INSECT") == {"FINISHED"}
    assert len(landmarks.landmark_objects(obj)) == 35
    # Swing the front left femur 30 deg about the vertical through its base: the whole leg's landmarks
    # turn with it, the segment lengths stay, the distance between the front tips changes.
    pb = arm.pose.bones["leg_front_left_femur"]
    base = np.asarray(bones["leg_front_left_femur"][0])
    world_axis = np.array([0.0, 0.0, 1.0])
    local_axis = np.array(pb.bone.matrix_local.to_3x3().inverted()) @ world_axis
    pb.rotation_mode = "QUATERNION"
    pb.rotation_quaternion = Quaternion(local_axis.tolist(), math.radians(30))
    bpy.context.view_layer.update()
    posed, _ = landmarks.current_landmarks(obj)
    at = {lm.name: lm.position for lm in posed}
    c, s = math.cos(math.radians(30)), math.sin(math.radians(30))
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    want = base + Rz @ (core["leg_front_left_tip"] - base)
    assert np.linalg.norm(at["leg_front_left_tip"] - want) < 1e-3
    assert np.allclose(at["leg_front_right_tip"], core["leg_front_right_tip"], atol=1e-4)  # the other leg stays
    files = landmarks.export_landmarks(obj, tmp_path, "spec-1")
    rows = {r.split(",")[2]: float(r.split(",")[5]) for r in files["distances"].read_text().splitlines()[1:]}
    rest = dict(distances(load_template("insect"), place_landmarks(load_template("insect"), bones, body)))
    assert rows["leg_front_left_tibia_length"] == pytest.approx(rest["leg_front_left_tibia_length"], abs=1e-3)
    assert np.allclose(read_mrk_json(files["mrk"])["leg_front_left_tip"], want, atol=1e-3)


def test_scale_bar_has_its_length(rigged):
    import bpy

    assert bpy.ops.scant.add_scale_bar(length_mm=5.0) == {"FINISHED"}
    assert bpy.ops.scant.add_scale_bar(length_mm=2.0) == {"FINISHED"}  # replaces the first
    bars = [o for o in bpy.data.objects if o.get("scant_scale_bar") and o.type == "MESH"]
    assert len(bars) == 1
    xs = [v.co.x for v in bars[0].data.vertices]
    assert max(xs) - min(xs) == pytest.approx(2.0)
    label = next(o for o in bpy.data.objects if o.get("scant_scale_bar") and o.type == "FONT")
    assert label.data.body == "2 mm"
