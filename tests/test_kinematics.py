"""Kinematics without Blender: joint-angle and keypoint files, forward and inverse kinematics, retargeting, gaits."""

import numpy as np
import pytest

from scant_core import kinematics as kin
from scant_core.postprocess.rig import skeleton_from_joints
from scant_core.synthetic.specimen import make_arthropod


@pytest.fixture(scope="module")
def joints():
    return make_arthropod(seed=3).info["joints"]


@pytest.fixture(scope="module")
def skeleton(joints):
    return kin.Skeleton.from_bones(skeleton_from_joints(joints))


def known_motion(skeleton, times, seed=0, amplitude_deg=(5, 25)):
    """Sinusoids on every free axis (within the default limits) and a root that walks forward and sways."""
    rng = np.random.default_rng(seed)
    lim = kin.default_limits(skeleton)
    free = lim[..., 1] > lim[..., 0]
    amp = np.radians(rng.uniform(*amplitude_deg, free.shape)) * free
    amp[skeleton.root] = np.radians([5, 5, 10])
    phase = rng.uniform(0, 2 * np.pi, free.shape)
    t = np.asarray(times)[:, None, None]
    angles = amp * np.sin(2 * np.pi * t + phase)
    loc = np.c_[2 * times, 0.5 * np.sin(3 * times), 0.2 * np.cos(2 * times)]
    return angles, loc


def test_forward_kinematics_rest_pose_and_rigid_segments(skeleton):
    n = len(skeleton.names)
    _, H, T = skeleton.pose(np.zeros((n, 3)))
    assert np.abs(H - skeleton.heads).max() < 1e-9 and np.abs(T - skeleton.tails).max() < 1e-9
    # Rest frames: orthonormal, Y along the bone.
    R = skeleton.rest
    assert np.abs(R.transpose(0, 2, 1) @ R - np.eye(3)).max() < 1e-9
    d = (skeleton.tails - skeleton.heads) / skeleton.lengths[:, None]
    assert np.abs(R[:, :, 1] - d).max() < 1e-9
    # Bending the left middle knee moves the tibia and tarsus only, and keeps every length.
    a = np.zeros((n, 3))
    knee = skeleton.index["leg_middle_left_tibia"]
    a[knee, 0] = np.radians(30)
    _, H2, T2 = skeleton.pose(a)
    moved = (np.linalg.norm(T2 - T, axis=1) > 1e-6)
    assert set(np.array(skeleton.names)[moved]) == {"leg_middle_left_tibia", "leg_middle_left_tarsus"}
    assert np.allclose(np.linalg.norm(T2 - H2, axis=1), skeleton.lengths)
    # The knee turned by 30° about its head: the angle between old and new tibia direction.
    u, v = T[knee] - H[knee], T2[knee] - H2[knee]
    assert np.degrees(np.arccos(u @ v / (u @ u))) == pytest.approx(30, abs=1e-6)
    assert np.allclose(kin.skeleton.matrix_to_euler_xyz(kin.euler_xyz(a)), a)


def test_joint_angle_csv_round_trip_and_resampling(skeleton, tmp_path):
    rate, fps = 120.0, 24.0
    t = np.arange(0, 1.0 + 1e-9, 1 / rate)
    angles, loc = known_motion(skeleton, t)
    path = kin.write_joint_angles(tmp_path / "angles.csv", t, kin.Motion(skeleton.names, angles, loc, rate))
    times, read, location = kin.read_joint_angles(path, skeleton.names)
    motion = kin.resample_angles(times, read, location, skeleton.names, fps)
    assert motion.frames == 25 and motion.fps == fps
    want, want_loc = known_motion(skeleton, np.arange(25) / fps)
    assert np.degrees(np.abs(motion.angles - want)).max() < 0.1
    assert np.abs(motion.location - want_loc).max() < 0.01


