"""Benchmark: one realistic scanner, posed four ways, each reconstructed and scored in the same run.

A board scan (``--scene charuco``) and a specimen scan are made through the same realistic
synthetic scanner (``simulation.scanner_seed``); the board scan is calibrated with
``scant calibrate``; the specimen's cameras then come from:

* the ideal gimbal (the anchor: what an uncalibrated scanner gives);
* ``--self-calibrate`` alone (the specimen's own images, the nominal geometry as the prior);
* the calibration (``scant calibrate``'s model in scan.yaml);
* the calibration as the prior of ``--self-calibrate``.

Each is reconstructed and scored by ``scant evaluate`` (cameras, the calibration's parameters,
mesh F-score at 0.5 % of the length, volume, legs and antennae in one piece).

    .venv/bin/python benchmarks/calibration.py                    # 24 views x 11 slices at 1024 x 768
    .venv/bin/python benchmarks/calibration.py --views 72 --size 1632x1224
    .venv/bin/python benchmarks/calibration.py --work /tmp/cal    # keep (and reuse) the scans
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

PLANS = {  # views: (X range, Y step)
    24: ({"min_deg": -30.0, "max_deg": 30.0, "step_deg": 30.0}, 45.0),
    72: ({"min_deg": -30.0, "max_deg": 30.0, "step_deg": 30.0}, 15.0),
}


def scans(work: Path, seed: int, views: int, size: tuple[int, int]) -> tuple[Path, Path]:
    from scant_core.config import ScanConfig
    from scant_core.synthetic.demo import demo_config
    from scant_core.synthetic.scan import simulate_scan

    out = []
    for scene in ("charuco", "arthropod"):
        root = work / scene
        if not (root / "ground_truth" / "scanner.json").exists():
            cfg = demo_config(False, seed, scene, "realistic")
            cfg.simulation.scanner_seed = seed  # one scanner for both scans
            cfg.camera.width_px, cfg.camera.height_px = size
            if scene == "arthropod":
                cfg.scan.x, cfg.scan.y = PLANS[views][0], {"min_deg": 0.0, "max_deg": 360.0, "step_deg": PLANS[views][1]}
            t = time.perf_counter()
            simulate_scan(ScanConfig.model_validate(cfg.model_dump()), root, overwrite=True)
            print(f"scanned {root} in {time.perf_counter() - t:.0f} s", file=sys.stderr)
        out.append(root)
    return out[0], out[1]


def run_variant(root: Path, name: str, calibration, self_cal: bool) -> dict:
    from scant_core.calibrate import write_geometry
    from scant_core.config import load_config, save_config
    from scant_core.evaluate import evaluate_project
    from scant_core.poses import estimate_poses, export_poses
    from scant_core.project import ProjectPaths
    from scant_core.reconstruct.model import reconstruct_project
    from scant_core.selfcal import self_calibrate_project

    paths = ProjectPaths(root)
    original = paths.config.read_text()
    t = time.perf_counter()
    try:
        cfg = load_config(paths.config)
        cfg.hardware.geometry.calibrated = False
        cfg.hardware.geometry.model = None
        save_config(cfg, paths.config)
        if calibration is not None:
            write_geometry(paths.config, calibration)
        if self_cal:
            poses, sc = self_calibrate_project(root)
            note = f"{sc.reprojection_after_px:.2f} px" + ("" if sc.accepted else " (refused)")
        else:
            poses, note = estimate_poses(root), ""
        export_poses(root, poses)
        t_poses = time.perf_counter() - t
        shutil.rmtree(paths.model_dir, ignore_errors=True)  # never score the previous variant's model
        try:
            reconstruct_project(root)
        except Exception as exc:  # noqa: BLE001 - a variant's failure is a result (the cameras still score)
            note = f"{note} reconstruction failed: {str(exc).splitlines()[0]}".strip()
        ev = evaluate_project(root)
    finally:
        paths.config.write_text(original)
    keep = root.parent / f"model-{name.replace(' ', '_')}"
    shutil.rmtree(keep, ignore_errors=True)
    if paths.model_dir.is_dir():
        shutil.copytree(paths.model_dir, keep)
    return {"name": name, "eval": ev, "note": note, "poses_s": t_poses, "s": time.perf_counter() - t}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--views", type=int, choices=sorted(PLANS), default=24)
    ap.add_argument("--size", default="1024x768")
    ap.add_argument("--work", default="/tmp/scant-bench-calibration")
    args = ap.parse_args()
    w, h = (int(v) for v in args.size.split("x"))
    work = Path(args.work) / f"s{args.seed}-v{args.views}-{w}x{h}"
    board, specimen = scans(work, args.seed, args.views, (w, h))
    from scant_core.calibrate import calibrate_project
    from scant_core.evaluate import evaluate_project

    t = time.perf_counter()
    cal = calibrate_project(board)
    t_cal = time.perf_counter() - t
    board_eval = evaluate_project(board)["calibration"]
    print(f"board: {cal.views} views, {cal.slices} captures, {cal.corners} corners, {cal.reprojection_px:.3f} px RMS, "
          f"{t_cal:.0f} s; focal {board_eval['focal_error_pct']:+.2f} %, principal point "
          f"{board_eval['principal_point_error_px']:.1f} px, X axis {board_eval['x_axis_error_deg']:.3f} deg, "
          f"Y axis {board_eval['y_axis_error_deg']:.3f} deg, rail {board_eval['rail_error_deg']:.3f} deg", flush=True)
    print()
    print("| poses | centre error max (%) | vs anchor | rotation error max (deg) | F at 0.5 % | volume | "
          "legs, antennae whole | reprojection | poses s | all s |")
    print("|---|---|---|---|---|---|---|---|---|---|", flush=True)
    # Each row is printed (and saved beside the scans) as it is done, so a run cut short keeps what
    # it finished; the anchor last, as the least informative, and the ratio column once it is known.
    variants = [("calibrated (board)", cal, False), ("self-calibrated", None, True),
                ("calibrated + self-calibrated", cal, True), ("ideal gimbal (anchor)", None, False)]
    rows = []
    for name, calibration, self_cal in variants:
        r = run_variant(specimen, name, calibration, self_cal)
        (work / f"row-{name.split(' ')[0]}{'-self' if self_cal and calibration else ''}.json").write_text(
            json.dumps(r, default=str, indent=1))
        rows.append(r)
        print(_row(r, None), flush=True)
    print()
    anchor = rows[-1]["eval"]["cameras"]["centre_error_pct_max"]
    print("| poses | centre error max (%) | vs anchor | rotation error max (deg) | F at 0.5 % | volume | "
          "legs, antennae whole | reprojection | poses s | all s |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows[-1:] + rows[:-1]:
        print(_row(r, anchor))


def _row(r: dict, anchor: float | None) -> str:
    c, m = r["eval"]["cameras"], r["eval"].get("mesh", {})
    apps = m.get("appendages") or {}
    whole = sum(a["connected"] for a in apps.values())
    ratio = f"{c['centre_error_pct_max'] / anchor:.2f}x" if anchor else ""
    return (f"| {r['name']} | {c['centre_error_pct_max']:.3f} | {ratio} | "
            f"{c['rotation_error_deg_max']:.3f} | {m.get('f_score', float('nan')):.3f} | "
            f"{m.get('volume_error', float('nan')):+.1%} | {whole} of {len(apps)} | {r['note']} | "
            f"{r['poses_s']:.0f} | {r['s']:.0f} |")

if __name__ == "__main__":
    import bpy  # noqa: F401  (before pymeshlab and pycolmap: platform-notes)

    main()
