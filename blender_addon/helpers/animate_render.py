"""Animate a rigged specimen and render it: run as ``python animate_render.py JOB.json`` (loads bpy).

``scant animate`` checks the recording's files and runs this script in a
subprocess with the job: the project; the rig (``auto``: the project's
``model/rig.json`` from ``scant rig``; ``ground-truth``: a synthetic
project's true joints, for tests, benchmarks and figures, and on a real
scan, with a note, its automatic rig: rig.json, else one made here from the
model's shape; or a bones JSON file of name, head, tail, parent); the
motion's options (joint angles, keypoints with their rate, or a gait; the
scene's fps and frames), built here
for the armature Blender holds; and the outputs (MP4, GIF, glTF, IK report)
with size, engine, samples, camera and look. Prints one JSON line: the files
written, the frames and the times. Bad input exits with status 2 and one
``error:`` line.

A job with ``blend`` instead is the add-on's *Render Animation*: a copy of the user's file with the
rig already keyed (``armature`` names it) is opened here and rendered, so Blender's window stays
free; the frames go to ``frames_dir`` as they are made (the operator counts them for its progress).
Run as ``python animate_render.py JOB.json`` or ``blender -b --python animate_render.py -- JOB.json``.
"""

import json
import sys
import time
from pathlib import Path

import bpy  # noqa: F401  (first: see platform-notes on import order)
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from blender_addon.postprocess import animate, rig, scene  # noqa: E402
from blender_addon.postprocess.mesh import PostprocessError, mesh_arrays, remove_pin  # noqa: E402
from scant_core.kinematics import KinematicsError, build_motion  # noqa: E402
from scant_core.postprocess.rig import Bone  # noqa: E402
from scant_core.project import ProjectPaths  # noqa: E402


def bones_file(project: Path, rig_source: str) -> Path:
    if rig_source != "auto":
        return Path(rig_source)
    path = ProjectPaths(project).model_dir / "rig.json"
    if not path.exists():
        raise PostprocessError(f"{path}: no rig; run `scant rig {project}` first (or --rig ground-truth for a "
                               "synthetic project's true joints)")
    return path


def auto_rig_here(obj):
    """The automatic rig (``scant rig``'s, from the mesh's shape) built and bound here; the armature."""
    from scant_core.postprocess.autorig import AutoRigError, auto_rig

    world = rig.world_vertices(obj)
    _, faces = mesh_arrays(obj)
    try:
        result = auto_rig(world, faces)
    except AutoRigError as exc:
        raise PostprocessError(f"{obj.name}: {exc}") from None
    arm = rig.build_armature(result.bones)
    rig.bind_rigid(obj, arm, result.bones, result.vertex_bone)
    print(f"note: automatic rig: {result.legs} of 6 legs, {result.antennae} of 2 antennae, {len(result.bones)} "
          "bones", file=sys.stderr)
    return arm


def load_rigged_specimen(project: Path, rig_source: str, drop_pin: bool = True):
    """Import the project's model and rig it; returns (mesh, armature).

    ``auto``: the bones of ``model/rig.json`` (``scant rig``), refused before any work where there is
    none. ``ground-truth`` on a project without ground truth (a real scan) cannot be honoured: with a
    note on stderr, the project's automatic rig is used instead, ``model/rig.json`` where ``scant rig``
    wrote one, else the rig made here from the imported model's shape (after pin removal)."""
    rig_here = False
    if rig_source == "ground-truth" and not rig.has_ground_truth(project):
        rig_json = ProjectPaths(project).model_dir / "rig.json"
        rig_here = not rig_json.exists()
        print(f"note: {project}: no ground truth (a real scan, not a synthetic one): "
              + (f"rigging the model from its shape instead (`scant rig {project}` saves that rig)" if rig_here
                 else f"using its automatic rig instead ({rig_json})"), file=sys.stderr)
        rig_source = "auto"
    path = None if rig_source == "ground-truth" or rig_here else bones_file(project, rig_source)
    obj = scene.import_model(project)
    if drop_pin:
        try:
            remove_pin(obj)
        except Exception as exc:  # noqa: BLE001 - no pin found (already cut off): animate the mesh as it is
            print(f"note: pin not removed: {str(exc).splitlines()[0]}", file=sys.stderr)
    if rig_source == "ground-truth":
        arm, _ = rig.rig_specimen(obj, project=project, use_ground_truth=True)
        return obj, arm
    if rig_here:
        return obj, auto_rig_here(obj)
    try:
        data = json.loads(path.read_text())
        bones = [Bone(b["name"], tuple(b["head"]), tuple(b["tail"]), b.get("parent")) for b in data["bones"]]
    except FileNotFoundError:
        raise PostprocessError(f"{path}: no such rig file") from None
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise PostprocessError(f"{path}: not a rig file (bones with name, head, tail, parent): {exc}") from None
    arm = rig.build_armature(bones)
    rig.bind_to_armature(obj, arm)
    return obj, arm