def test_joint_angle_csv_names_are_mapped_and_bad_input_is_one_line(skeleton, tmp_path):
    csv = tmp_path / "a.csv"
    csv.write_text("time,L2_tibia.x,head.z\n0,10,5\n0.5,20,\n1.0,30,15\n")
    with pytest.raises(kin.KinematicsError, match=r"a\.csv: column 'L2_tibia\.x': the rig has no bone 'L2_tibia'"):
        kin.read_joint_angles(csv, skeleton.names)
    mapping = tmp_path / "map.csv"
    mapping.write_text("from,to\nL2_tibia,leg_middle_left_tibia\n")
    t, a, _ = kin.read_joint_angles(csv, skeleton.names, kin.read_mapping(mapping))
    assert np.degrees(a["leg_middle_left_tibia"][:, 0]).tolist() == pytest.approx([10, 20, 30])
    assert np.degrees(a["head"][1, 2]) == pytest.approx(10)  # the empty cell filled from its neighbours
    (tmp_path / "b.csv").write_text("time,head.x\n0,1\n0.1,abc\n")
    with pytest.raises(kin.KinematicsError) as e:
        kin.read_joint_angles(tmp_path / "b.csv", skeleton.names)
    msg = str(e.value)
    assert "b.csv" in msg and "'head.x'" in msg and "line 3" in msg and "\n" not in msg
    (tmp_path / "c.csv").write_text("time,head.w\n0,1\n")
    with pytest.raises(kin.KinematicsError, match="axis 'w'"):
        kin.read_joint_angles(tmp_path / "c.csv", skeleton.names)


def test_keypoint_files_dlc_and_anipose(skeleton, tmp_path):
    t = np.arange(6) / 24
    angles, loc = known_motion(skeleton, t)
    tracks = kin.joint_tracks(skeleton, kin.Motion(skeleton.names, angles, loc, 24))
    tracks.points[2, 3] = np.nan
    tracks.score[2, 3] = 0.0
    tracks.score[4, 1] = 0.3
    back = kin.read_keypoints(kin.write_keypoints_dlc(tmp_path / "k.csv", tracks))
    assert back.parts == tracks.parts
    assert np.allclose(back.points, tracks.points, atol=1e-5, equal_nan=True)
    assert back.score[4, 1] == pytest.approx(0.3) and back.score[2, 3] == 0
    # anipose: <part>_x/_y/_z/_score columns and a frame number.
    parts = tracks.parts[:2]
    rows = ["fnum," + ",".join(f"{p}_{c}" for p in parts for c in ("x", "y", "z", "error", "score"))]
    for i in range(6):
        rows.append(f"{10 + i}," + ",".join(",".join(f"{v:.6f}" for v in tracks.points[i, j]) + ",0.1,0.9"
                                          for j in range(2)))
    (tmp_path / "pose-3d.csv").write_text("\n".join(rows) + "\n")
    a = kin.read_keypoints(tmp_path / "pose-3d.csv")
    assert a.parts == parts and a.frames.tolist() == list(range(10, 16))
    assert np.allclose(a.points, tracks.points[:, :2], atol=1e-5) and np.allclose(a.score, 0.9)
    # Resampled from 24 to 12 Hz: every other frame.
    half = kin.resample_tracks(back, 24.0, 12.0)
    assert len(half.points) == 3 and np.allclose(half.points[1], back.points[2], atol=1e-9, equal_nan=True)
    (tmp_path / "bad.csv").write_text("frame,a,b\n1,2,3\n")
    with pytest.raises(kin.KinematicsError, match="bad.csv: neither a DeepLabCut"):
        kin.read_keypoints(tmp_path / "bad.csv")


def noisy_tracks(skeleton, n=36, fps=24.0, seed=1):
    """Keypoints of the rig moved through known angles, with 0.05 mm noise and 3 % of the points lost."""
    t = np.arange(n) / fps
    angles, loc = known_motion(skeleton, t, seed=seed)
    tracks = kin.joint_tracks(skeleton, kin.Motion(skeleton.names, angles, loc, fps))
    rng = np.random.default_rng(seed + 1)
    pts = tracks.points + rng.normal(0.0, 0.05, tracks.points.shape)  # 0.05 mm tracking noise per coordinate
    drop = rng.random(pts.shape[:2]) < 0.03  # a few points lost
    pts[drop] = np.nan
    return kin.Tracks(tracks.parts, pts, np.where(drop, 0.0, 1.0), tracks.frames), angles, loc, drop


