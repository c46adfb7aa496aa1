"""A motion from command-line style options: joint angles, keypoints (fitted by IK) or a gait, for any skeleton.

``scant animate`` checks the files here before starting Blender (:func:`check_sources`); the Blender
side builds the motion for the rig it actually holds (:func:`build_motion`).
"""

from __future__ import annotations

from pathlib import Path

from .gait import walk
from .ik import Fit, fit_keypoints
from .io import KinematicsError, read_joint_angles, read_keypoints, read_mapping, resample_angles, resample_tracks
from .retarget import lengths_from_tracks, retarget_motion
from .skeleton import Motion, Skeleton


def check_sources(opts: dict) -> None:
    """Read the recording and mapping files once (their syntax; the bone names need the rig)."""
    if opts.get("map"):
        read_mapping(Path(opts["map"]))
    if opts.get("angles"):
        read_joint_angles(Path(opts["angles"]))
    elif opts.get("keypoints"):
        read_keypoints(Path(opts["keypoints"]))
        if not opts.get("rate") or opts["rate"] <= 0:
            raise KinematicsError(f"{opts['keypoints']}: give the recording's frame rate (--rate HZ)")
    elif opts.get("gait") not in ("tripod", "wave"):
        raise KinematicsError("give a motion: joint angles, keypoints, or a gait (tripod or wave)")
    if opts.get("fps", 24.0) <= 0:
        raise KinematicsError(f"frame rate {opts['fps']}: must be positive")


def build_motion(opts: dict, skeleton: Skeleton) -> tuple[Motion, Fit | None]:
    """The motion at ``opts["fps"]`` for ``skeleton``, and the IK fit when it came from keypoints."""
    fps, frames = float(opts.get("fps", 24.0)), opts.get("frames")
    mapping = read_mapping(Path(opts["map"])) if opts.get("map") else {}
    if opts.get("angles"):
        t, angles, loc = read_joint_angles(Path(opts["angles"]), skeleton.names, mapping)
        return resample_angles(t, angles, loc, skeleton.names, fps, frames), None
    if opts.get("keypoints"):
        tracks = read_keypoints(Path(opts["keypoints"])).renamed(mapping)
        tracks = resample_tracks(tracks, float(opts["rate"]), fps, frames)
        # Tracks of another animal: fit a skeleton of its own segment lengths, then play the angles here.
        recorded = skeleton.scaled(lengths_from_tracks(skeleton, tracks)) if opts.get("retarget") else skeleton
        fit = fit_keypoints(recorded, tracks, fps, min_score=float(opts.get("min_score", 0.5)),
                            source=str(opts["keypoints"]))
        if opts.get("retarget"):
            return retarget_motion(fit.motion, recorded, skeleton), fit
        return fit.motion, fit
    try:
        g = walk(skeleton, opts["gait"], fps=fps, frames=frames, cycles=float(opts.get("cycles", 2.0)),
                 frequency=float(opts.get("frequency", 1.0)), stride=opts.get("stride"), duty=opts.get("duty"))
    except ValueError as exc:
        raise KinematicsError(str(exc)) from None
    return g.motion, None
