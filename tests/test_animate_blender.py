"""Animation in real bpy: motions keyed on a rig, rendered to MP4 and GIF, exported to glTF and read back."""

import json
import subprocess
import sys
from pathlib import Path

import bpy
import numpy as np
import pytest
from PIL import Image

from scant_core import kinematics as kin
from scant_core.postprocess.rig import skeleton_from_joints
from scant_core.synthetic.specimen import make_arthropod

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def specimen():
    sp = make_arthropod(seed=3)
    return sp, sp.solid(exclude=("pin",))


@pytest.fixture
def rigged(specimen):
    """A fresh scene with the specimen's body bound to its true skeleton: (mesh, armature, skeleton)."""
    from blender_addon.postprocess import rig
    from blender_addon.postprocess.scene import use_millimetres

    sp, body = specimen
    bpy.ops.wm.read_factory_settings(use_empty=True)
    use_millimetres(bpy.context.scene)
    me = bpy.data.meshes.new("specimen")
    me.from_pydata(np.asarray(body.vertices).tolist(), [], np.asarray(body.faces).tolist())
    obj = bpy.data.objects.new("specimen", me)
    bpy.context.scene.collection.objects.link(obj)
    arm, _ = rig.rig_specimen(obj, joints=sp.info["joints"])
    return obj, arm, kin.Skeleton.from_bones(skeleton_from_joints(sp.info["joints"]))


def motion_of(skeleton, times, seed=0):
    rng = np.random.default_rng(seed)
    lim = kin.default_limits(skeleton)
    amp = np.radians(rng.uniform(5, 30, lim.shape[:2])) * (lim[..., 1] > lim[..., 0])
    amp[skeleton.root] = np.radians([4, 6, 12])
    phase = rng.uniform(0, 2 * np.pi, amp.shape)
    t = np.asarray(times)[:, None, None]
    return amp * np.sin(2 * np.pi * 1.5 * t + phase), np.c_[3 * times, np.sin(times), 0 * times]


def test_numpy_kinematics_pose_the_blender_rig_identically(rigged):
    from blender_addon.postprocess import animate

    _, arm, sk = rigged
    from_blender = animate.skeleton_from_armature(arm)
    assert sorted(from_blender.names) == sorted(sk.names)
    order = [from_blender.index[n] for n in sk.names]
    assert np.abs(from_blender.rest[order] - sk.rest).max() < 1e-5  # Blender's bone frames, roll 0
    angles, loc = motion_of(sk, np.array([0.3]))
    for name, pb in arm.pose.bones.items():
        pb.rotation_mode = "XYZ"
        pb.rotation_euler = angles[0, sk.index[name]].tolist()
    arm.pose.bones["thorax"].location = loc[0].tolist()
    bpy.context.view_layer.update()
    _, H, T = sk.pose(angles[0], loc[0])
    for name, pb in arm.pose.bones.items():
        assert np.abs(np.array(pb.head) - H[sk.index[name]]).max() < 1e-4, name
        assert np.abs(np.array(pb.tail) - T[sk.index[name]]).max() < 1e-4, name


def test_joint_angles_from_csv_come_back_on_the_pose_bones(rigged, tmp_path):
    from blender_addon.postprocess import animate

    _, arm, sk = rigged
    rate, fps = 100.0, 24.0  # recorded at 100 Hz, played at 24 fps
    t = np.arange(0, 0.5 + 1e-9, 1 / rate)
    angles, loc = motion_of(sk, t)
    csv = kin.write_joint_angles(tmp_path / "angles.csv", t, kin.Motion(sk.names, angles, loc, rate))
    times, read, location = kin.read_joint_angles(csv, sk.names)
    motion = kin.resample_angles(times, read, location, sk.names, fps)
    assert animate.keyframe_motion(arm, motion) == motion.frames == 13
    scene = bpy.context.scene
    assert scene.render.fps / scene.render.fps_base == pytest.approx(fps)
    want, want_loc = motion_of(sk, np.arange(motion.frames) / fps)
    worst = 0.0
    for f in range(motion.frames):
        scene.frame_set(scene.frame_start + f)
        got = animate.pose_angles(arm)
        for name, a in got.items():
            worst = max(worst, np.degrees(np.abs(a - want[f, sk.index[name]])).max())
        assert np.abs(np.array(arm.pose.bones["thorax"].location) - want_loc[f]).max() < 0.01
    assert worst < 0.1
    curves = animate.action_fcurves(arm)
    assert len(curves) == 3 * len(sk.names) + 3 and {len(c.keyframe_points) for c in curves} == {13}


