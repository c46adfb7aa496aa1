"""Diagnostic: does the carving's NCC window find the floor behind the hull when it is put at the *true* depth?

For some views of a synthetic project, samples the specimen pixels whose true surface lies more than
the carving's margin plus two voxels behind the visual hull (free space the carving should open)
and scores a window of the view against each carving neighbour at the true depth of the pixel,
with the window laid three ways: on the hull's surface moved back along the rays (as the sweep lays
it), fronto-parallel (one depth for the whole window), and on the true surface. Prints, per view
and shape, the share with NCC >= ``--min-ncc`` (0.7: the carving's threshold when the figures in
docs/reconstruction.md were measured; 0.5 since its cross-check) with at least one neighbour, with
the mean of the best two (the score before the cross-check), and per neighbour. The truth is read on
purpose.

    .venv/bin/python benchmarks/carve_windows.py PROJECT --views 0,2,8,16 [--inputs project]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def _ncc(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = a - a.mean(1, keepdims=True)
    b = b - b.mean(1, keepdims=True)
    return (a * b).sum(1) / np.sqrt((a * a).sum(1) * (b * b).sum(1) + 1e-12)


def main(argv=None) -> int:
    import cv2
    import trimesh

    import reconstruction_breakdown as rb
    from carve_oracle import _true_delta
    from scant_core.config import load_config
    from scant_core.project import ProjectPaths
    from scant_core.reconstruct.carve import CarveView, _neighbours, _Work
    from scant_core.reconstruct.hull import Silhouette, field_to_mesh, hull_field_from
    from scant_core.reconstruct.model import ReconstructOptions
    from scant_core.reconstruct.working import grey

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("project", type=Path)
    ap.add_argument("--views", default="0,2,8,16", help="view indices (cameras.json order)")
    ap.add_argument("--inputs", default="project", help="project, true-cameras or truth")
    ap.add_argument("--samples", type=int, default=3000, help="free pixels per view")
    ap.add_argument("--min-ncc", type=float, default=0.7, help="the score threshold the shares count")
    args = ap.parse_args(argv)
    paths = ProjectPaths(args.project)
    opt = ReconstructOptions.from_config(load_config(paths.config))
    co = opt.carve
    cams, masks, images = rb._views(paths, args.inputs)
    truth = rb._truth(paths, "project" if args.inputs == "project" else "truth")[0]
    hf = hull_field_from([Silhouette(c, m, opt.hull.dilate_px) for c, m in zip(cams, masks)], opt.hull)
    mesh = trimesh.Trimesh(*field_to_mesh(hf), process=False)
    voxel = hf.voxel_mm
    side = float((hf.bounds[1] - hf.bounds[0]).max())
    search = co.search_mm if co.search_mm is not None else 0.08 * side
    deltas = np.arange(0.0, search + 1e-9, co.step_voxels * voxel)
    scale = min(1.0, co.work_px / max(c.width for c in cams))
    works = [_Work(CarveView(c, grey(i), m), scale) for c, i, m in zip(cams, images, masks)]
    margin = co.margin_voxels * voxel
    k = co.window
    oy, ox = (a.ravel() for a in np.mgrid[-(k // 2):k // 2 + 1, -(k // 2):k // 2 + 1])
    rng = np.random.default_rng(0)
    for i in (int(v) for v in args.views.split(",")):
        w = works[i]
        t = _true_delta(w, mesh, truth, deltas)
        if t is None:
            continue
        (y0, y1, x0, x1), hz, td, _ = t
        spec = ~np.isnan(hz) & w.mask[y0:y1, x0:x1]
        free = spec & (td > margin + 2 * voxel) & (td < deltas[-1])
        nbrs = _neighbours(i, works, co)
        fy, fx = np.nonzero(free)
        if not len(fy) or not nbrs:
            print(f"view {i}: {len(fy)} free pixels, neighbours {nbrs}: nothing to score")
            continue
        pick = rng.choice(len(fy), min(args.samples, len(fy)), replace=False)
        fy, fx = fy[pick], fx[pick]
        qy = np.clip(fy[:, None] + oy, 0, hz.shape[0] - 1)
        qx = np.clip(fx[:, None] + ox, 0, hz.shape[1] - 1)
        rays = w.rays((qx + x0).astype(float), (qy + y0).astype(float))  # unit camera depth
        hzq = np.nan_to_num(hz, nan=float(np.nanmedian(hz)))[qy, qx]
        tz_c = (hz + td)[fy, fx][:, None]
        tz_q = (hz + td)[qy, qx]
        shapes = {"hull-shaped": hzq + td[fy, fx][:, None], "fronto-parallel": np.repeat(tz_c, len(oy), 1),
                  "true surface": np.where(np.isfinite(tz_q) & spec[qy, qx] & (td[qy, qx] < deltas[-1]), tz_q, tz_c)}
        ref = w.grey[y0:y1, x0:x1][qy, qx]
        print(f"view {i}: {int(free.sum())} free of {int(spec.sum())} specimen pixels, {len(fy)} scored, "
              f"neighbours {nbrs}")
        for name, z in shapes.items():
            pts = (w.center + rays * z[..., None]).reshape(-1, 3)
            sc = []
            for j in nbrs:
                u, v, _ = works[j].project(pts)
                g = cv2.remap(works[j].grey, u.astype(np.float32).reshape(-1, len(oy)),
                              v.astype(np.float32).reshape(-1, len(oy)), cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_REPLICATE)
                sc.append(_ncc(ref, g))
            sc = np.array(sc)
            two = np.sort(sc, 0)[-2:].mean(0)
            t = args.min_ncc
            print(f"   {name:16s} best neighbour >= {t}: {np.mean(sc.max(0) >= t):.2f}   "
                  f"mean of best two: {np.mean(two >= t):.2f}   per neighbour: "
                  f"{np.round(np.mean(sc >= t, axis=1), 2).tolist()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
