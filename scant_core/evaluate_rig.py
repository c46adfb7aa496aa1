"""An automatic rig (``model/rig.json``) against a synthetic specimen's truth: what ``scant evaluate``
reports under ``rig``.

Parts: every model face takes the label of the nearest true surface (the truth mapped into the
model's frame), then the part that label moves with (:func:`~scant_core.postprocess.rig.bone_for_label`:
wings with the thorax); per part, the IoU of the faces the rig gave it and those the truth gives it,
weighted by face area. Faces whose truth is the pin count in no part. Joints: each bone's head and
tail against the same bone of :func:`~scant_core.postprocess.rig.skeleton_from_joints` on the true
joints, as a percentage of the specimen's length.
"""

from __future__ import annotations

import json

import numpy as np


def rig_scores(rig: dict, vertices: np.ndarray, faces: np.ndarray, truth_vertices: np.ndarray,
               truth_faces: np.ndarray, truth_labels: np.ndarray, truth_names: list[str], joints: dict | None,
               length_mm: float, near_truth_mm: float | None = None) -> dict:
    """Scores of a ``rig.json`` record on the model (``vertices``, ``faces``) against the truth, both
    in the model's frame.

    ``near_truth_mm``: count only the model faces within that distance of the true surface (a check
    of the evaluation, not what ``scant evaluate`` reports: a fin the reconstruction spans between
    femur, wing and body lies far from every true surface, and its nearest-surface label says little
    about which part it is)."""
    import trimesh

    from .postprocess.rig import bone_for_label, skeleton_from_joints

    v, f = np.asarray(vertices, float), np.asarray(faces, np.int64)
    face_part = np.asarray(rig["face_part"], np.int64)
    if len(face_part) != len(f):
        raise ValueError(f"rig.json labels {len(face_part)} faces, the model has {len(f)}: re-run `scant rig`")
    parts = rig["part_names"]
    part_bone = {p["part"]: p["bone"] for p in rig["parts"]}
    pred = np.array([_scored_part(parts[i], part_bone) for i in face_part], dtype=object)
    truth = trimesh.Trimesh(truth_vertices, truth_faces, process=False)
    _, off_truth, tri = trimesh.proximity.closest_point(truth, v[f].mean(axis=1))
    true_part = np.array([bone_for_label(truth_names[i]) or "pin" for i in np.asarray(truth_labels)[tri]], dtype=object)
    area = trimesh.Trimesh(v, f, process=False).area_faces
    keep = true_part != "pin"
    if near_truth_mm is not None:
        keep &= off_truth <= near_truth_mm
    out_parts = {}
    for name in sorted(set(true_part[keep]), key=_order):
        p, t = (pred == name) & keep, (true_part == name) & keep
        union = area[p | t].sum()
        out_parts[name] = {"iou": float(area[p & t].sum() / union) if union else 1.0,
                           "area_mm2": float(area[t].sum()), "rig_area_mm2": float(area[p].sum())}
    joint_err = {}
    if joints:
        true_bones = {b.name: b for b in skeleton_from_joints(joints)}
        for b in rig["bones"]:
            tb = true_bones.get(b["name"])
            if tb is None:
                continue
            e = [float(np.linalg.norm(np.subtract(b[k], getattr(tb, k)))) for k in ("head", "tail")]
            joint_err[b["name"]] = {"head_mm": e[0], "tail_mm": e[1], "pct": 100 * max(e) / length_mm}
    names = {b["name"] for b in rig["bones"]}
    want_legs = [k for k in (joints or {}) if k.startswith("leg_")]
    want_ant = [k for k in (joints or {}) if k.startswith("antenna_")]
    ious = [p["iou"] for p in out_parts.values()]
    return {
        "legs": int(rig.get("legs", 0)),
        "antennae": int(rig.get("antennae", 0)),
        "legs_named_as_truth": sum(f"{k}_femur" in names for k in want_legs),
        "antennae_named_as_truth": sum(f"{k}_scape" in names for k in want_ant),
        "part_iou_min": float(min(ious)) if ious else None,
        "part_iou_mean": float(np.mean(ious)) if ious else None,
        "joint_error_pct_max": max((j["pct"] for j in joint_err.values()), default=None),
        "joint_error_pct_median": float(np.median([j["pct"] for j in joint_err.values()])) if joint_err else None,
        "specimen_length_mm": length_mm,
        "parts": out_parts,
        "joints": joint_err,
    }


def _scored_part(part: str, part_bone: dict) -> str:
    return part_bone.get(part, part) if part != "pin" else "pin"


def _order(name: str):
    return (0, ("head", "thorax", "abdomen").index(name)) if name in ("head", "thorax", "abdomen") else (1, name)


def rig_against_truth(model_dir, truth_vertices: np.ndarray, truth_faces: np.ndarray, truth_labels: np.ndarray,
                      truth_names: list[str], info: dict, length_mm: float,
                      truth_to_estimate: dict | None = None) -> dict | None:
    """``model_dir/rig.json`` (``scant rig``) against the truth ``evaluate_project`` read, or None
    without a rig. ``truth_vertices`` are already in the model's frame; the joints of ``info``
    (``specimen.json``) are taken there by ``truth_to_estimate`` (the cameras' score's change of
    frame; without it the frames are one)."""
    from .postprocess.autorig import load_model

    rig_json = model_dir / "rig.json"
    if not rig_json.exists():
        return None
    rig = json.loads(rig_json.read_text())
    v, f = load_model(model_dir / rig.get("model", "specimen.ply"))
    joints = info.get("joints")
    if truth_to_estimate and joints:
        joints = _map_joints(joints, np.array(truth_to_estimate["R"]), np.array(truth_to_estimate["t"]))
    return rig_scores(rig, v, f, truth_vertices, truth_faces, truth_labels, truth_names, joints, length_mm)


def _map_joints(joints: dict, R: np.ndarray, t: np.ndarray) -> dict:
    return {k: {j: (R @ np.asarray(p, float) + t).tolist() for j, p in chain.items()} for k, chain in joints.items()}