def test_inverse_kinematics_fits_noisy_keypoints_within_2_degrees(skeleton):
    fps, n = 24.0, 36
    tracks, angles, loc, drop = noisy_tracks(skeleton, n, fps)
    # A wild point the tracker itself doubted: low confidence, so it is dropped, not fitted.
    tracks.points[10, 5] += 3.0
    tracks.score[10, 5] = 0.2
    fit = kin.fit_keypoints(skeleton, tracks, fps)
    lim = kin.default_limits(skeleton)
    free = lim[..., 1] > lim[..., 0]
    # Every free axis is pinned down by the points (each bone's tail is tracked, no bone may twist
    # about its own axis): none is left out of the check below.
    assert fit.unobservable() == []
    err = np.abs(np.degrees(fit.motion.angles - angles))[:, free]  # (frames, free axes)
    # The worst single frame of every joint axis, dropped points included, within 2°, except at the
    # recording's first and last frame. There the smoother has one side to lean on: any estimate of an
    # end frame keeps most of that frame's own noise (0.05 mm at both ends of a 4.4 mm tarsus is about
    # 1° per axis), so over ~50 axes the worst end frame lands near 2-4° (a statistical floor, not a
    # fit error; with a point lost in the end frame its angle is extrapolated). benchmarks/animation.py
    # measures both over eight noise draws.
    assert err[1:-1].max() < 2.0, err[1:-1].max()
    assert err.max() < 3.5, err.max()
    assert np.sqrt((err ** 2).mean(axis=0)).max() < 1.2  # RMS over the recording, every axis
    assert np.abs(fit.motion.location - loc).max() < 0.3
    # The report: a misfit per keypoint and frame, empty where a point was missing or dropped.
    assert fit.error.shape == (n, len(tracks.parts))
    assert not fit.used[drop].any() and not fit.used[10, 5] and np.isnan(fit.error[drop]).all()
    assert np.nanmedian(fit.error[fit.used]) < 0.1
    assert fit.error[10, 5] > 2.5  # the doubted point lies far from the fitted joint
    assert max(fit.summary().values()) < 0.2
    # The sequence pass is what meets the bound: frame by frame alone, a joint whose point is lost
    # is carried by its prediction and the ends are raw.
    alone = kin.fit_keypoints(skeleton, tracks, fps, smooth_mm=0)
    assert np.abs(np.degrees(alone.motion.angles - angles))[:, free][1:-1].max() > 2.0


def test_a_roll_about_a_bones_own_axis_is_reported_unobservable(skeleton):
    """Free the twist of one leg's tarsus: its only point (the tail) lies on its axis, so the fit cannot
    see the roll, and says so instead of reporting a number as measured."""
    tracks, _, _, _ = noisy_tracks(skeleton, n=4)
    lim = kin.default_limits(skeleton)
    tarsus = skeleton.index["leg_middle_left_tarsus"]
    lim[tarsus, 1] = [-30.0, 30.0]
    fit = kin.fit_keypoints(skeleton, tracks, 24.0, limits=lim)
    assert fit.unobservable() == ["leg_middle_left_tarsus.y"]


def sleap_analysis_file(path, tracks, dims=3, extra_track=False):
    """A file in SLEAP's analysis layout, written with h5py the way SLEAP writes it: arrays built as
    (frames, nodes, xy, tracks) and stored transposed (MATLAB order)."""
    import h5py

    frames, nodes = tracks.points.shape[:2]
    k = 2 if extra_track else 1
    loc = np.full((frames, nodes, dims, k), np.nan)
    scores = np.full((frames, nodes, k), np.nan)
    occ = np.zeros((k, frames), np.uint8)
    j = k - 1  # with two tracks, the animal is the second, and the first is seen in two frames only
    loc[:, :, :, j] = tracks.points[..., :dims]
    scores[:, :, j] = np.where(tracks.score > 0, tracks.score, np.nan)
    occ[j] = 1
    if extra_track:
        loc[:2, :, :, 0] = 0.0
        occ[0, :2] = 1
    with h5py.File(path, "w") as f:
        f["tracks"] = loc.T
        f["point_scores"] = scores.T
        f["track_occupancy"] = occ.T
        f["instance_scores"] = np.ones((frames, k)).T
        f["node_names"] = np.array([p.encode() for p in tracks.parts])
        f["track_names"] = np.array([f"track_{i}".encode() for i in range(k)])
        f["edge_inds"] = np.zeros((2, 0))
    return path


