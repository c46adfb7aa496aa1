"""Turntables and scanner lighting in real bpy: a rigged specimen turns with its armature, a camera orbits,
the turn is rendered to MP4 and GIF, and the scanner lighting gives the user's world back."""

import json
import math

import bpy
import numpy as np
import pytest

from scant_core.meshio import write_labelled_ply
from scant_core.synthetic.specimen import make_arthropod


@pytest.fixture(scope="module")
def arthropod():
    sp = make_arthropod(seed=3)
    return sp, sp.solid(exclude=("pin",))


@pytest.fixture
def rigged(addon, arthropod, tmp_path):
    """The synthetic specimen rigged on its true joints (the tests' rig path), a knee bent: mesh, armature."""
    from blender_addon.postprocess import rig

    sp, body = arthropod
    project = tmp_path / "p"
    write_labelled_ply(project / "ground_truth" / "specimen.ply", sp.vertices, sp.faces, sp.labels, sp.label_names)
    (project / "ground_truth" / "specimen.json").write_text(json.dumps({"labels": sp.label_names, **sp.info}))
    me = bpy.data.meshes.new("body")
    me.from_pydata(np.asarray(body.vertices).tolist(), [], np.asarray(body.faces).tolist())
    obj = bpy.data.objects.new("body", me)
    bpy.context.scene.collection.objects.link(obj)
    arm, _ = rig.rig_specimen(obj, project=project, use_ground_truth=True)
    pb = arm.pose.bones["leg_hind_left_tibia"]
    pb.rotation_mode = "XYZ"
    pb.rotation_euler = (math.radians(40), 0, 0)
    for o in bpy.context.view_layer.objects:
        o.select_set(False)
    obj.select_set(True)  # the mesh, as a user clicks it: its armature is what must turn
    bpy.context.view_layer.objects.active = obj
    bpy.context.view_layer.update()
    return obj, arm


def about_z(points, centre, angle):
    c, s = math.cos(angle), math.sin(angle)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return (points - centre) @ R.T + centre


def test_turntable_turns_a_rigged_specimen_by_its_armature_linearly(rigged):
    from blender_addon.postprocess import animate, rig, scene

    obj, arm = rigged
    prefs = bpy.context.preferences.edit
    prefs.keyframe_new_interpolation_type = "BEZIER"
    s = bpy.context.scene
    s.frame_set(1)
    rest = rig.posed_vertices(obj)
    assert bpy.ops.scant.render_turntable(frames=8, render=False) == {"FINISHED"}
    pivot = bpy.data.objects[scene.TURNTABLE]
    # The armature turns (the mesh keeps its parent and its pose); the pivot is the selection's centre.
    assert arm.parent == pivot and obj.parent == arm
    centre = (rest.min(0) + rest.max(0)) / 2
    assert np.allclose(np.array(pivot.matrix_world.translation), centre, atol=1e-4)
    assert prefs.keyframe_new_interpolation_type == "BEZIER"  # the user's preference untouched
    keys = [kp.interpolation for fc in animate.action_fcurves(pivot) for kp in fc.keyframe_points]
    assert keys == ["LINEAR", "LINEAR"]
    assert (s.frame_start, s.frame_end) == (1, 8)
    # Each vertex turns about the vertical axis through the centre by 360° x (frame - 1) / 8: 45° at
    # frame 2 (linear, not eased), 90° at frame 3, 315° at frame 8.
    for frame in (2, 3, 8):
        s.frame_set(frame)
        posed = rig.posed_vertices(obj)
        expected = about_z(rest, centre, 2 * math.pi * (frame - 1) / 8)
        assert np.abs(posed - expected).max() < 1e-3  # mm
    assert np.abs(posed - rest).max() > 0.1 * np.ptp(rest, axis=0).max()  # it did move
    # Removing the turntable puts the specimen back as it stood, pose and all.
    s.frame_set(5)
    assert bpy.ops.scant.remove_turntable() == {"FINISHED"}
    assert bpy.data.objects.get(scene.TURNTABLE) is None and arm.parent is None and obj.parent == arm
    assert np.abs(rig.posed_vertices(obj) - rest).max() < 1e-4
    assert not bpy.ops.scant.remove_turntable.poll()
    obj.select_set(False)
    assert not bpy.ops.scant.render_turntable.poll()  # nothing selected: greyed out, not an error


