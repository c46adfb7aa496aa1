"""Kinematics timings: IK on noisy keypoints (analytic Jacobian against scipy's finite differences, the
anchor), a procedural gait, and the Blender side (keyframes, renders) of ``scant animate``.

    .venv/bin/python benchmarks/animation.py            # core only (no bpy)
    .venv/bin/python benchmarks/animation.py --blender  # also keyframing and a small Cycles render

Prints one table row per measurement: the time, and the accuracy where there is a truth.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=48)
    ap.add_argument("--blender", action="store_true")
    args = ap.parse_args()
    if args.blender:
        import bpy  # before anything that might load pymeshlab (platform-notes)
    from scant_core import kinematics as kin
    from scant_core.kinematics import ik
    from scant_core.postprocess.rig import skeleton_from_joints
    from scant_core.synthetic.specimen import make_arthropod

    joints = make_arthropod(seed=3).info["joints"]
    sk = kin.Skeleton.from_bones(skeleton_from_joints(joints))
    fps, n = 24.0, args.frames
    t = np.arange(n) / fps
    rng = np.random.default_rng(1)
    lim = kin.default_limits(sk)
    free = lim[..., 1] > lim[..., 0]
    amp = np.radians(rng.uniform(5, 25, free.shape)) * free
    amp[sk.root] = np.radians([5, 5, 10])
    angles = amp * np.sin(2 * np.pi * t[:, None, None] + rng.uniform(0, 6, free.shape))
    loc = np.c_[2 * t, 0.5 * np.sin(3 * t), 0 * t]
    tracks = kin.joint_tracks(sk, kin.Motion(sk.names, angles, loc, fps))
    pts = tracks.points + rng.normal(0, 0.05, tracks.points.shape)
    tracks = kin.Tracks(tracks.parts, pts, np.ones(pts.shape[:2]), tracks.frames)
    print("| step | frames | s total | ms / frame | accuracy |\n|---|---|---|---|---|")
    original = ik.PoseSolver.solve
    for name, jac in (("IK, analytic Jacobian", "analytic"), ("IK, scipy 2-point Jacobian (anchor)", "2-point")):
        ik.PoseSolver.solve = lambda self, *a, _j=jac, **k: original(self, *a, **{**k, "jac": _j})
        t0 = time.perf_counter()
        fit = kin.fit_keypoints(sk, tracks, fps)
        dt = time.perf_counter() - t0
        err = np.degrees(fit.motion.angles - angles)
        rms = np.sqrt((err ** 2).mean(axis=0))[free]
        print(f"| {name} | {n} | {dt:.2f} | {1e3 * dt / n:.1f} | per-axis RMS max {rms.max():.2f}°, "
              f"mean {rms.mean():.2f}°, max {np.abs(err[1:-1][:, free]).max():.2f}° without the end frames, "
              f"{np.abs(err[:, free]).max():.2f}° with (0.05 mm noise) |")
    ik.PoseSolver.solve = original
    # The worst single frame-axis over noise draws, with 3 % of the points lost: frame by frame alone
    # against the sequence pass (the default), the recording's end frames apart.
    for name, kw in (("IK frame by frame only", {"smooth_mm": 0}), ("IK with the sequence pass", {})):
        worst, ends, rmss, spent = [], [], [], 0.0
        for seed in range(1, 9):
            r = np.random.default_rng(seed + 1)
            a_true = amp * np.sin(2 * np.pi * t[:, None, None] + r.uniform(0, 6, free.shape))
            tr = kin.joint_tracks(sk, kin.Motion(sk.names, a_true, loc, fps))
            p = tr.points + r.normal(0, 0.05, tr.points.shape)
            lost = r.random(p.shape[:2]) < 0.03
            p[lost] = np.nan
            t0 = time.perf_counter()
            f = kin.fit_keypoints(sk, kin.Tracks(tr.parts, p, np.where(lost, 0.0, 1.0), tr.frames), fps, **kw)
            spent += time.perf_counter() - t0
            e = np.abs(np.degrees(f.motion.angles - a_true))[:, free]
            worst.append(e[1:-1].max())
            ends.append(e.max())
            rmss.append(np.sqrt((e ** 2).mean(axis=0)).max())
        print(f"| {name}, 8 noise draws, 3 % lost | {8 * n} | {spent:.2f} | {1e3 * spent / (8 * n):.1f} | worst "
              f"frame-axis {max(worst):.2f}° (mean of draws {np.mean(worst):.2f}°) without the end frames, "
              f"{max(ends):.2f}° with; per-axis RMS max {max(rmss):.2f}° |")
    for kind in ("tripod", "wave"):
        t0 = time.perf_counter()
        g = kin.walk(sk, kind, fps=fps, cycles=2.0)
        dt = time.perf_counter() - t0
        _, H, T = sk.pose(g.motion.angles, g.motion.location)
        feet = np.stack([T[:, lg.bones[-1]] for lg in g.legs], 1)
        h = np.abs(feet[..., 2] - g.ground_z)[g.stance].max()
        print(f"| gait {kind} | {g.motion.frames} | {dt:.2f} | {1e3 * dt / g.motion.frames:.1f} | planted feet within "
              f"{h * 1e3:.1e} µm of the ground |")
    if args.blender:
        import tempfile

        from blender_addon.postprocess import animate, rig

        bpy.ops.wm.read_factory_settings(use_empty=True)
        body = make_arthropod(seed=3).solid(exclude=("pin",))
        me = bpy.data.meshes.new("specimen")
        me.from_pydata(np.asarray(body.vertices).tolist(), [], np.asarray(body.faces).tolist())
        obj = bpy.data.objects.new("specimen", me)
        bpy.context.scene.collection.objects.link(obj)
        arm, _ = rig.rig_specimen(obj, joints=joints)
        t0 = time.perf_counter()
        animate.keyframe_motion(arm, g.motion)
        dt = time.perf_counter() - t0
        print(f"| keyframes ({len(sk.names)} bones) | {g.motion.frames} | {dt:.2f} | {1e3 * dt / g.motion.frames:.1f} | |")
        extent = float(np.ptp(sk.tails, axis=0).max())
        bpy.context.scene.render.resolution_x, bpy.context.scene.render.resolution_y = 320, 240
        animate.setup_camera(animate.body_path(sk, g.motion), extent, "follow")
        animate.studio_look(g.ground_z, extent)
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            animate.render_animation(Path(tmp) / "w.mp4", Path(tmp) / "w.gif", 320, 240, "cycles", 16, 2)
            dt = time.perf_counter() - t0
        print(f"| Cycles 320×240, 16 samples, 2 threads, MP4 + GIF | {g.motion.frames} | {dt:.2f} | "
              f"{1e3 * dt / g.motion.frames:.0f} | |")


if __name__ == "__main__":
    main()
