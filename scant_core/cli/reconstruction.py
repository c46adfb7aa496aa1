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
                result, sc = self_calibrate_project(root, distance_from_focus=args.refine)
            m = sc.model
            console.print(f"self-calibrated from {sc.points} tracks ({sc.observations} observations): reprojection "
                          f"{sc.reprojection_before_px:.2f} -> {sc.reprojection_after_px:.2f} px; focal length "
                          f"x{math.exp(m.log_focal):.4f}, principal point {m.cx_px:+.1f}, {m.cy_px:+.1f} px, pin "
                          f"offset {m.pin_y_mm:+.3f}, {m.pin_z_mm:+.3f} mm, X axis tilt {m.x_axis_a_deg:+.2f}, "
                          f"{m.x_axis_b_deg:+.2f} deg ({ProjectPaths(root).relative(ProjectPaths(root).selfcal_json)})",
                          highlight=False)
            if args.refine:
                rec = json.loads(ProjectPaths(root).selfcal_json.read_text())
                if "distance_scale" in rec:
                    console.print(f"camera distance x{rec['distance_scale']:.4f} from {rec['distance_scale_features']} "
                                  "features' focus depths", highlight=False)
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


def _target_from_args(args):
    from ..calibration_target import CharucoTarget

    cols, _, rows = args.squares.lower().partition("x")
    try:
        squares = (int(cols), int(rows))
    except ValueError:
        raise ValueError(f"--squares {args.squares}: columns x rows, for example 9x7") from None
    return CharucoTarget(squares=squares, square_mm=args.square_mm, marker_mm=args.marker_mm,
                         dictionary=args.dictionary, back_first_id=None if args.one_sided else args.back_first_id,
                         thickness_mm=args.thickness_mm)


