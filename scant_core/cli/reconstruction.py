"""From masks to a model: ``scant poses``, ``reconstruct``, ``evaluate`` and ``report``."""

from __future__ import annotations

import json
import math
from pathlib import Path

from rich.progress import Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from ..config import load_config
from ..project import ProjectPaths
from .common import _emit, _err, console


def cmd_report(args) -> int:
    from ..report import write_report

    root = Path(args.project)
    if not ProjectPaths(root).config.exists():
        return _err(f"{root}: not a scan project (no scan.yaml)")
    r = write_report(root, preview=not args.no_preview)
    if args.json:
        print(json.dumps({"path": str(r.path), "views": r.views, "sections": r.sections, "seconds": r.seconds}))
    else:
        console.print(f"wrote {r.path}: {len(r.sections)} sections ({', '.join(r.sections)}) in {r.seconds:.1f} s",
                      highlight=False)
    return 0


def cmd_poses(args) -> int:
    from ..poses import PoseError, estimate_poses, export_poses

    root = Path(args.project)
    try:
        if args.self_calibrate:
            from ..selfcal import self_calibrate_project

            with console.status("self-calibrating: SIFT in the masks, gimbal-neighbour matches, the full scanner "
                                "model adjusted"):
                result, sc = self_calibrate_project(root)
            m = sc.model
            console.print(f"self-calibrated from {sc.points} tracks ({sc.observations} observations): reprojection "
                          f"{sc.reprojection_before_px:.2f} -> {sc.reprojection_after_px:.2f} px; focal length "
                          f"x{math.exp(m.log_focal):.4f}, principal point {m.cx_px:+.1f}, {m.cy_px:+.1f} px, pin "
                          f"offset {m.pin_y_mm:+.3f}, {m.pin_z_mm:+.3f} mm, X axis tilt {m.x_axis_a_deg:+.2f}, "
                          f"{m.x_axis_b_deg:+.2f} deg ({ProjectPaths(root).relative(ProjectPaths(root).selfcal_json)})",
                          highlight=False)
            info = sc
        elif args.refine:
            from ..refine import RefineOptions, refine_poses, write_refinement

            with console.status("refining poses: SIFT in the masks, gimbal-neighbour matches, adjustment"):
                result, info = refine_poses(root, RefineOptions(refine_focal=args.refine_focal))
            write_refinement(root, info)
            c = info.correction
            console.print(f"refined from {info.points} points ({info.observations} observations): reprojection "
                          f"{info.reprojection_before_px:.2f} -> {info.reprojection_after_px:.2f} px; X offset "
                          f"{c.x_offset_deg:+.3f} deg, distance x{c.distance_scale:.4f}, focal length "
                          f"x{c.focal_scale:.4f} (cameras/refinement.json)", highlight=False)
        else:
            result = estimate_poses(root)
        written = export_poses(root, result)
    except PoseError as exc:
        return _err(str(exc))
    for w in result.warnings:
        console.print(f"[yellow]warning:[/] {w}", highlight=False)
    console.print(f"{len(result.views)} cameras from the {'refined ' if args.refine else ''}scanner geometry "
                  f"({result.source} images): "
                  + ", ".join(str(p.relative_to(root)) for k, p in written.items() if k in ("json", "sfm"))
                  + ", cameras/colmap/", highlight=False)
    _emit(args, {"cameras": len(result.views), "written": {k: str(p) for k, p in written.items()},
                 "refinement": info.record() if args.refine or args.self_calibrate else None,
                 "warnings": result.warnings})
    return 0


def cmd_reconstruct(args) -> int:
    from ..reconstruct.hull import ReconstructionError
    from ..reconstruct.model import ReconstructOptions, reconstruct_project

    root = Path(args.project)
    opts = ReconstructOptions.from_config(load_config(ProjectPaths(root).config))
    if args.resolution:
        opts.hull.resolution = args.resolution
    if args.faces:
        opts.cleanup.target_faces = args.faces
    if args.hull_only:
        opts.photo = opts.carve = None
    with Progress(TextColumn("[progress.description]{task.description}"), TimeElapsedColumn(), console=console) as bar:
        task = bar.add_task("reconstructing", total=None)
        try:
            result = reconstruct_project(root, opts, progress=lambda s: bar.update(task, description=s))
        except ReconstructionError as exc:
            return _err(str(exc))
    glb = ProjectPaths(root).model_file("glb")
    console.print(f"wrote {glb}, .obj (+ .mtl, .png), .ply: {result.summary()}", highlight=False)
    _emit(args, {"model": str(glb), "summary": result.summary()})
    return 0