def test_sleap_hdf5_3d_is_fitted_back_and_2d_or_broken_files_are_refused(skeleton, tmp_path, capsys):
    import h5py

    fps = 24.0
    tracks, angles, loc, drop = noisy_tracks(skeleton, n=12, fps=fps, seed=3)
    tracks.score[~drop] = 0.9
    tracks.score[4, 2] = 0.2  # doubted by the network: dropped
    path = sleap_analysis_file(tmp_path / "session.analysis.h5", tracks, extra_track=True)
    back = kin.read_keypoints(path)
    # The untransposed file, read back independently with h5py: (frames, tracks, nodes, xyz).
    with h5py.File(path) as f:
        assert f["tracks"].shape == (2, 3, len(tracks.parts), 12)
    assert back.parts == tracks.parts  # node names decoded
    assert np.allclose(back.points, tracks.points, equal_nan=True)  # the animal seen in most frames
    assert np.allclose(back.score[~drop], np.where(tracks.score > 0, tracks.score, 1.0)[~drop])
    assert (back.score[drop] == 0).all()
    assert np.isnan(kin.read_keypoints(path, track="track_0").points[2:]).all()
    motion, fit = kin.build_motion({"keypoints": str(path), "rate": fps, "fps": fps}, skeleton)
    lim = kin.default_limits(skeleton)
    free = lim[..., 1] > lim[..., 0]
    err = np.abs(np.degrees(motion.angles - angles))[:, free]
    assert err[1:-1].max() < 2.0 and err.max() < 3.5, err.max()  # the same bound as the CSV fit
    assert not fit.used[4, 2]
    # sleap-anipose's points3d.h5: (frames, tracks, nodes, 3) untransposed, nodes by index: mapped.
    with h5py.File(tmp_path / "points3d.h5", "w") as f:
        f["tracks"] = tracks.points[:, None]
    mapping = tmp_path / "nodes.csv"
    mapping.write_text("".join(f"{k},{p}\n" for k, p in enumerate(tracks.parts)))
    m3, _ = kin.build_motion({"keypoints": str(tmp_path / "points3d.h5"), "map": str(mapping), "rate": fps,
                              "fps": fps}, skeleton)
    assert np.abs(np.degrees(m3.angles - angles))[:, free][1:-1].max() < 2.0
    # 2D SLEAP tracks (one camera's pixels) cannot pose a 3D rig: one line saying to triangulate.
    flat = sleap_analysis_file(tmp_path / "cam1.analysis.h5", tracks, dims=2)
    with pytest.raises(kin.KinematicsError) as e:
        kin.read_keypoints(flat)
    msg = str(e.value)
    assert "cam1.analysis.h5" in msg and "2D" in msg and "triangulate" in msg and "\n" not in msg
    # The same line from `scant animate`, before Blender starts.
    from scant_core.cli import main as scant

    (tmp_path / "p").mkdir()
    assert scant(["animate", str(tmp_path / "p"), "--keypoints", str(flat), "--rate", "24",
                  "--out", str(tmp_path / "v.mp4")]) == 2
    assert "triangulate" in capsys.readouterr().err
    # A truncated download and a file that is not HDF5 at all: one line naming the file.
    data = path.read_bytes()
    (tmp_path / "cut.h5").write_bytes(data[: len(data) // 2])
    (tmp_path / "text.h5").write_text("frame,x,y\n")
    for bad in ("cut.h5", "text.h5"):
        with pytest.raises(kin.KinematicsError) as e:
            kin.read_keypoints(tmp_path / bad)
        assert str(e.value).startswith(str(tmp_path / bad)) and "\n" not in str(e.value)


def test_retarget_scales_by_segment_lengths(skeleton, tmp_path):
    other = kin.Skeleton.from_bones(skeleton_from_joints(make_arthropod(seed=5, length_mm=14.0).info["joints"]))
    t = np.arange(10) / 24
    angles, loc = known_motion(skeleton, t)
    motion = kin.Motion(skeleton.names, angles, loc, 24)
    tracks = kin.joint_tracks(skeleton, motion)
    # The recorded animal's segments, measured from its tracks alone.
    assert np.allclose(kin.lengths_from_tracks(other, tracks), skeleton.lengths, atol=1e-9)
    moved = kin.retarget_motion(motion, skeleton, other)
    assert np.array_equal(moved.angles, motion.angles)
    ratio = kin.retarget.size(other) / kin.retarget.size(skeleton)
    assert 0.6 < ratio < 0.8
    _, Ha, _ = skeleton.pose(motion.angles, motion.location)
    _, Hb, _ = other.pose(moved.angles, moved.location)
    r = skeleton.root
    assert np.allclose(Hb[:, r] - other.heads[r], (Ha[:, r] - skeleton.heads[r]) * ratio, atol=1e-9)
    # Keypoints of the larger animal played on the smaller rig: fitted on a skeleton of the tracked
    # proportions, every segment of the small rig points where the tracked animal's did.
    path = kin.write_keypoints_dlc(tmp_path / "k.csv", tracks)
    Ra, Ha, Ta = skeleton.pose(motion.angles, motion.location)
    want = (Ta - Ha) / skeleton.lengths[:, None]
    for retarget, worst in ((True, 3.0), (False, None)):
        played, fit = kin.build_motion({"keypoints": str(path), "rate": 24, "fps": 24, "retarget": retarget}, other)
        _, Hb, Tb = other.pose(played.on(other).angles, played.location)
        got = (Tb - Hb) / other.lengths[:, None]
        off = np.degrees(np.arccos(np.clip((got * want[:, [skeleton.index[n] for n in other.names]]).sum(-1), -1, 1)))
        if retarget:
            assert off.max() < worst and np.median(off) < 1.0 and np.nanmax(fit.error) < 0.5
        else:  # fitted on the small rig's own proportions the pose is distorted
            assert np.median(off) > 5.0


@pytest.mark.parametrize("kind,down", [("tripod", 3), ("wave", 5)])
def test_gait_keeps_feet_on_the_ground_and_moves_by_stride_times_cycles(skeleton, kind, down):
    g = kin.walk(skeleton, kind, fps=24.0, cycles=2.0, frequency=1.0)
    _, H, T = skeleton.pose(g.motion.angles, g.motion.location)
    feet = np.stack([T[:, lg.bones[-1]] for lg in g.legs], axis=1)
    height = feet[..., 2] - g.ground_z
    on_ground = np.abs(height) < 0.02 * g.leg_length
    assert (on_ground.sum(axis=1) >= down).all()
    assert on_ground[g.stance].all()  # every planted foot is on the ground
    assert height.max() > 0.05 * g.leg_length  # the swinging feet lift
    # A planted foot does not slide.
    for k in range(len(g.legs)):
        runs = np.split(np.arange(len(feet)), np.flatnonzero(np.diff(g.stance[:, k].astype(int))) + 1)
        for run in runs:
            if g.stance[run[0], k] and len(run) > 1:
                assert np.ptp(feet[run, k, :2], axis=0).max() < 0.02 * g.leg_length
    if kind == "tripod":  # the two tripods alternate: front-left with middle-right and hind-left
        names = [skeleton.names[lg.bones[0]] for lg in g.legs]
        fl, mr, ml = (names.index(f"leg_{p}_femur") for p in ("front_left", "middle_right", "middle_left"))
        assert (g.stance[:, fl] == g.stance[:, mr]).all() and (g.stance[1:-1, fl] != g.stance[1:-1, ml]).mean() > 0.9
    r = skeleton.root
    fwd = skeleton.tails[r] - skeleton.heads[r]
    fwd[2] = 0
    fwd /= np.linalg.norm(fwd)
    assert g.cycles == pytest.approx(2.0)
    assert (H[-1, r] - H[0, r]) @ fwd == pytest.approx(g.stride * g.cycles, rel=1e-9)
    with pytest.raises(ValueError, match="duty factor"):
        kin.walk(skeleton, kind, duty=1.2)


def test_cli_refuses_bad_input_with_one_line(joints, tmp_path, capsys):
    """Checked before Blender starts: the recording's syntax, the size, the keypoints' rate."""
    from scant_core.cli import main as scant

    project = tmp_path / "p"
    project.mkdir()
    video = str(tmp_path / "v.mp4")
    (tmp_path / "a.csv").write_text("time,thorax.x,head.z\n0,1,2\n0.1,1,two\n")
    assert scant(["animate", str(project), "--angles", str(tmp_path / "a.csv"), "--out", video]) == 2
    err = capsys.readouterr().err
    assert "a.csv" in err and "'head.z'" in err and "'two' is not a number" in err and len(err.splitlines()) == 1
    assert scant(["animate", str(project), "--gait", "tripod", "--size", "big", "--out", video]) == 2
    assert "--size" in capsys.readouterr().err
    kin.write_keypoints_dlc(tmp_path / "k.csv", kin.Tracks(["head.tail"], np.zeros((2, 1, 3)), np.ones((2, 1)),
                                                           np.arange(2.0)))
    assert scant(["animate", str(project), "--keypoints", str(tmp_path / "k.csv"), "--out", video]) == 2
    assert "--rate" in capsys.readouterr().err
    assert scant(["animate", str(tmp_path / "none"), "--gait", "wave", "--out", video]) == 2
    assert "no such project" in capsys.readouterr().err
    assert scant(["animate", str(project), "--gait", "wave", "--out", str(tmp_path / "v.avi")]) == 2
    assert ".mp4" in capsys.readouterr().err


def write_rig_json(path, skeleton):
    """A bones JSON as `scant rig` writes model/rig.json."""
    import json

    bones = [{"name": n, "head": h.tolist(), "tail": t.tolist(),
              "parent": skeleton.names[p] if p >= 0 else None}
             for n, h, t, p in zip(skeleton.names, skeleton.heads, skeleton.tails, skeleton.parents)]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"bones": bones}))
    return path