def test_gait_renders_to_mp4_and_gif_and_exports_gltf_with_its_keyframes(rigged, tmp_path):
    from blender_addon.postprocess import animate

    mesh, arm, sk = rigged
    g = kin.walk(sk, "tripod", fps=24.0, frames=5)
    animate.keyframe_motion(arm, g.motion)
    # The rig walks in Blender as the gait planned: the planted feet on the ground plane.
    scene = bpy.context.scene
    for f in range(5):
        scene.frame_set(scene.frame_start + f)
        feet = np.array([arm.pose.bones[sk.names[lg.bones[-1]]].tail for lg in g.legs])
        assert (np.abs(feet[:, 2] - g.ground_z) < 0.02 * g.leg_length).sum() >= 3
    path = animate.body_path(sk, g.motion)
    extent = float(np.ptp(sk.tails, axis=0).max())
    scene.render.resolution_x, scene.render.resolution_y = 64, 48
    cam = animate.setup_camera(path, extent, "orbit")
    animate.studio_look(g.ground_z, extent)
    mp4, gif = tmp_path / "walk.mp4", tmp_path / "walk.gif"
    written = animate.render_animation(mp4, gif, 64, 48, "cycles", samples=1, threads=2)
    assert written == [mp4, gif]
    assert animate.video_frame_count(mp4) == 5
    with Image.open(gif) as im:
        assert im.n_frames == 5 and im.size == (64, 48)
        im.seek(2)
        assert np.asarray(im.convert("L")).std() > 1  # a picture, not a blank frame
    # The orbit turned the camera between the first and the last frame.
    scene.frame_set(1)
    a = np.array(cam.matrix_world.translation) - path[0]
    scene.frame_set(5)
    b = np.array(cam.matrix_world.translation) - path[4]
    assert np.degrees(np.arccos(a @ b / np.linalg.norm(a) / np.linalg.norm(b))) > 10
    glb = animate.export_gltf(tmp_path / "walk.glb", [arm, mesh])
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=str(glb))
    arms = [o for o in bpy.data.objects if o.type == "ARMATURE"]
    assert len(arms) == 1
    curves = [c for c in animate.action_fcurves(arms[0]) if c.data_path.startswith("pose.bones")]
    bones = {c.data_path.split('"')[1] for c in curves}
    assert bones == set(sk.names)
    assert {len(c.keyframe_points) for c in curves} == {5}


@pytest.fixture(scope="module")
def tiny_project(specimen, tmp_path_factory):
    """A synthetic project with just a model (the true body, no pin) and its ground truth: enough to rig."""
    import trimesh

    from scant_core.meshio import write_labelled_ply
    from scant_core.project import ProjectPaths

    sp, body = specimen
    root = tmp_path_factory.mktemp("animate") / "project"
    paths = ProjectPaths(root)
    write_labelled_ply(paths.gt_mesh, sp.vertices, sp.faces, sp.labels, sp.label_names)
    paths.gt_specimen.write_text(json.dumps({"labels": sp.label_names, **sp.info}))
    obj = paths.model_file("obj")
    obj.parent.mkdir(parents=True, exist_ok=True)
    trimesh.Trimesh(body.vertices, body.faces, process=False).export(obj)
    return root


def scant_animate(*argv):
    return subprocess.run([str(Path(sys.executable).with_name("scant")), "animate", *map(str, argv)],
                          capture_output=True, text=True, cwd=ROOT, timeout=300)


def test_scant_animate_from_keypoints_writes_video_report_and_gltf(tiny_project, tmp_path):
    """The command end to end: keypoints recorded at 48 Hz fitted by IK, played at 24 fps, rendered in a
    subprocess; names the recording does not share with the rig are refused in one line."""
    spec = json.loads((tiny_project / "ground_truth" / "specimen.json").read_text())
    sk = kin.Skeleton.from_bones(skeleton_from_joints(spec["joints"]))
    t = np.arange(8) / 48.0
    angles, loc = motion_of(sk, t, seed=4)
    tracks = kin.joint_tracks(sk, kin.Motion(sk.names, angles, loc, 48.0))
    csv = kin.write_keypoints_dlc(tmp_path / "tracks.csv", tracks)
    out = tmp_path / "v.mp4"
    run = scant_animate(tiny_project, "--keypoints", csv, "--rate", 48, "--rig", "ground-truth", "--size", "64x48",
                        "--samples", 1, "--threads", 2, "--keep-pin", "--out", out, "--gltf", tmp_path / "v.glb",
                        "--frame-range", "2-4", "--json")
    assert run.returncode == 0, run.stderr
    result = json.loads(run.stdout.strip().splitlines()[-1])
    assert result["frames"] == 4 and out.exists() and (tmp_path / "v.glb").exists()
    from blender_addon.postprocess import animate

    assert result["frame_range"] == [2, 4] and animate.video_frame_count(out) == 3  # frames 2-4 of the 4
    report = (tmp_path / "v.fit.csv").read_text().splitlines()
    assert report[0].split(",")[1:] == tracks.parts and len(report) == 1 + 4
    # Noise-free: a close fit; what is left is the temporal smoothing's pull on a 1.5 Hz swing of up to 30°.
    assert max(float(v) for row in report[1:] for v in row.split(",")[1:]) < 0.1
    # Without `scant rig`'s model/rig.json, the default rig is missing: said before any work.
    run = scant_animate(tiny_project, "--gait", "tripod", "--out", out)
    assert run.returncode == 2 and "scant rig" in run.stderr and "rig.json" in run.stderr
    (tmp_path / "a.csv").write_text("time,thorax.x,wing.x\n0,1,2\n0.1,2,3\n")
    run = scant_animate(tiny_project, "--angles", tmp_path / "a.csv", "--rig", "ground-truth", "--keep-pin",
                        "--out", out)
    assert run.returncode == 2 and "a.csv" in run.stderr and "'wing.x'" in run.stderr, run.stderr


