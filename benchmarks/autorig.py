"""Automatic rigging on reconstructed synthetic projects, scored against their ground truth.

    .venv/bin/python benchmarks/autorig.py PROJECT [PROJECT ...] [--parts]

Rigs each project's ``model/specimen.ply`` from its shape (``auto_rig``: what ``scant rig`` runs),
without writing anything into the project, and scores it as ``scant evaluate`` does (the truth
mapped into the model's frame by the cameras' change of frame): legs and antennae found and named
as the truth names them, per-part IoU (min, median), joint error in % of the specimen's length
(max, median, and max without the limb tips), and the time taken. ``--parts`` adds a line per part.
The part IoU is given twice: as ``scant evaluate`` counts it, and on the model faces within
``NEAR_TRUTH_MM`` of the true surface only (a check of the evaluation: see docs/autorig.md).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from scant_core.evaluate import camera_errors
from scant_core.evaluate_rig import _map_joints, rig_scores
from scant_core.meshio import read_labelled_ply
from scant_core.poses import load_cameras_json
from scant_core.postprocess.autorig import auto_rig, load_model
from scant_core.project import ProjectPaths


# The evaluation's check: faces this near the true surface only (a reconstruction's fin between
# femur, wing and body lies farther, and the nearest true surface is a weak label for it).
NEAR_TRUTH_MM = 0.2


def score(root: Path) -> tuple[dict, dict, float]:
    paths = ProjectPaths(root)
    v, f = load_model(paths.model_file("ply"))
    t0 = time.perf_counter()
    rig = auto_rig(v, f)
    seconds = time.perf_counter() - t0
    tv, tf, tl, names = read_labelled_ply(paths.gt_mesh)
    info = json.loads(paths.gt_specimen.read_text())
    joints = info["joints"]
    if paths.cameras_json.exists() and paths.gt_cameras.exists():
        scanner = json.loads(paths.gt_scanner.read_text()) if paths.gt_scanner.exists() else 0.0
        frame = camera_errors(load_cameras_json(paths.cameras_json), load_cameras_json(paths.gt_cameras),
                              scanner)["truth_to_estimate"]
        R, t = np.array(frame["R"]), np.array(frame["t"])
        tv, joints = tv @ R.T + t, _map_joints(joints, R, t)
    rig_json = rig.to_json()
    args = (v, f, tv, tf, tl, names, joints, float(info["length_mm"]))
    near = rig_scores(rig_json, *args, near_truth_mm=NEAR_TRUTH_MM)
    return rig_scores(rig_json, *args), near, seconds


def main(argv: list[str]) -> None:
    show_parts = "--parts" in argv
    print("| project | legs | antennae | named as truth | part IoU min / median | the same within "
          f"{NEAR_TRUTH_MM} mm of the truth | joint error % max / median / max without tips | seconds |")
    print("|---|---|---|---|---|---|---|---|")
    for arg in [a for a in argv if not a.startswith("--")]:
        s, near, sec = score(Path(arg))
        ious = [p["iou"] for p in s["parts"].values()]
        near_ious = [p["iou"] for p in near["parts"].values()]
        inner = [j["pct"] if not k.endswith(("tarsus", "flagellum")) else 100 * j["head_mm"] / s["specimen_length_mm"]
                 for k, j in s["joints"].items()]
        print(f"| {arg} | {s['legs']} | {s['antennae']} | {s['legs_named_as_truth']} + "
              f"{s['antennae_named_as_truth']} | {min(ious):.2f} / {np.median(ious):.2f} | "
              f"{min(near_ious):.2f} / {np.median(near_ious):.2f} | "
              f"{s['joint_error_pct_max']:.1f} / {s['joint_error_pct_median']:.1f} / {max(inner):.1f} | {sec:.1f} |")
        if show_parts:
            for k, p in s["parts"].items():
                j = s["joints"].get(k)
                pct = "" if j is None else f"{j['pct']:.1f}"
                q = near["parts"].get(k)
                print(f"|   {k} | | | | {p['iou']:.2f} | {'' if q is None else format(q['iou'], '.2f')} | {pct} | |")


if __name__ == "__main__":
    main(sys.argv[1:])
