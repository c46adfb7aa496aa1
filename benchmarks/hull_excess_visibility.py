"""Diagnostic: is the model's excess over the truth visible free space (could any carving open it)?

Draws points in the model's box, keeps those inside the model, outside every true part and more than
0.1 mm from the true surface (the excess), and counts for each the views in which it lies in front
of the true surface (ground_truth/depth, 0.05 mm slack), and whether that true surface point is seen
by a second view within 40 / 50 / 60 / 90 degrees. The truth is read on purpose.

    .venv/bin/python benchmarks/hull_excess_visibility.py PROJECT [MODEL.ply]
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    import trimesh

    from scant_core.evaluate import camera_errors, surface_distances
    from scant_core.meshio import read_labelled_ply
    from scant_core.poses import load_cameras_json
    from scant_core.project import ProjectPaths

    argv = sys.argv[1:] if argv is None else argv
    paths = ProjectPaths(Path(argv[0]))
    m = trimesh.load(argv[1] if len(argv) > 1 else paths.model_file("ply"), process=False)
    tv, tf, tl, names = read_labelled_ply(paths.gt_mesh)
    frame = camera_errors(load_cameras_json(paths.cameras_json), load_cameras_json(paths.gt_cameras),
                          json.loads(paths.gt_scanner.read_text()))["truth_to_estimate"]
    R, t = np.array(frame["R"]), np.array(frame["t"])
    model = trimesh.Trimesh((m.vertices - t) @ R, m.faces, process=False)  # into the truth's frame
    truth = trimesh.Trimesh(tv, tf, process=False)
    cams = load_cameras_json(paths.gt_cameras)
    views = list(cams)
    depth = {v: np.load(paths.gt_depth(v)) for v in views}
    lo, hi = model.bounds
    n_drawn = 400_000
    p = np.random.default_rng(0).uniform(lo, hi, (n_drawn, 3))
    p = p[model.contains(p)]
    p = p[surface_distances(p, truth) > 0.1]
    inside = np.zeros(len(p), bool)
    for i in np.unique(tl):  # the parts overlap: inside any closed part is inside the truth
        inside |= trimesh.Trimesh(tv, tf[tl == i], process=True).contains(p)
    p = p[~inside]
    volume = len(p) / n_drawn * float(np.prod(hi - lo))
    witness = np.zeros((len(p), len(views)), bool)
    pix = {}
    for j, v in enumerate(views):
        c = cams[v]
        uv, z = c.project(p)
        ui = np.clip(np.floor(uv[:, 0]).astype(int), 0, c.width - 1)
        vi = np.clip(np.floor(uv[:, 1]).astype(int), 0, c.height - 1)
        framed = (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] < c.width) & (uv[:, 1] < c.height)
        gd = depth[v][vi, ui]
        witness[:, j] = framed & np.isfinite(gd) & (z < gd - 0.05)
        pix[v] = (ui, vi, gd)
    axis = {v: cams[v].center / np.linalg.norm(cams[v].center) for v in views}
    best = np.full(len(p), np.inf)  # the smallest angle at which a witness's floor point is seen again
    for j, v in enumerate(views):
        sel = np.flatnonzero(witness[:, j])
        if not len(sel):
            continue
        c = cams[v]
        ui, vi, gd = pix[v]
        ray = c.pixel_rays(vi[sel].astype(float), ui[sel].astype(float))
        floor = c.center + ray * (gd[sel] / (ray @ c.R.T)[:, 2])[:, None]
        for w in views:
            if w == v:
                continue
            cw = cams[w]
            uv, z = cw.project(floor)
            ok = (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] < cw.width) & (uv[:, 1] < cw.height)
            uu = np.clip(uv[:, 0].astype(int), 0, cw.width - 1)
            vv = np.clip(uv[:, 1].astype(int), 0, cw.height - 1)
            seen = ok & (np.abs(depth[w][vv, uu] - z) < 0.1)
            ang = float(np.degrees(np.arccos(np.clip(axis[v] @ axis[w], -1, 1))))
            best[sel[seen]] = np.minimum(best[sel[seen]], ang)
    nw = witness.sum(1)
    print(f"excess: {len(p)} of {n_drawn} points drawn in the model's box, {volume:.1f} mm3; "
          f"in front of the true surface in >= 1 view {np.mean(nw >= 1):.3f}, >= 2 views {np.mean(nw >= 2):.3f}")
    wit = best[nw >= 1]
    print("  its floor seen again within " + ", ".join(f"{a} deg {np.mean(wit <= a):.3f}" for a in (40, 50, 60, 90))
          + f"; never {np.mean(~np.isfinite(wit)):.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
