"""``scant animate``: a rigged specimen moved by recorded joint angles, keypoint tracks or a procedural gait.

The recording's files are checked here; the rigging, the motion on the rig
Blender holds (``scant_core.kinematics.build_motion``), the keyframes, the
renders and the glTF run in Blender in a subprocess (the add-on's
``helpers/animate_render.py``, with this venv's Python): this package never
loads bpy.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

from .common import EXIT_BAD_INPUT, EXIT_PROCESSING, _emit, _err, console

HELPER = Path(__file__).resolve().parents[2] / "blender_addon" / "helpers" / "animate_render.py"
MOTION_KEYS = ("angles", "keypoints", "gait", "map", "rate", "min_score", "retarget", "source_rig", "track", "fps",
               "frames", "cycles", "frequency", "stride", "duty")


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"--size {text!r}: give width x height in pixels, e.g. 640x480") from None
    if w < 8 or h < 8:
        raise ValueError(f"--size {text!r}: at least 8 x 8 pixels")
    return w, h


def _frame_range(text: str | None) -> tuple[int, int] | None:
    if not text:
        return None
    try:
        a, b = (int(v) for v in text.replace(":", "-").split("-"))
    except ValueError:
        raise ValueError(f"--frame-range {text!r}: give the first and last frame to render, e.g. 1-48") from None
    if a < 1 or b < a:
        raise ValueError(f"--frame-range {text!r}: frames count from 1 and the last comes after the first")
    return a, b


def _resolve(p):
    return str(Path(p).resolve()) if p else None


def cmd_animate(args) -> int:
    from ..kinematics import check_sources

    project = Path(args.project)
    if not project.is_dir():
        return _err(f"{project}: no such project folder")
    opts = {k: getattr(args, k) for k in MOTION_KEYS}
    for k in ("angles", "keypoints", "map", "source_rig"):
        opts[k] = _resolve(opts[k])
    try:
        size = _size(args.size)
        frame_range = _frame_range(args.frame_range)
        if opts["source_rig"] and opts["gait"]:
            raise ValueError("--source-rig retargets a recording (--angles or --keypoints), not a gait")
        check_sources(opts)
    except ValueError as exc:
        return _err(str(exc), EXIT_BAD_INPUT)
    out = Path(args.out) if args.out else None
    if out is not None and out.suffix.lower() not in (".mp4", ".gif"):
        return _err(f"--out {out}: name an .mp4 (or a .gif) file")
    gif = Path(args.gif) if args.gif else (out if out is not None and out.suffix.lower() == ".gif" else None)
    mp4 = out if out is not None and out.suffix.lower() == ".mp4" else None
    if mp4 is None and gif is None and not args.gltf:
        return _err("nothing to write: give --out video.mp4, --gif or --gltf")
    report = None
    if args.keypoints:
        report = Path(args.report) if args.report else (mp4 or gif or Path(args.gltf)).with_suffix(".fit.csv")
    rig = args.rig if args.rig in ("auto", "ground-truth") else _resolve(args.rig)
    job = {"project": str(project.resolve()), "rig": rig, "motion": opts,
           "mp4": _resolve(mp4), "gif": _resolve(gif), "gltf": _resolve(args.gltf), "report": _resolve(report),
           "size": size, "frame_range": frame_range, "engine": args.engine, "samples": args.samples,
           "camera": args.camera, "look": args.look, "remove_pin": not args.keep_pin, "threads": args.threads}
    with tempfile.TemporaryDirectory(prefix="scant-animate-") as tmp:
        job_path = Path(tmp) / "job.json"
        job_path.write_text(json.dumps(job))
        console.print(f"rigging {project} and animating it in Blender", highlight=False)
        run = subprocess.run([sys.executable, str(HELPER), str(job_path)], capture_output=True, text=True)
    if run.returncode != 0:
        lines = [ln for ln in run.stderr.splitlines() if ln.startswith("error:")] or run.stderr.strip().splitlines()[-1:]
        msg = lines[0].removeprefix("error: ") if lines else "Blender failed without a message"
        return _err(msg, EXIT_BAD_INPUT if run.returncode == 2 else EXIT_PROCESSING)
    done = json.loads(run.stdout.strip().splitlines()[-1])
    if done.get("fit_worst_mm") is not None:
        console.print(f"IK fit: RMS misfit per keypoint up to {done['fit_worst_mm']:.3f} mm "
                      f"({done['fit_worst_part']}); per keypoint and frame in {report}", highlight=False)
    if done.get("fit_unobservable"):
        console.print("not pinned down by any keypoint (their angles come from smoothing and the limits): "
                      + ", ".join(done["fit_unobservable"]), highlight=False)
    for p in done["written"]:
        console.print(f"wrote {p}", highlight=False)
    _emit(args, done)
    return 0


def add_parsers(sub) -> None:
    a = sub.add_parser("animate", help="move the rigged specimen by joint angles, keypoints or a gait and render "
                       "it to an MP4 / GIF (and a glTF with the animation)")
    a.add_argument("project", help="the project: its model/ is rigged (by `scant rig` by default; see --rig)")
    src = a.add_mutually_exclusive_group(required=True)
    src.add_argument("--angles", help="joint-angle CSV: time (s), then <bone>.x/.y/.z (degrees) and optional "
                     "<root>.loc_x/_y/_z (mm)")
    src.add_argument("--keypoints", help="3D keypoints fitted by inverse kinematics: a DeepLabCut 3D or anipose CSV, "
                     "or SLEAP HDF5 (a triangulated analysis file or sleap-anipose's points3d.h5); bodyparts named "
                     "<bone>.head / <bone>.tail (or mapped with --map)")
    src.add_argument("--gait", choices=["tripod", "wave"], help="a procedural walk")
    a.add_argument("--map", help="names in the recording -> rig names: JSON object or two-column CSV")
    a.add_argument("--rate", type=float, default=None, help="the keypoint recording's frame rate (Hz)")
    a.add_argument("--retarget", action="store_true", help="the keypoints are another animal's: fit a skeleton of "
                   "its segment lengths (measured from the tracks), play the angles on this rig, scale the walk")
    a.add_argument("--source-rig", help="the recording was made on another specimen of the same layout: its rig "
                   "(a project folder or a bones JSON such as OTHER/model/rig.json); the motion is read on that rig and "
                   "retargeted to this one (segment lengths, the walk scaled by leg length)")
    a.add_argument("--track", help="SLEAP files with several animals: the track (name or index; default the one "
                   "seen in most frames)")
    a.add_argument("--min-score", type=float, default=0.5, help="keypoints with a lower confidence are dropped")
    a.add_argument("--rig", default="auto", help="auto: the project's rig from `scant rig` (model/rig.json); "
                   "ground-truth: a synthetic project's true joints (tests, benchmarks, figures); or a bones JSON file "
                   "({\"bones\": [{name, head, tail, parent}]})")
    a.add_argument("--fps", type=float, default=24.0, help="the scene's frame rate; recordings are resampled to it")
    a.add_argument("--frames", type=int, default=None, help="frames to make (default: the recording's length, or "
                   "--cycles of the gait)")
    a.add_argument("--cycles", type=float, default=2.0, help="gait cycles (without --frames)")
    a.add_argument("--frequency", type=float, default=1.0, help="gait cycles per second")
    a.add_argument("--stride", type=float, default=None, help="gait stride, mm per cycle (default 0.35 leg lengths)")
    a.add_argument("--duty", type=float, default=None, help="fraction of a cycle each foot is down (tripod 0.5, "
                   "wave 5/6)")
    a.add_argument("--size", default="640x480", help="video size WxH in pixels")
    a.add_argument("--frame-range", help="render only these frames of the motion, FIRST-LAST (from 1); the glTF "
                   "holds the same range")
    a.add_argument("--out", help="the video: .mp4 (H.264) or .gif")
    a.add_argument("--gif", help="also a GIF here")
    a.add_argument("--gltf", help="export the animated rig and mesh as glTF (.glb or .gltf)")
    a.add_argument("--report", help="IK fit error per keypoint and frame (CSV; default next to the video)")
    a.add_argument("--camera", choices=["follow", "orbit", "fixed"], default="follow")
    a.add_argument("--look", choices=["studio", "scanner"], default="studio",
                   help="a studio floor and area lights, or the scanner's dome and LED rings")
    a.add_argument("--engine", choices=["cycles", "eevee", "workbench"], default="cycles")
    a.add_argument("--samples", type=int, default=16, help="render samples per pixel")
    a.add_argument("--threads", type=int, default=0, help="render threads (0: all)")
    a.add_argument("--keep-pin", action="store_true", help="do not cut the pin off the model first")
    a.add_argument("--json", action="store_true", help="print the result as one JSON line")
    a.set_defaults(func=cmd_animate)