def render_blend(job: dict) -> int:
    """Render a saved, keyed file's frame range through a camera and look made here (not in the user's file)."""
    t0 = time.time()
    bpy.ops.wm.open_mainfile(filepath=job["blend"])
    sc = bpy.context.scene
    arm = bpy.data.objects.get(job["armature"])
    if arm is None or arm.type != "ARMATURE":
        raise PostprocessError(f"{job['blend']}: no armature {job['armature']!r}")
    root = next(b.name for b in arm.data.bones if b.parent is None)
    path_xyz = []
    for f in range(sc.frame_start, sc.frame_end + 1):
        sc.frame_set(f)
        path_xyz.append(np.array(arm.matrix_world @ arm.pose.bones[root].head))
    sk = animate.skeleton_from_armature(arm)
    pts = np.vstack([sk.heads, sk.tails])
    extent = float(np.ptp(pts, axis=0).max())
    w, h = job["size"]
    sc.render.resolution_x, sc.render.resolution_y = w, h
    cam = animate.setup_camera(np.array(path_xyz), extent, job.get("camera", "follow"), sc.frame_start)
    if job.get("look", "studio") == "scanner":
        animate.scanner_look(cam)
    else:
        animate.studio_look(float(pts[:, 2].min()), extent)
    written = animate.render_animation(Path(job["mp4"]) if job.get("mp4") else None,
                                       Path(job["gif"]) if job.get("gif") else None, w, h,
                                       job.get("engine", "cycles"), int(job.get("samples", 16)),
                                       int(job.get("threads", 0)), keep_frames=job.get("frames_dir"))
    print(json.dumps({"frames": sc.frame_end - sc.frame_start + 1, "written": [str(p) for p in written],
                      "total_s": round(time.time() - t0, 2)}))
    return 0


def main(path: str) -> int:
    job = json.loads(Path(path).read_text())
    if job.get("blend"):
        return render_blend(job)
    t0 = time.time()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    sc = bpy.context.scene
    scene.use_millimetres(sc)
    mesh, arm = load_rigged_specimen(Path(job["project"]), job.get("rig", "auto"), job.get("remove_pin", True))
    sk = animate.skeleton_from_armature(arm)
    motion, fit = build_motion(job["motion"], sk)
    result = {"frames": motion.frames, "fps": motion.fps, "written": []}
    if fit is not None and job.get("report"):
        fit.write_report(job["report"])
        worst = max(fit.summary().items(), key=lambda kv: kv[1] if kv[1] == kv[1] else -1.0)
        result.update(fit_report=job["report"], fit_worst_part=worst[0], fit_worst_mm=worst[1],
                      fit_unobservable=fit.unobservable())
    animate.keyframe_motion(arm, motion)
    if job.get("frame_range"):
        first, last = job["frame_range"]
        if last > motion.frames:
            raise PostprocessError(f"--frame-range {first}-{last}: the motion has {motion.frames} frames")
        sc.frame_start, sc.frame_end = first, last
        result["frame_range"] = [first, last]
    result["rig_s"] = round(time.time() - t0, 2)
    path_xyz = animate.body_path(sk, motion)
    pts = np.vstack([sk.heads, sk.tails])
    extent = float(np.ptp(pts, axis=0).max())
    w, h = job.get("size", [640, 480])
    sc.render.resolution_x, sc.render.resolution_y = w, h
    cam = animate.setup_camera(path_xyz, extent, job.get("camera", "follow"))
    if job.get("look", "studio") == "scanner":
        animate.scanner_look(cam)
    else:
        animate.studio_look(float(pts[:, 2].min()), extent)
    t1 = time.time()
    if job.get("mp4") or job.get("gif"):
        result["written"] += [str(p) for p in animate.render_animation(
            Path(job["mp4"]) if job.get("mp4") else None, Path(job["gif"]) if job.get("gif") else None, w, h,
            job.get("engine", "cycles"), int(job.get("samples", 16)), int(job.get("threads", 0)))]
    result["render_s"] = round(time.time() - t1, 2)
    if job.get("gltf"):
        result["written"].append(str(animate.export_gltf(Path(job["gltf"]), [arm, mesh])))
    result["total_s"] = round(time.time() - t0, 2)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main(sys.argv[-1]))  # last: Blender's own arguments come before "--" when run by Blender
    except (PostprocessError, KinematicsError) as exc:
        print(f"error: {str(exc).splitlines()[0]}", file=sys.stderr)
        sys.exit(2)