def test_joint_angles_recorded_on_another_specimen_are_retargeted(skeleton, tmp_path, capsys):
    """`--source-rig`: a joint-angle CSV recorded on a smaller animal plays on this rig with the same
    local angles, its walk scaled by the ratio of leg lengths; a rig of another layout is refused."""
    from scant_core.cli import main as scant

    small = kin.Skeleton.from_bones(skeleton_from_joints(make_arthropod(seed=5, length_mm=14.0).info["joints"]))
    rig = write_rig_json(tmp_path / "small" / "model" / "rig.json", small)
    t = np.arange(0, 0.5 + 1e-9, 1 / 24)
    angles, loc = known_motion(small, t)
    csv = kin.write_joint_angles(tmp_path / "small.csv", t, kin.Motion(small.names, angles, loc, 24.0))
    for source in (rig, tmp_path / "small"):  # the rig file, or the project folder holding it
        motion, _ = kin.build_motion({"angles": str(csv), "source_rig": str(source), "fps": 24.0}, skeleton)
        assert np.degrees(np.abs(motion.on(small).angles - angles)).max() < 0.01
        ratio = kin.retarget.size(skeleton) / kin.retarget.size(small)
        _, Hs, _ = small.pose(angles, loc)
        _, Hb, _ = skeleton.pose(motion.on(skeleton).angles, motion.location)
        r = skeleton.root
        assert np.allclose(Hb[:, r] - skeleton.heads[r], (Hs[:, r] - small.heads[r]) * ratio, atol=0.01)
    # Refused before Blender starts: a rig that is not one, a missing one, a gait with a source rig.
    project = tmp_path / "p"
    project.mkdir()
    (tmp_path / "bad.json").write_text('{"bones": [{"name": "a"}]}')
    video = str(tmp_path / "v.mp4")
    assert scant(["animate", str(project), "--angles", str(csv), "--source-rig", str(tmp_path / "bad.json"),
                  "--out", video]) == 2
    err = capsys.readouterr().err
    assert "bad.json: not a rig file" in err and len(err.strip().splitlines()) == 1
    assert scant(["animate", str(project), "--angles", str(csv), "--source-rig", str(tmp_path / "none"),
                  "--out", video]) == 2
    assert "none: no such rig file" in capsys.readouterr().err
    assert scant(["animate", str(project), "--gait", "tripod", "--source-rig", str(rig), "--out", video]) == 2
    assert "not a gait" in capsys.readouterr().err
    # Another layout (a bone this rig lacks) is named.
    other = kin.Skeleton(["thorax", "tail_fin"], [-1, 0], [[0, 0, 0], [0, 1, 0]], [[0, 1, 0], [0, 2, 0]])
    with pytest.raises(kin.KinematicsError, match="'tail_fin' is not on this rig"):
        kin.build_motion({"angles": str(csv), "source_rig": str(write_rig_json(tmp_path / "o.json", other))},
                         skeleton)