def cmd_evaluate(args) -> int:
    import json

    from ..evaluate import evaluate_project

    out_ = evaluate_project(Path(args.project))
    if args.json:
        print(json.dumps(out_, indent=1))
        return 0
    t = Table(title=f"{args.project} against its ground truth (model/evaluation.json)")
    t.add_column("measure")
    t.add_column("value", justify="right")
    m = out_.get("mesh")
    if m:
        t.add_row(f"F-score at {m['tau_mm']:.3f} mm (0.5 % of length)", f"{m['f_score']:.3f}")
        t.add_row("accuracy / completeness (mean, mm)", f"{m['accuracy_mm']:.3f} / {m['completeness_mm']:.3f}")
        t.add_row("Chamfer distance (mm)", f"{m['chamfer_mm']:.3f}")
        if "volume_error" in m:
            t.add_row("volume error", f"{m['volume_error']:+.1%}")
        t.add_row("area error", f"{m['area_error']:+.1%}")
        if m.get("thin_completeness_min") is not None:
            t.add_row("thinnest part's completeness (legs, antennae)", f"{m['thin_completeness_min']:.3f}")
        apps = m.get("appendages") or {}
        if apps:
            whole = [k for k, a in apps.items() if a["connected"]]
            t.add_row("legs, antennae one piece with the body", f"{len(whole)} of {len(apps)}")
            for k, a in apps.items():
                t.add_row(f"  {k}: connected / length error / reach",
                          f"{'yes' if a['connected'] else 'no'} / {a['length_error']:+.1%} / {a['reach']:.0%}")
    tx = out_.get("texture")
    if tx and tx.get("colour_error_mean") is not None:
        t.add_row("texture colour error vs the true all-in-focus images (mean / median, of 255)",
                  f"{tx['colour_error_mean']:.1f} / {tx['colour_error_median']:.1f}")
    mk = out_.get("masks")
    if mk:
        t.add_row(f"masks: IoU mean / worst ({mk['views']} views)", f"{mk['iou_mean']:.3f} / {mk['iou_worst']:.3f}")
    c = out_.get("cameras")
    if c:
        t.add_row("camera centre error, max (mm / % of distance)",
                  f"{c['centre_error_mm_max']:.4f} / {c['centre_error_pct_max']:.3f} %")
        t.add_row("camera rotation error, max (deg)", f"{c['rotation_error_deg_max']:.4f}")
    console.print(t)
    return 0


def add_parsers(sub) -> None:
    rp = sub.add_parser("report", help="write report/index.html: one self-contained page with contact sheets, "
                        "focus curves, cameras, metrics, a model preview and timings")
    rp.add_argument("project")
    rp.add_argument("--no-preview", action="store_true", help="skip the model preview picture")
    rp.add_argument("--json", action="store_true", help="print where the report went as JSON")
    rp.set_defaults(func=cmd_report)

    po = sub.add_parser("poses", help="camera poses from the scanner geometry: cameras/cameras.json, "
                        "cameras/cameras.sfm (Meshroom), cameras/colmap/ (COLMAP text model)")
    po.add_argument("project")
    po.add_argument("--self-calibrate", action="store_true",
                    help="estimate the full scanner model (principal point, distortion, the axes' offsets and "
                    "tilts, the camera's pointing) from the specimen's images; writes cameras/selfcal.json")
    po.add_argument("--refine", action="store_true", help="estimate the X offset, camera distance and focal length "
                    "from the images (pycolmap SIFT + adjustment); writes cameras/refinement.json")
    po.add_argument("--refine-focal", action="store_true", help="with --refine, estimate the focal length too "
                    "(weakly determined at narrow fields of view; see docs/reconstruction.md)")
    po.add_argument("--json", action="store_true", help="print the result as one JSON line")
    po.set_defaults(func=cmd_poses)

    rc = sub.add_parser("reconstruct", help="build a textured mesh from masks and cameras: model/specimen.glb, "
                        ".obj (+ .mtl, .png), .ply in mm, and model/reconstruction.json")
    rc.add_argument("project")
    rc.add_argument("--resolution", type=int, help="visual-hull cells along the longest side (scan.yaml: 384)")
    rc.add_argument("--faces", type=int, help="faces of the final mesh (scan.yaml: 60000)")
    rc.add_argument("--hull-only", action="store_true",
                    help="the visual hull only: no free-space carving, no photo-consistency")
    rc.add_argument("--json", action="store_true", help="print the result as one JSON line")
    rc.set_defaults(func=cmd_reconstruct)

    ev = sub.add_parser("evaluate", help="score masks/, cameras/, model/ and its texture of a synthetic project "
                        "against ground_truth/ (the only command that reads it); writes model/evaluation.json")
    ev.add_argument("project")
    ev.add_argument("--json", action="store_true", help="print the scores as JSON")
    ev.set_defaults(func=cmd_evaluate)
