"""Benchmark: poses, refinement and reconstruction on a synthetic scan, scored against its ground truth.

One run measures, on the same processed scan (72 views at 2 MP by default:
X -40..50 step 30, Y every 20 deg, 11 slices; scanned through the simulated
hardware, stacked and masked by scant itself):

* ``scant poses --refine`` and ``scant reconstruct`` wall time and peak RSS
  (each in its own process), and the total against the 10-minute target;
* the model against the true mesh: F-score at 0.5 % of the specimen's length,
  accuracy / completeness, volume error, every leg's and antenna's
  completeness;
* the anchor, in the same run: the visual hull alone (``--hull-only``), which
  is what silhouette-only tools (and the reference scanner's pipeline up to
  Meshroom's meshing) recover;
* refinement from a perturbed calibration (X offset +2 deg, distance +2 %):
  camera-centre error before and after, in % of the distance.

    .venv/bin/python benchmarks/reconstruction.py                    # renders the scan (~30 min)
    .venv/bin/python benchmarks/reconstruction.py --project /tmp/s72 # reuse a processed scan
    .venv/bin/python benchmarks/reconstruction.py --views quick      # 24 views at 1024 x 768
    .venv/bin/python benchmarks/reconstruction.py --views quick --scene gauge_blocks
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from stacking import run_measured  # noqa: E402


def scan_config(kind: str, scene: str = "arthropod"):
    from scant_core.synthetic.demo import demo_config
    from scant_core.config import ScanConfig

    cfg = demo_config(False, 0, scene)
    if kind == "72":
        cfg.camera.width_px, cfg.camera.height_px = 1728, 1152
        cfg.scan.x = {"min_deg": -40.0, "max_deg": 50.0, "step_deg": 30.0}
        cfg.scan.y = {"min_deg": 0.0, "max_deg": 360.0, "step_deg": 20.0}
    return ScanConfig.model_validate(cfg.model_dump())


def limbs_present(parts: dict[str, float], threshold: float = 0.5) -> dict[str, bool]:
    limbs = {}
    for k, v in parts.items():
        limb = "_".join(k.split("_")[:3]) if k.startswith("leg_") else "_".join(k.split("_")[:2])
        limbs[limb] = max(limbs.get(limb, 0.0), v)
    return {k: v > threshold for k, v in limbs.items()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--project", help="a processed synthetic scan to use (copied; the original is not changed)")
    ap.add_argument("--views", choices=["72", "quick"], default="72")
    ap.add_argument("--scene", choices=["arthropod", "gauge_blocks"], default="arthropod",
                    help="gauge_blocks: also the step heights (0.5, 0.1, 0.05 mm) measured on the model")
    args = ap.parse_args()
    from rich.console import Console
    from rich.table import Table

    from scant_core.evaluate import camera_errors, evaluate_project
    from scant_core.poses import CalibrationCorrection, estimate_poses, load_cameras_json
    from scant_core.project import ProjectPaths
    from scant_core.refine import refine_poses

    tmp = Path(tempfile.mkdtemp(prefix="scant-bench-rec-"))
    root = tmp / "project"
    t = time.perf_counter()
    if args.project:
        # Hard links: a 2 MP scan's raw slices are gigabytes, and nothing here rewrites them.
        shutil.copytree(args.project, root, ignore=shutil.ignore_patterns("model", "cameras", "report"),
                        copy_function=os.link)
    else:
        from scant_core.synthetic.scan import simulate_scan

        simulate_scan(scan_config(args.views, args.scene), root, gt_workers=2)
    print(f"scan ready in {time.perf_counter() - t:.0f} s: {root}", file=sys.stderr)
    n_views = len(estimate_poses(root).views)
    py = [sys.executable, "-m", "scant_core.cli"]
    rows = []
    w_poses, r_poses = run_measured(py + ["poses", str(root), "--refine"])
    w_rec, r_rec = run_measured(py + ["reconstruct", str(root)])
    ours = evaluate_project(root)
    rec = json.loads(ProjectPaths(root).reconstruction_json.read_text())
    rows.append(("scant (hull + free-space carving + photo-consistency)", w_poses, w_rec, max(r_poses, r_rec),
                 ours["mesh"], rec))
    shutil.move(str(ProjectPaths(root).model_dir), str(tmp / "model_full"))
    w_hull, r_hull = run_measured(py + ["reconstruct", str(root), "--hull-only"])
    hull = evaluate_project(root)
    rows.append(("visual hull only (anchor)", w_poses, w_hull, max(r_poses, r_hull), hull["mesh"],
                 json.loads(ProjectPaths(root).reconstruction_json.read_text())))
    # Refinement from a perturbed calibration.
    truth = load_cameras_json(ProjectPaths(root).gt_cameras)
    prior = CalibrationCorrection(x_offset_deg=2.0, distance_scale=1.02)
    before = camera_errors(estimate_poses(root, prior).cameras(), truth)
    t = time.perf_counter()
    refined, info = refine_poses(root, prior=prior)
    t_ref = time.perf_counter() - t
    after = camera_errors(refined.cameras(), truth)

    console = Console(width=170)
    tab = Table(title=f"reconstruction, {n_views} views ({root})")
    for c in ("method", "poses+refine s", "reconstruct s", "total s", "peak RSS MB", "F-score", "acc mm",
              "compl mm", "volume err", "limbs present", "faces"):
        tab.add_column(c, justify="right" if c != "method" else "left")
    for name, wp, wr, rss, m, r in rows:
        limbs = limbs_present(m["thin_completeness"])
        tab.add_row(name, f"{wp:.0f}", f"{wr:.0f}", f"{wp + wr:.0f}", f"{rss:.0f}", f"{m['f_score']:.3f}",
                    f"{m['accuracy_mm']:.3f}", f"{m['completeness_mm']:.3f}", f"{m.get('volume_error', float('nan')):+.1%}",
                    f"{sum(limbs.values())}/{len(limbs)}", str(r["faces"]))
    console.print(tab)
    f_full, f_hull = rows[0][4]["f_score"], rows[1][4]["f_score"]
    console.print(f"tau = {rows[0][4]['tau_mm']:.3f} mm (0.5 % of {rows[0][4]['specimen_length_mm']:.0f} mm); "
                  f"F-score scant / hull = {f_full / f_hull:.2f}; stage times {rows[0][5]['timings_s']}")
    t2 = Table(title="refinement from X offset +2 deg and distance +2 %")
    for c in ("", "centre error max (% of distance)", "rotation error max (deg)", "reprojection px"):
        t2.add_column(c)
    t2.add_row("prior", f"{before['centre_error_pct_max']:.3f}", f"{before['rotation_error_deg_max']:.3f}",
               f"{info.reprojection_before_px:.2f}")
    t2.add_row(f"refined ({t_ref:.0f} s, {info.points} points)", f"{after['centre_error_pct_max']:.3f}",
               f"{after['rotation_error_deg_max']:.4f}", f"{info.reprojection_after_px:.2f}")
    console.print(t2)
    console.print(f"correction found: {info.correction}")
    if ours.get("gauge_steps"):
        t3 = Table(title="gauge blocks: step heights by plane fits on the tread tops (reference paper, Table 5)")
        for c in ("step", "true mm", "scant mm", "error um", "relative error", "hull only mm", "hull error um"):
            t3.add_column(c, justify="right")
        for s_, h_ in zip(ours["gauge_steps"], hull.get("gauge_steps") or [{}] * 3):
            t3.add_row(str(s_["step"]), f"{s_['true_mm']:.3f}", f"{s_['measured_mm']:.4f}", f"{s_['error_um']:+.1f}",
                       f"{s_['relative_error']:+.1%}", f"{h_.get('measured_mm', float('nan')):.4f}",
                       f"{h_.get('error_um', float('nan')):+.1f}")
        console.print(t3)
    print(json.dumps({"rows": [{"method": r[0], "poses_s": r[1], "reconstruct_s": r[2], "rss_mb": r[3],
                                "mesh": r[4]} for r in rows],
                      "refinement": {"before": before, "after": after, "info": info.record()}}, default=str),
          file=open(tmp / "results.json", "w"))
    print(f"results: {tmp / 'results.json'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
