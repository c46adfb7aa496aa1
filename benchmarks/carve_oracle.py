"""Diagnostic: how far free-space carving could take a synthetic scan with better depths behind the hull.

Runs ``reconstruction_breakdown.py`` (same stages, same scorer, same ``--set`` options) with the
carving's per-view depth search (``carve._depth_behind_hull``) changed by ``--depth``:

* ``sweep``: the pipeline's plane sweep, unchanged, and a line per view (``--verbose``) or a
  summary of how much of the free space behind the hull it finds: of the specimen pixels whose
  true surface lies more than the margin plus two voxels behind the hull, the share the sweep is
  confident on (``ok&free``), and of its confident pixels those with no such free space;
* ``truth``: every specimen pixel free up to its true depth (the true mesh ray cast along the same
  pixel rays), all of them confident: the ceiling of carving as such;
* ``truth-where-confident``: the true depth, but only on the pixels the sweep is confident on:
  what better depths on today's confident pixels would give;
* ``sweep-where-right``: the sweep's own depth, accepted exactly where it is within one sweep step
  of the truth: what a perfect confidence test on today's sweep would give.

The truth is read on purpose (a benchmark); the pipeline never does.

    .venv/bin/python benchmarks/carve_oracle.py PROJECT --depth truth [--inputs project] [--set carve.rounds=2]
    .venv/bin/python benchmarks/carve_oracle.py PROJECT --depth sweep --by-part [--set carve.min_ncc=0.7 ...]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

MODES = ("sweep", "truth", "truth-where-confident", "sweep-where-right")


def _true_delta(w, mesh, truth, deltas):
    """Hull depth and true offset behind it (camera z) per specimen pixel of one working view, in the
    box of the hull's hits, as ``_depth_behind_hull`` lays its maps out."""
    vv, uu = np.nonzero(w.mask)
    d = w.rays(uu.astype(float), vv.astype(float))
    dn = d / np.linalg.norm(d, axis=1, keepdims=True)
    o = np.repeat(w.center[None], len(uu), 0)
    loc, ri, _ = mesh.ray.intersects_location(o, dn, multiple_hits=False)
    if not len(ri):
        return None
    loc_t, ri_t, fi_t = truth.ray.intersects_location(o, dn, multiple_hits=False)
    zt = np.full(len(uu), np.inf)  # a ray the truth does not stop is free through the whole search
    zt[ri_t] = (loc_t - w.center) @ w.axis
    ft = np.full(len(uu), -1)
    ft[ri_t] = fi_t
    y0, y1, x0, x1 = int(vv[ri].min()), int(vv[ri].max()) + 1, int(uu[ri].min()), int(uu[ri].max()) + 1
    hz = np.full((y1 - y0, x1 - x0), np.nan)
    hz[vv[ri] - y0, uu[ri] - x0] = (loc - w.center) @ w.axis
    tz = np.full_like(hz, np.nan)
    tz[vv[ri] - y0, uu[ri] - x0] = zt[ri]
    face = np.full(hz.shape, -1)  # the true face each pixel sees (-1: none)
    face[vv[ri] - y0, uu[ri] - x0] = ft[ri]
    delta = np.clip(np.nan_to_num(tz - hz, nan=0.0, posinf=deltas[-1]), 0.0, deltas[-1]).astype(np.float32)
    return (y0, y1, x0, x1), hz, delta, face


def _group(name: str) -> str:
    """A true part's name without its side and position: femur, tibia, wing, abdomen ..."""
    return next((k for k in ("femur", "tibia", "tarsus", "antenna", "wing", "pin") if k in name), name)


