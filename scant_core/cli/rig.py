"""``scant rig``: rig the project's model from its own shape (model/rig.json, model/specimen.blend)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
from rich.table import Table

from ..project import ProjectPaths, write_json
from .common import EXIT_PROCESSING, _emit, _err, console

BLEND_SCRIPT = Path(__file__).resolve().parents[2] / "blender_addon" / "helpers" / "rig_blend.py"


def write_blend(rig, vertices: np.ndarray, faces: np.ndarray, out: Path, timeout: float = 300) -> dict:
    """``out`` (.blend) with the mesh, the armature and the rigid binding, made by bpy in a child process."""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        np.savez(Path(tmp) / "mesh.npz", v=vertices, f=faces, vertex_bone=rig.vertex_bone, face_part=rig.face_part)
        job = {"mesh": str(Path(tmp) / "mesh.npz"), "out": str(out), "parts": rig.part_names,
               "bones": [{"name": b.name, "head": list(map(float, b.head)), "tail": list(map(float, b.tail)),
                          "parent": b.parent} for b in rig.bones]}
        (Path(tmp) / "job.json").write_text(json.dumps(job))
        run = subprocess.run([sys.executable, str(BLEND_SCRIPT), str(Path(tmp) / "job.json")], capture_output=True,
                             text=True, timeout=timeout)
    if run.returncode != 0:
        last = run.stderr.strip().splitlines()[-1] if run.stderr.strip() else f"exit {run.returncode}"
        raise RuntimeError(f"{out}: Blender (bpy) could not save the rig: {last}")
    return json.loads(run.stdout.strip().splitlines()[-1])


def cmd_rig(args) -> int:
    import trimesh

    from ..postprocess.autorig import AutoRigError, auto_rig, load_model

    root = Path(args.project)
    paths = ProjectPaths(root)
    model = paths.model_file("ply")
    if not model.exists():
        return _err(f"{model}: no model to rig; run `scant reconstruct {root}` first")
    v, f = load_model(model)
    try:
        with console.status("rigging: voxels, thickness, limb centre lines, joints"):
            rig = auto_rig(v, f, pitch_mm=args.pitch)
    except AutoRigError as exc:
        return _err(f"{model}: {exc}")
    area = trimesh.Trimesh(v, f, process=False).area_faces
    record = {"model": model.name, **rig.to_json(area)}
    rig_json = paths.model_dir / "rig.json"
    write_json(rig_json, record)
    result = {"rig": str(rig_json), "legs": rig.legs, "antennae": rig.antennae, "bones": len(rig.bones),
              "extrapolated": list(rig.extrapolated)}
    if not args.no_blend:
        blend = paths.model_file("blend")
        try:
            result["blend"] = str(blend)
            result["bound_vertices"] = sum(write_blend(rig, v, f, blend)["counts"].values())
        except (RuntimeError, subprocess.TimeoutExpired) as exc:
            return _err(str(exc), EXIT_PROCESSING)
    if args.json:
        _emit(args, {**result, "parts": record["parts"]})
        return 0
    t = Table(title=f"{root}: automatic rig ({paths.relative(rig_json)})")
    for col in ("part", "carried by", "faces", "area mm²", "bone length mm"):
        t.add_column(col, justify="left" if col in ("part", "carried by") else "right")
    for row in record["parts"]:
        t.add_row(row["part"], "" if row["bone"] == row["part"] else row["bone"], str(row["faces"]), f"{row['area_mm2']:.1f}",
                  "" if row["bone_length_mm"] is None else f"{row['bone_length_mm']:.2f}")
    console.print(t)
    console.print(f"{rig.legs} of 6 legs and {rig.antennae} of 2 antennae found; {len(rig.bones)} bones"
                  + (f"; {paths.relative(paths.model_file('blend'))} saved" if not args.no_blend else ""),
                  highlight=False)
    if rig.extrapolated:  # no model there: the user should know which tips are the mirror side's length
        console.print(f"lengthened to their mirror partner's length (the model lost their tips): "
                      f"{', '.join(rig.extrapolated)}", highlight=False)
    return 0


def add_parsers(sub) -> None:
    p = sub.add_parser("rig", help="rig the project's model from its own shape: bones for body, legs and antennae, "
                                   "every vertex bound to one (model/rig.json, model/specimen.blend)")
    p.add_argument("project")
    p.add_argument("--pitch", type=float, default=None, help="voxel size in mm (default: the model's extent / 280)")
    p.add_argument("--no-blend", action="store_true", help="write model/rig.json only (no Blender file)")
    p.add_argument("--json", action="store_true", help="the result as one JSON line on stdout")
    p.set_defaults(func=cmd_rig)