def test_animate_operators_poll_key_render_in_the_background_and_export(rigged, tmp_path):
    """The panel's operators: each polls for what it needs; Animate keys the selected rig (undoable);
    Render renders a copy of the file in another process (the scene gets no camera or lights, nothing
    to undo) with the scene's size and range as its defaults; Export writes a glTF."""
    import blender_addon
    from blender_addon.operators.animate import SCANT_OT_animate_motion, SCANT_OT_export_animation_gltf, \
        SCANT_OT_render_animation
    from blender_addon.postprocess import animate

    mesh, arm, sk = rigged
    blender_addon.register()
    try:
        assert hasattr(bpy.types, "SCANT_OT_animate_motion") and hasattr(bpy.types, "VIEW3D_PT_scant_animate")
        assert "UNDO" in SCANT_OT_animate_motion.bl_options
        assert "UNDO" not in SCANT_OT_render_animation.bl_options | SCANT_OT_export_animation_gltf.bl_options
        bpy.context.view_layer.objects.active = None
        assert not bpy.ops.scant.animate_motion.poll() and not bpy.ops.scant.render_animation.poll()
        with pytest.raises(RuntimeError, match="rig it first"):  # greyed out with the reason
            bpy.ops.scant.animate_motion(source="TRIPOD")
        bpy.context.view_layer.objects.active = mesh  # the specimen selected: its armature is animated
        assert bpy.ops.scant.animate_motion.poll() and not bpy.ops.scant.render_animation.poll()  # not keyed yet
        with pytest.raises(RuntimeError, match="animate the rig first"):
            bpy.ops.scant.export_animation_gltf(filepath=str(tmp_path / "none.glb"))
        bpy.context.scene.render.fps = 12
        assert bpy.ops.scant.animate_motion(source="WAVE", cycles=0.5) == {"FINISHED"}
        curves = animate.action_fcurves(arm)
        assert curves and {len(c.keyframe_points) for c in curves} == {7}
        assert "7 frames keyed at 12 fps" in bpy.context.scene.scant.status
        assert bpy.ops.scant.render_animation.poll() and bpy.ops.scant.export_animation_gltf.poll()
        (tmp_path / "bad.csv").write_text("time,head.x\n0,zero\n")
        with pytest.raises(RuntimeError, match=r"bad\.csv: column 'head\.x', line 2"):
            bpy.ops.scant.animate_motion(source="ANGLES", filepath=str(tmp_path / "bad.csv"))
        # Render: frames 2-4 of the scene at its size, in the background (wait: a test blocks on it).
        scene = bpy.context.scene
        scene.render.resolution_x, scene.render.resolution_y = 48, 32
        objects_before = {o.name for o in bpy.data.objects}
        mp4 = tmp_path / "walk.mp4"
        scene.scant.render_samples = 1
        assert bpy.ops.scant.render_animation(filepath=str(mp4), gif=True, frame_start=2, frame_end=4,
                                              wait=True) == {"FINISHED"}, scene.scant.status
        assert animate.video_frame_count(mp4) == 3
        with Image.open(mp4.with_suffix(".gif")) as im:
            assert im.n_frames == 3 and im.size == (48, 32)
            # The GIF lasts what the video does, to the hundredth of a second GIF delays are counted in.
            delays = []
            for k in range(im.n_frames):
                im.seek(k)
                delays.append(im.info["duration"])
            fps = scene.render.fps / scene.render.fps_base
            assert abs(sum(delays) - 3 * 1000 / fps) <= 5, (delays, fps)
        assert {o.name for o in bpy.data.objects} == objects_before  # camera and lights only in the copy
        assert (scene.frame_start, scene.frame_end) == (1, 7)
        glb = tmp_path / "walk.glb"
        assert bpy.ops.scant.export_animation_gltf(filepath=str(glb)) == {"FINISHED"} and glb.exists()
    finally:
        blender_addon.unregister()
