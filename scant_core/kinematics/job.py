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


def read_rig(source) -> Skeleton:
    """A skeleton from a rig: a bones JSON (``{"bones": [{name, head, tail, parent}]}``, as ``scant rig``
    writes ``model/rig.json``), or a project folder (its ``model/rig.json``, else a synthetic project's
    true joints in ``ground_truth/specimen.json``)."""
    import json

    from ..postprocess.rig import Bone, skeleton_from_joints

    path = Path(source)
    if path.is_dir():
        from ..project import ProjectPaths

        paths = ProjectPaths(path)
        rig_json, truth = paths.model_dir / "rig.json", paths.gt_specimen
        if rig_json.exists():
            path = rig_json
        elif truth.exists():
            try:
                return Skeleton.from_bones(skeleton_from_joints(json.loads(truth.read_text())["joints"]))
            except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
                raise KinematicsError(f"{truth}: no joints to build the rig from ({exc})") from None
        else:
            raise KinematicsError(f"{path}: no model/rig.json; run `scant rig {path}` first")
    if not path.exists():
        raise KinematicsError(f"{path}: no such rig file")
    try:
        data = json.loads(path.read_text())
        bones = [Bone(b["name"], tuple(b["head"]), tuple(b["tail"]), b.get("parent")) for b in data["bones"]]
        return Skeleton.from_bones(bones)
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise KinematicsError(f"{path}: not a rig file (bones with name, head, tail, parent): {exc}") from None


def check_sources(opts: dict) -> None:
    """Read the recording, mapping and source-rig files once (their syntax; the bone names need the rig)."""
    if opts.get("map"):
        read_mapping(Path(opts["map"]))
    if opts.get("source_rig"):
        read_rig(opts["source_rig"])
    if opts.get("angles"):
        read_joint_angles(Path(opts["angles"]))
    elif opts.get("keypoints"):
        read_keypoints(Path(opts["keypoints"]), track=opts.get("track"))
        if not opts.get("rate") or opts["rate"] <= 0:
            raise KinematicsError(f"{opts['keypoints']}: give the recording's frame rate (--rate HZ)")
    elif opts.get("gait") not in ("tripod", "wave"):
        raise KinematicsError("give a motion: joint angles, keypoints, or a gait (tripod or wave)")
    if opts.get("fps", 24.0) <= 0:
        raise KinematicsError(f"frame rate {opts['fps']}: must be positive")


def build_motion(opts: dict, skeleton: Skeleton) -> tuple[Motion, Fit | None]:
    """The motion at ``opts["fps"]`` for ``skeleton``, and the IK fit when it came from keypoints.

    ``opts["source_rig"]``: the recording was made on another specimen of the same layout (its rig, see
    :func:`read_rig`): angles or keypoints are read and fitted on that rig, then retargeted here.
    """
    fps, frames = float(opts.get("fps", 24.0)), opts.get("frames")
    mapping = read_mapping(Path(opts["map"])) if opts.get("map") else {}
    source = read_rig(opts["source_rig"]) if opts.get("source_rig") else None
    if source is not None:
        missing = [n for n in source.names if n not in skeleton.index]
        if missing:
            raise KinematicsError(f"{opts['source_rig']}: bone {missing[0]!r} is not on this rig; retargeting needs "
                                  "rigs of the same layout (the same bone names)")
    if opts.get("angles"):
        rec = source or skeleton
        t, angles, loc = read_joint_angles(Path(opts["angles"]), rec.names, mapping)
        motion = resample_angles(t, angles, loc, rec.names, fps, frames)
        return (retarget_motion(motion, source, skeleton) if source is not None else motion), None
    if opts.get("keypoints"):
        tracks = read_keypoints(Path(opts["keypoints"]), track=opts.get("track")).renamed(mapping)
        tracks = resample_tracks(tracks, float(opts["rate"]), fps, frames)
        # Tracks of another animal: fit a skeleton of its own proportions (its rig, or segment lengths
        # measured from the tracks), then play the angles here.
        if source is not None:
            recorded = source
        elif opts.get("retarget"):
            recorded = skeleton.scaled(lengths_from_tracks(skeleton, tracks))
        else:
            recorded = skeleton
        fit = fit_keypoints(recorded, tracks, fps, min_score=float(opts.get("min_score", 0.5)),
                            source=str(opts["keypoints"]))
        if recorded is not skeleton:
            return retarget_motion(fit.motion, recorded, skeleton), fit
        return fit.motion, fit
    try:
        g = walk(skeleton, opts["gait"], fps=fps, frames=frames, cycles=float(opts.get("cycles", 2.0)),
                 frequency=float(opts.get("frequency", 1.0)), stride=opts.get("stride"), duty=opts.get("duty"))
    except ValueError as exc:
        raise KinematicsError(str(exc)) from None
    return g.motion, None