def install(mode: str, truth, verbose: bool = False, face_group=None) -> list:
    """Swap the carving's depth search for ``mode``; returns the list the per-view counts go to.
    ``face_group`` (the true faces' part groups) adds, per view, the free pixels by the part they see
    and how many pass each of the sweep's tests (``by_part``)."""
    import scant_core.reconstruct.carve as carve

    sweep = carve._depth_behind_hull
    stats: list = []

    def depth_behind_hull(i, works, mesh, deltas, opt):
        w = works[i]
        t = _true_delta(w, mesh, truth, deltas)
        if t is None:
            return None
        box, hz, delta, face = t
        y0, y1, x0, x1 = box
        hit = ~np.isnan(hz)
        one = np.ones_like(delta)
        if mode == "truth":
            return {"box": box, "hull_z": np.nan_to_num(hz), "delta": delta, "score": one, "at_hull": 0 * one,
                    "peak": one, "smooth": one > 0, "specimen": w.mask[y0:y1, x0:x1] & hit,
                    "nbrs": carve._neighbours(i, works, opt)}
        dm = sweep(i, works, mesh, deltas, opt)
        if dm is None or tuple(dm["box"]) != box:
            return dm
        confident = (dm["specimen"] & (dm["score"] >= opt.min_ncc) & (dm["peak"] >= opt.min_peak) & dm["smooth"]
                     & (dm["score"] - dm["at_hull"] >= opt.min_gain))
        step = float(deltas[1] - deltas[0]) if len(deltas) > 1 else 1.0
        voxel = step / opt.step_voxels
        if mode == "truth-where-confident":
            return {**dm, "delta": np.where(confident, delta, 0).astype(np.float32), "score": one,
                    "at_hull": 0 * one, "peak": one, "smooth": one > 0}
        if mode == "sweep-where-right":
            right = np.abs(dm["delta"] - delta) <= 1.01 * step
            return {**dm, "delta": np.where(right, dm["delta"], 0).astype(np.float32), "score": one,
                    "at_hull": 0 * one, "peak": one, "smooth": one > 0}
        margin = opt.margin_voxels * voxel
        spec = dm["specimen"]
        free = spec & (delta > margin + 2 * voxel)
        ok = confident & (dm["delta"] > margin + voxel)
        row = {"view": i, "specimen": int(spec.sum()), "free": int(free.sum()), "ok_free": int((ok & free).sum()),
               "ok_not_free": int((ok & ~free).sum()),
               "score_ok_on_free": float(np.mean(dm["score"][free] >= opt.min_ncc)) if free.any() else 0.0}
        if face_group is not None:
            tests = {"score": dm["score"] >= opt.min_ncc, "gain": dm["score"] - dm["at_hull"] >= opt.min_gain,
                     "peak": dm["peak"] >= opt.min_peak, "smooth": dm["smooth"], "all": ok}
            part = np.where(face >= 0, face_group[np.maximum(face, 0)], "none")
            row["by_part"] = {g: {"free": int((free & (part == g)).sum()),
                                  **{k: int((free & (part == g) & m).sum()) for k, m in tests.items()}}
                              for g in np.unique(part[free])}
        stats.append(row)
        if verbose:
            print("   view", row, flush=True)
        return dm

    carve._depth_behind_hull = depth_behind_hull
    return stats


def main(argv=None) -> int:
    import reconstruction_breakdown as rb

    from scant_core.project import ProjectPaths

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("project", type=Path)
    ap.add_argument("--depth", choices=MODES, default="truth")
    ap.add_argument("--inputs", default="project", help="one of project, true-cameras, truth")
    ap.add_argument("--verbose", action="store_true", help="a line per view (--depth sweep)")
    ap.add_argument("--by-part", action="store_true",
                    help="--depth sweep: the free pixels by the true part they see, and the share passing each "
                         "test (before the cross-check)")
    args, rest = ap.parse_known_args(argv)
    if args.inputs not in ("project", "true-cameras", "truth"):
        ap.error(f"--inputs: {args.inputs!r} is not project, true-cameras or truth")
    # The truth in the frame the cameras are in: moved into the model's for project cameras.
    frame = "project" if args.inputs == "project" else "truth"
    truth, labels, names = rb._truth(ProjectPaths(args.project), frame)[:3]
    groups = np.array([_group(n) for n in names])[labels] if args.by_part else None
    stats = install(args.depth, truth, args.verbose, groups)
    rc = rb.main([str(args.project), "--inputs", args.inputs] + rest)
    if stats:
        free = sum(s["free"] for s in stats)
        ok_free = sum(s["ok_free"] for s in stats)
        ok = ok_free + sum(s["ok_not_free"] for s in stats)
        print(f"sweep: {free} free specimen pixels behind the hull in {len(stats)} view sweeps; confident on "
              f"{ok_free / max(free, 1):.3f} of them; {1 - ok_free / max(ok, 1):.3f} of the confident pixels "
              f"have no free space there (the margin keeps most of those from carving)")
        if args.by_part:
            total: dict = {}
            for s in stats:
                for g, c in s.get("by_part", {}).items():
                    for k, n in c.items():
                        total.setdefault(g, {}).setdefault(k, 0)
                        total[g][k] += n
            print("free pixels by the true part they see; the share passing each test (before the cross-check):")
            cols = ("score", "gain", "peak", "smooth", "all")
            print(f"  {'part':10s} {'free':>8s} " + " ".join(f"{k:>7s}" for k in cols))
            for g, c in sorted(total.items(), key=lambda kv: -kv[1]["free"]):
                n = max(c["free"], 1)
                print(f"  {g:10s} {c['free']:8d} " + " ".join(f"{c[k] / n:7.3f}" for k in cols))
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