def cmd_calibrate(args) -> int:
    from ..calibrate import CalibrationError, calibrate_project
    from ..calibration_target import TargetError, write_printable
    from ..config import ConfigError
    from ..poses import PoseError

    try:
        target = _target_from_args(args)
    except (ValueError, TargetError) as exc:
        return _err(str(exc))
    if args.print_board:
        path = write_printable(target, Path(args.print_board), args.dpi)
        w, h = target.size_mm
        console.print(f"wrote {path}: print at {args.dpi} dpi, no scaling; the squares must measure "
                      f"{target.square_mm:g} mm ({w:g} x {h:g} mm in all)", highlight=False)
        return 0
    if not args.project:
        return _err("scant calibrate: name the board scan's project folder (or --print-board FILE)")
    root = Path(args.project)
    if not ProjectPaths(root).config.exists():
        return _err(f"{root}: not a scan project (no scan.yaml)")
    try:
        with console.status("calibrating") as status:
            r = calibrate_project(root, target, [Path(p) for p in args.write_to],
                                  progress=lambda s: status.update(f"calibrating: {s}"))
    except (CalibrationError, PoseError, ConfigError, TargetError) as exc:
        return _err(str(exc))
    m, sg = r.model, r.sigma
    t = Table(title=f"scanner calibration from {r.views} views, {r.slices} raw slices, {r.corners} corners: "
              f"{r.reprojection_px:.3f} px RMS")
    t.add_column("parameter")
    t.add_column("value", justify="right")
    t.add_column("± 1 sigma", justify="right")

    def row(name, value, key, fmt="{:+.4f}", scale=1.0):
        s = sg.get(key)
        t.add_row(name, fmt.format(value), "" if s is None else fmt.format(s * scale).lstrip("+"))

    row("focal length scale", math.exp(m.log_focal), "log_focal", "{:.5f}", math.exp(m.log_focal))
    row("principal point offset x (px)", m.cx_px, "cx_px", "{:+.2f}")
    row("principal point offset y (px)", m.cy_px, "cy_px", "{:+.2f}")
    for k in ("k1", "k2", "p1", "p2", "k3"):
        row(f"distortion {k}", getattr(m, k), k, "{:+.5f}")
    row("X axis tilt about lab Y (deg)", m.x_axis_a_deg, "x_axis_a_deg", "{:+.3f}")
    row("X home angle error (deg)", m.x_offset_deg, "x_offset_deg", "{:+.3f}")
    row("pin offset from the X axis (mm)", m.pin_y_mm, "pin_y_mm", "{:+.3f}")
    row("camera pointing, tilt / pan (deg)", m.point_x_deg, "point_x_deg", "{:+.3f}")
    row("", m.point_y_deg, "point_y_deg", "{:+.3f}")
    row("camera beside the centre, x / z (mm)", m.shift_x_mm, "shift_x_mm", "{:+.3f}")
    row("", m.shift_z_mm, "shift_z_mm", "{:+.3f}")
    row("rail against the optical axis (deg)", m.rail_a_deg, "rail_a_deg", "{:+.3f}")
    row("", m.rail_b_deg, "rail_b_deg", "{:+.3f}")
    row("pupil distance at Z = 0 (mm)", r.pupil_at_z0_mm, "pupil_ref_mm", "{:.3f}")
    row("pupil distance per mm of Z", r.pupil_per_z_mm, "pupil_per_z_mm", "{:+.5f}")
    for a, unit in (("x", "deg"), ("y", "deg")):
        if r.backlash.get(a) is not None:
            row(f"{a.upper()} backlash ({unit})", r.backlash[a], f"backlash_{a}", "{:.3f}")
    console.print(t)
    for n in r.notes:
        console.print(f"note: {n}", highlight=False)
    paths = ProjectPaths(root)
    where = ", ".join([paths.relative(paths.config)] + list(args.write_to))
    console.print(f"wrote {paths.relative(paths.calibration_json)}; hardware.geometry (calibrated: true) into {where}",
                  highlight=False)
    _emit(args, r.record())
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
                    "from the images (pycolmap SIFT + adjustment); writes cameras/refinement.json. With "
                    "--self-calibrate: the camera distance from the focus stacks on top of the self-calibration")
    po.add_argument("--refine-focal", action="store_true", help="with --refine, estimate the focal length too "
                    "(weakly determined at narrow fields of view; see docs/reconstruction.md)")
    po.add_argument("--json", action="store_true", help="print the result as one JSON line")
    po.set_defaults(func=cmd_poses)

    ca = sub.add_parser("calibrate", help="calibrate the scanner from a stacked scan of a ChArUco board on the gimbal: "
                        "intrinsics, distortion, both axes, the rail, backlash; into scan.yaml's hardware.geometry")
    ca.add_argument("project", nargs="?", help="the board scan's project folder (after `scant process`)")
    ca.add_argument("--write-to", action="append", default=[], metavar="SCAN_YAML",
                    help="also write the calibration into this config (the scanner's, for the scans to come); "
                    "repeatable")
    ca.add_argument("--squares", default="9x7", help="the board's squares, columns x rows (default 9x7)")
    ca.add_argument("--square-mm", type=float, default=2.5, help="a square's side as printed (default 2.5)")
    ca.add_argument("--marker-mm", type=float, default=1.8, help="a marker's side as printed (default 1.8)")
    ca.add_argument("--dictionary", default="DICT_4X4_100", help="the ArUco dictionary (default DICT_4X4_100)")
    ca.add_argument("--back-first-id", type=int, default=31,
                    help="the first marker id of the board's back side (default 31)")
    ca.add_argument("--one-sided", action="store_true", help="the board has a pattern on its front only")
    ca.add_argument("--thickness-mm", type=float, default=0.5, help="the board's thickness (default 0.5)")
    ca.add_argument("--print-board", metavar="PNG", help="write the board to print (both sides) and stop")
    ca.add_argument("--dpi", type=int, default=1200, help="with --print-board: the printer's resolution")
    ca.add_argument("--json", action="store_true", help="print the result as one JSON line")
    ca.set_defaults(func=cmd_calibrate)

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