def test_orbit_renders_an_mp4_and_a_gif_of_every_frame(rigged, tmp_path):
    from PIL import Image

    from blender_addon.postprocess import animate, lighting, rig, scene

    obj, arm = rigged
    s = bpy.context.scene
    s.frame_set(1)
    rest = rig.posed_vertices(obj)
    mp4 = tmp_path / "turn.mp4"
    assert bpy.ops.scant.render_turntable(frames=4, orbit=True, look="SCANNER", width=64, height=48, samples=1,
                                          filepath=str(mp4)) == {"FINISHED"}
    assert animate.video_frame_count(mp4) == 4
    with Image.open(mp4.with_suffix(".gif")) as im:
        assert im.n_frames == 4 and im.size == (64, 48)
    pivot = bpy.data.objects[scene.TURNTABLE]
    cam = s.camera
    assert cam.name == scene.TURNTABLE_CAMERA and cam.parent == pivot and arm.parent is None
    centre = np.array(pivot.matrix_world.translation)
    s.frame_set(1)
    c1 = np.array(cam.matrix_world.translation)
    dome1 = np.array(bpy.data.objects["dome upper"].matrix_world.translation)
    s.frame_set(3)
    # Half a turn: the camera is opposite, still aimed at the centre; the dome rode along; the specimen
    # did not move.
    assert np.allclose(np.array(cam.matrix_world.translation), about_z(c1[None], centre, math.pi)[0], atol=1e-3)
    look = -np.array(cam.matrix_world.to_3x3().col[2])
    to_centre = centre - np.array(cam.matrix_world.translation)
    assert look @ to_centre / np.linalg.norm(to_centre) > 0.9999
    dome3 = np.array(bpy.data.objects["dome upper"].matrix_world.translation)
    assert np.allclose(dome3, about_z(dome1[None], centre, math.pi)[0], atol=1e-3)
    assert np.abs(rig.posed_vertices(obj) - rest).max() < 1e-4
    assert all(ob.parent == pivot for ob in bpy.data.collections[lighting.COLLECTION].objects)


def _data_names():
    return {kind: sorted(i.name for i in getattr(bpy.data, kind))
            for kind in ("objects", "meshes", "materials", "worlds", "collections", "cameras")}


@pytest.mark.parametrize("user_world", [True, False])
def test_scanner_lighting_rebuilds_as_one_set_and_removal_restores_the_world(addon, user_world):
    from blender_addon.postprocess import lighting

    s = bpy.context.scene
    s.world = bpy.data.worlds.new("my world") if user_world else None
    cam = bpy.data.objects.new("cam", bpy.data.cameras.new("cam"))
    s.collection.objects.link(cam)
    cam.location = (0.0, -80.0, 10.0)
    cam.rotation_euler = (math.radians(83), 0.0, 0.0)
    before = _data_names()
    once = None
    for _ in range(3):  # built, then rebuilt twice: still one set
        made = lighting.build_scanner_lighting(cam)
        assert len(made) == 6 and s.world.name == lighting.WORLD
        now = _data_names()
        once = once or now
        assert now == once
    assert len(once["meshes"]) == len(before["meshes"]) + 6
    assert len(once["materials"]) == len(before["materials"]) + 3
    assert len(bpy.data.collections[lighting.COLLECTION].objects) == 6
    assert bpy.ops.scant.remove_scanner_lighting() == {"FINISHED"}
    assert _data_names() == before  # no orphan mesh, material, world or collection left
    assert s.world == (bpy.data.worlds["my world"] if user_world else None)
    assert not bpy.ops.scant.remove_scanner_lighting.poll()
