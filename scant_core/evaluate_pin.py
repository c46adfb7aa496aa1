"""Pin removal scored against a synthetic project's truth: the true specimen without its pin, in the
model's frame (benchmarks/pin_removal.py and the tests; a real scan has no truth)."""

from __future__ import annotations

import numpy as np


def truth_body(project) -> tuple:
    """A synthetic project's true specimen without its pin, in the model's frame: (body, pin) meshes.

    The pin's faces (label ``pin``) are dropped and the holes they leave closed; the truth is moved
    into the model's frame by the change of frame the cameras were scored through
    (``scant_core.evaluate_cameras.camera_errors``' ``truth_to_estimate``).
    """
    import json
    from pathlib import Path

    import trimesh

    from scant_core.evaluate_cameras import camera_errors
    from scant_core.meshio import read_labelled_ply
    from scant_core.poses import load_cameras_json
    from scant_core.project import ProjectPaths

    paths = ProjectPaths(Path(project))
    v, f, labels, names = read_labelled_ply(paths.gt_mesh)
    if paths.cameras_json.exists() and paths.gt_cameras.exists():
        scanner = json.loads(paths.gt_scanner.read_text()) if paths.gt_scanner.exists() else 0.0
        frame = camera_errors(load_cameras_json(paths.cameras_json), load_cameras_json(paths.gt_cameras),
                              scanner)["truth_to_estimate"]
        v = v @ np.array(frame["R"]).T + np.array(frame["t"])
    is_pin = labels == names.index("pin")
    body = trimesh.Trimesh(v, f[~is_pin], process=True)
    body.remove_unreferenced_vertices()
    trimesh.repair.fill_holes(body)
    return body, trimesh.Trimesh(v, f[is_pin], process=True)


def pin_removal_scores(vertices: np.ndarray, faces: np.ndarray, body, pin, removed_points=None,
                       tolerance_mm: float = 0.1, stub_reach_mm: float = 0.5) -> dict:
    """How well a pin was removed, against the true body and pin (:func:`truth_body`).

    ``pin_vertices_outside``: vertices nearer the true pin than the true body and more than
    ``tolerance_mm`` outside the body (pin left standing, or a coarse hull's fat beside it);
    ``pin_stub_vertices``: those of them within ``stub_reach_mm`` of the true pin's surface (the
    pin itself: a reconstructed pin's radius is off by a few tenths of a mm at most, fat beside it
    lies farther out); ``volume_error_pct`` against the true
    body's volume (only for a watertight result); with ``removed_points``, ``body_vertices_removed``:
    deleted vertices within ``tolerance_mm`` of the true body surface or inside it.
    """
    import trimesh

    out = trimesh.Trimesh(np.asarray(vertices, float), np.asarray(faces), process=True)
    sd = trimesh.proximity.signed_distance(body, out.vertices)  # > 0 inside
    to_pin = trimesh.proximity.closest_point(pin, out.vertices)[1]
    pin_side = to_pin < np.abs(sd)
    left = pin_side & (sd < -tolerance_mm)
    r = {"watertight": bool(out.is_watertight), "pin_vertices_outside": int(left.sum()),
         "pin_stub_vertices": int((left & (to_pin < stub_reach_mm)).sum()),
         "pin_outside_max_mm": float(max(0.0, -sd[pin_side].min())) if pin_side.any() else 0.0,
         "volume_mm3": float(out.volume) if out.is_watertight else None, "body_volume_mm3": float(body.volume)}
    r["volume_error_pct"] = 100 * (r["volume_mm3"] / r["body_volume_mm3"] - 1) if out.is_watertight else None
    if removed_points is not None and len(removed_points):
        rs = trimesh.proximity.signed_distance(body, np.asarray(removed_points, float))
        r["removed_vertices"] = int(len(rs))
        r["body_vertices_removed"] = int((rs > -tolerance_mm).sum())
    return r
