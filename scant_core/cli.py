"""The ``scant`` command."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from .config import ConfigError, ScanConfig, dump_config, load_config, save_config
from .project import ProjectError, ProjectPaths, write_image

console = Console(stderr=True)
out = Console()


# Exit codes: scripts tell bad input from a hardware fault from a stage that failed.
EXIT_BAD_INPUT = 2  # a broken config, a missing file, not a project
EXIT_HARDWARE = 3  # a Tic, the scanner or a camera failed or is unplugged
EXIT_PROCESSING = 4  # a stage failed on some views or projects (the others were done)


def _emit(args, result: dict) -> None:
    """With --json, the command's result as one JSON line on stdout (messages go to stderr)."""
    if getattr(args, "json", False):
        print(json.dumps(result, default=str))


def _err(msg: str, code: int = EXIT_BAD_INPUT) -> int:
    for line in str(msg).splitlines():
        console.print(f"[bold red]error:[/] {line}", highlight=False, soft_wrap=True)
    return code


# ------------------------------------------------------------------ config


def cmd_config_validate(args) -> int:
    cfg = load_config(args.file)
    n_views, n_slices = len(cfg.views()), len(cfg.slices())
    out.print(f"{args.file}: valid (schema {cfg.schema_version}); {n_views} views x {n_slices} slices = "
              f"{n_views * n_slices} captures", highlight=False)
    return 0


def cmd_config_show(args) -> int:
    cfg = load_config(args.file)
    out.print(dump_config(cfg), end="", highlight=False, markup=False)
    t = Table(title="scan plan", show_header=True)
    t.add_column("axis")
    t.add_column("range")
    t.add_column("positions", justify="right")
    t.add_column("microsteps per unit", justify="right")
    for axis, rng, vals in (("X", cfg.scan.x, cfg.scan.x.values()), ("Y", cfg.scan.y, cfg.scan.y.values(True)),
                            ("Z", cfg.scan.z, cfg.scan.z.values())):
        cal = getattr(cfg.hardware, axis.lower())
        lo, hi, st = (getattr(rng, k) for k in rng.model_fields)
        t.add_row(axis, f"{lo:g} .. {hi:g} step {st:g} {cal.unit}", str(len(vals)), f"{cal.microsteps_per_unit:.4g}")
    console.print(t)
    return 0


def cmd_config_init(args) -> int:
    path = Path(args.output)
    if path.exists() and not args.force:
        return _err(f"{path}: exists; pass --force to overwrite")
    save_config(ScanConfig(), path)
    out.print(f"wrote {path}", highlight=False)
    return 0


def cmd_config_import_reference(args) -> int:
    from .reference_config import import_reference_config

    result = import_reference_config(args.file)
    path = Path(args.output)
    if path.exists() and not args.force:
        return _err(f"{path}: exists; pass --force to overwrite")
    save_config(result.config, path)
    for note in result.assumptions:
        console.print(f"[yellow]assumed:[/] {note}", highlight=False)
    cfg = result.config
    out.print(f"wrote {path}: X {cfg.scan.x.min_deg:g}..{cfg.scan.x.max_deg:g} deg step {cfg.scan.x.step_deg:g}, "
              f"Y {cfg.scan.y.min_deg:g}..{cfg.scan.y.max_deg:g} deg step {cfg.scan.y.step_deg:g}, "
              f"Z {cfg.scan.z.min_mm:g}..{cfg.scan.z.max_mm:g} mm step {cfg.scan.z.step_mm:g}", highlight=False)
    return 0


# ------------------------------------------------------------------ demo


def demo_config(quick: bool, seed: int, scene: str) -> ScanConfig:
    """The demo scan: 24 views x 11 slices at 1024 x 768, or a small quick one."""
    cfg = ScanConfig(project_name="demo_specimen")
    cfg.simulation.seed = seed
    cfg.simulation.scene = scene
    cfg.camera.gamma = 0.6
    cfg.camera.exposure_us = 30000.0
    if quick:
        cfg.camera.width_px, cfg.camera.height_px = 640, 480
        cfg.scan.x = {"min_deg": -20.0, "max_deg": 20.0, "step_deg": 40.0}
        cfg.scan.y = {"min_deg": 0.0, "max_deg": 360.0, "step_deg": 90.0}
        cfg.scan.z = {"min_mm": -62.0, "max_mm": -38.0, "step_mm": 4.8}
        cfg.reconstruction = {"resolution": 256, "faces": 20000, "texture_px": 1024, "photo_rounds": 2}
    return ScanConfig.model_validate(cfg.model_dump())


def cmd_demo(args) -> int:
    from .synthetic.scan import WRITTEN_WHERE, simulate_scan

    cfg = load_config(args.config) if args.config else demo_config(args.quick, args.seed, args.scene)
    if args.config and args.seed is not None:
        cfg.simulation.seed = args.seed
    out_dir = Path(args.out)
    n = len(cfg.views()) * len(cfg.slices())
    console.print(f"scanning a simulated {cfg.simulation.scene.replace('_', ' ')} on the simulated scanner "
                  f"({len(cfg.views())} views x {len(cfg.slices())} slices, {cfg.camera.width_px} x "
                  f"{cfg.camera.height_px}) into {out_dir}", highlight=False)
    with Progress(TextColumn("[progress.description]{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), TimeRemainingColumn(), console=console, transient=False) as bar:
        task = bar.add_task("captures", total=n)

        def progress(done, total, what):
            bar.update(task, completed=done, description=what)

        result = simulate_scan(cfg, out_dir, progress=progress, overwrite=args.overwrite, gt_workers=args.workers)
        model = _demo_model(out_dir, bar, task)
    t = Table(title=f"wrote {result.root} in {result.seconds:.1f} s")
    t.add_column("what")
    t.add_column("count", justify="right")
    t.add_column("where")
    for k, v in result.written.items():
        t.add_row(k, str(v), WRITTEN_WHERE.get(k, ""))
    t.add_row("manifest", str(result.captures), "manifest.jsonl")
    t.add_row("config", "1", "scan.yaml")
    t.add_row("cameras", str(len(result.views)), "ground_truth/cameras.json")
    if model:
        t.add_row("estimated cameras", str(len(result.views)), "cameras/cameras.json, .sfm, colmap/")
        t.add_row("textured model", model["summary"], "model/specimen.glb, .obj, .ply")
        m = model["evaluation"]["mesh"]
        t.add_row("model vs truth", f"F {m['f_score']:.2f} at {m['tau_mm']:.2f} mm", "model/evaluation.json")
    from .report import write_report

    rep = write_report(result.root)
    t.add_row("report", f"{len(rep.sections)} sections", "report/index.html")
    console.print(t)
    return 0


def _demo_model(root: Path, bar, task) -> dict | None:
    """The demo's last stages: cameras, a textured model and its evaluation against the truth."""
    from .evaluate import evaluate_project
    from .poses import estimate_poses, export_poses
    from .reconstruct.model import reconstruct_project

    bar.update(task, description="cameras")
    export_poses(root, estimate_poses(root))
    result = reconstruct_project(root, progress=lambda s: bar.update(task, description=s))
    bar.update(task, description="evaluating the model")
    return {"summary": result.summary(), "evaluation": evaluate_project(root)}


# ------------------------------------------------------------------ hardware


def _rig_or_real(cfg: ScanConfig, simulate: bool):
    """(scanner, camera, rig): simulated Tics and camera, or the real devices in the config."""
    if simulate:
        from .hardware.simulated import SimulatedScannerRig

        rig = SimulatedScannerRig(cfg.hardware)
        return rig.scanner(), rig.camera(cfg), rig
    from .hardware.cameras import open_camera
    from .hardware.scanner import Scanner

    if cfg.camera.backend.value == "simulated":
        raise ConfigError(["camera.backend is 'simulated': pass --simulate, or set the real camera's backend"])
    return Scanner.open(cfg.hardware), open_camera(cfg), None


def cmd_devices(args) -> int:
    from .hardware.tic import PRODUCTS, list_tics

    backend = None
    if args.simulate:
        from .hardware.simulated import SimulatedScannerRig

        backend = SimulatedScannerRig(ScanConfig().hardware).backend
    t = Table(title="Tic stepper controllers" + (" (simulated)" if args.simulate else ""))
    for col in ("product", "serial", "bus/address", "state"):
        t.add_column(col)
    tics = list_tics(backend=backend)
    for info in tics:
        state = info.problem or ""
        if info.serial_number and not info.problem:
            from .hardware.tic import Tic, open_tic

            st = Tic(open_tic(info.serial_number, backend=backend)).status()
            state = f"{st.operation_state.name.lower()}, position {st.current_position}"
        t.add_row(info.product, info.serial_number or "?", f"{info.bus}/{info.address}", state)
    out.print(t)
    if not tics:
        out.print(f"no Tics found (vendor 0x1ffb, products {', '.join(PRODUCTS.values())}); check USB and power")
    return 0


def cmd_home(args) -> int:
    cfg = load_config(args.config) if args.config else ScanConfig()
    scanner, camera, rig = _rig_or_real(cfg, args.simulate)
    with scanner:
        scanner.home()
        p = scanner.position()
    out.print(f"homed: X {p.x:g} deg, Y {p.y:g} deg, Z {p.z:g} mm", highlight=False)
    return 0


def cmd_move(args) -> int:
    cfg = load_config(args.config) if args.config else ScanConfig()
    scanner, camera, rig = _rig_or_real(cfg, args.simulate)
    with scanner:
        if rig is not None or args.home:
            scanner.home()  # a fresh simulated rig always starts unhomed
        else:
            for ax in scanner.axes.values():
                ax.homed = ax.homed or not ax.tic.status().position_uncertain
        p = scanner.move(x=args.x, y=args.y, z=args.z)
    out.print(f"at X {p.x:g} deg, Y {p.y:g} deg, Z {p.z:g} mm", highlight=False)
    return 0


def cmd_scan(args) -> int:
    from .scanning import ScanError, ScanRunner

    if args.resume:
        root = Path(args.resume)
        cfg = load_config(root / "scan.yaml")
    else:
        if not args.config:
            return _err("give a scan.yaml, or --resume DIR")
        cfg = load_config(args.config)
        root = Path(args.out or cfg.project_name)
        if (root / "manifest.jsonl").exists():
            return _err(f"{root}: already holds a scan; resume it with 'scant scan --resume {root}'")
    scanner, camera, rig = _rig_or_real(cfg, args.simulate)
    total = len(cfg.views()) * len(cfg.slices())
    with Progress(TextColumn("[progress.description]{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), TimeRemainingColumn(), console=console) as bar:
        task = bar.add_task("scan", total=total)

        def events(e):
            if e.kind in ("start", "capture"):
                bar.update(task, completed=e.done, description=f"{e.view or 'scan'} {e.slice or ''}")
            elif e.kind == "retry":
                console.print(f"[yellow]retry:[/] {e.view}/{e.slice}: {e.message}", highlight=False)

        from .pipeline import view_stages
        from .scanning import ViewProcessor

        processing = cfg.stacking.enabled or cfg.masking.enabled
        processor = ViewProcessor([view_stages(root, cfg)] if processing else [], max_pending=2)
        try:
            result = ScanRunner(cfg, root, scanner, camera, events=events, processor=processor).run()
        except ScanError as exc:
            return _err(str(exc))
        finally:
            processor.close()
    console.print(f"{result.state}: {result.captured_now} captures taken now, {result.already_done} already on disk, "
                  f"{result.planned} planned, in {root} ({result.seconds:.1f} s)", highlight=False)
    _emit(args, {"state": result.state, "captured_now": result.captured_now, "already_done": result.already_done,
                 "planned": result.planned, "project": str(root), "seconds": result.seconds})
    return 0


# ------------------------------------------------------------------ processing


def cmd_stack(args) -> int:
    from .project import write_json
    from .stacking import StackingError, StackOptions, focus_stack

    opts = StackOptions(drop_blurred=not args.keep_all, sharpness_threshold=args.threshold, align=not args.no_align,
                        reference=args.reference, motion=args.motion)
    try:
        result = focus_stack([Path(p) for p in args.images], opts)
    except StackingError as exc:
        return _err(str(exc))
    write_image(Path(args.output), result.edof)
    if args.depth_map:
        write_image(Path(args.depth_map), result.depth)
    if args.record:
        write_json(Path(args.record), result.record())
    for s in result.slices:
        if not s.kept:
            console.print(f"[yellow]not used:[/] {s.source}: {s.reason}", highlight=False)
    note = " (passed through: fewer than two usable slices)" if result.passed_through else ""
    console.print(f"wrote {args.output}: {len(result.kept)} of {len(result.slices)} slices fused in "
                  f"{result.timings['total']:.1f} s{note}", highlight=False)
    _emit(args, {"output": args.output, "kept": len(result.kept), "slices": len(result.slices),
                 "passed_through": result.passed_through, "seconds": result.timings["total"]})
    return 0


def cmd_mask(args) -> int:
    from .masking import MaskOptions, mask_image, write_cutouts
    from .project import read_image

    try:
        image = read_image(Path(args.image))
    except ProjectError as exc:
        return _err(str(exc))
    opts = MaskOptions(threshold=args.threshold, work_px=args.work_px)
    if args.structured_model:
        opts.detector, opts.structured_model = "structured", args.structured_model
    try:
        result = mask_image(image, opts)
    except (ValueError, FileNotFoundError) as exc:
        return _err(f"{args.image}: {exc}")
    write_image(Path(args.output), result.mask)
    if args.cutout:
        cut = Path(args.cutout)
        write_cutouts(image, result.mask, cut, cut.with_suffix(".jpg") if args.jpeg else None)
    for w in result.warnings:
        console.print(f"[yellow]warning:[/] {args.image}: {w}", highlight=False)
    console.print(f"wrote {args.output}: {result.coverage:.1%} specimen, threshold {result.threshold:.3f}, "
                  f"{result.timings['total']:.2f} s", highlight=False)
    _emit(args, {"output": args.output, "coverage": result.coverage, "threshold": result.threshold,
                 "warnings": result.warnings, "seconds": result.timings["total"]})
    return 0


def cmd_process(args) -> int:
    from .pipeline import process_project

    root = Path(args.project)
    with Progress(TextColumn("[progress.description]{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), TimeRemainingColumn(), console=console) as bar:
        task = bar.add_task("processing", total=None)

        def progress(done, total, view):
            bar.update(task, total=total, completed=done, description=f"processing {view}")

        try:
            summary = process_project(root, force=args.force, progress=progress)
        except (ConfigError, ProjectError) as exc:
            return _err(str(exc))
    for view, why in summary.failed.items():
        console.print(f"[yellow]{view}:[/] {why}", highlight=False)
    for view, warnings in summary.warnings.items():
        for w in warnings:
            console.print(f"[yellow]warning:[/] {view}: {w}", highlight=False)
    console.print(f"{len(summary.stacked)} views stacked (edof/), {len(summary.masked)} masked and tagged "
                  f"(masks/, cutouts/), {len(summary.skipped)} already done, {len(summary.failed)} not processed",
                  highlight=False)
    if not args.no_report:
        _write_report(root)
    if getattr(args, "json", False):
        print(json.dumps({"stacked": summary.stacked, "masked": summary.masked, "skipped": summary.skipped,
                          "failed": summary.failed, "warnings": summary.warnings}))
    return EXIT_PROCESSING if summary.failed else 0


def _write_report(root: Path) -> None:
    from .report import write_report

    try:
        r = write_report(root)
    except Exception as exc:  # noqa: BLE001 - a report that cannot be written never fails the stage
        console.print(f"[yellow]report not written:[/] {str(exc).splitlines()[0]}", highlight=False)
        return
    console.print(f"report: {r.path} ({', '.join(r.sections)})", highlight=False)


def cmd_report(args) -> int:
    from .report import write_report

    root = Path(args.project)
    if not (root / "scan.yaml").exists():
        return _err(f"{root}: not a scan project (no scan.yaml)")
    r = write_report(root, preview=not args.no_preview)
    if args.json:
        print(json.dumps({"path": str(r.path), "views": r.views, "sections": r.sections, "seconds": r.seconds}))
    else:
        console.print(f"wrote {r.path}: {len(r.sections)} sections ({', '.join(r.sections)}) in {r.seconds:.1f} s",
                      highlight=False)
    return 0


def cmd_batch(args) -> int:
    from .batch import BatchOptions, run_batch

    stages = tuple(s.strip() for s in args.stages.split(",") if s.strip())
    opts = BatchOptions(scheduler=args.scheduler, workers=args.workers, stages=stages, force=args.force)
    with Progress(TextColumn("[progress.description]{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), TimeRemainingColumn(), console=console) as bar:
        task = bar.add_task("batch", total=None)

        def progress(done, total, what):
            bar.update(task, total=total, completed=done, description=what)

        try:
            result = run_batch([Path(p) for p in args.projects], opts, progress=progress)
        except (FileNotFoundError, ValueError) as exc:
            return _err(str(exc))
    for f in result.summary()["failures"]:
        console.print(f"[yellow]{Path(f['project']).name} {f['task']}:[/] {f['error']}", highlight=False)
    if not args.no_report:
        for p in args.projects:
            _write_report(Path(p))
    s = result.summary()
    if args.json:
        print(json.dumps(s))
    else:
        console.print(f"{s['done']} tasks done, {s['skipped']} already done, {s['failed']} failed, "
                      f"{s['blocked']} blocked, on {s['workers']} workers in {s['seconds']:.1f} s", highlight=False)
    return EXIT_PROCESSING if s["failed"] or s["blocked"] else 0


def cmd_poses(args) -> int:
    from .poses import PoseError, estimate_poses, export_poses

    root = Path(args.project)
    try:
        if args.refine:
            from .refine import RefineOptions, refine_poses, write_refinement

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
                 "refinement": info.record() if args.refine else None, "warnings": result.warnings})
    return 0


def cmd_reconstruct(args) -> int:
    from .reconstruct.hull import ReconstructionError
    from .reconstruct.model import ReconstructOptions, reconstruct_project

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
    console.print(f"wrote {root / 'model'}/specimen.glb, .obj (+ .mtl, .png), .ply: {result.summary()}",
                  highlight=False)
    _emit(args, {"model": str(root / "model" / "specimen.glb"), "summary": result.summary()})
    return 0


def cmd_evaluate(args) -> int:
    import json

    from .evaluate import evaluate_project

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
    c = out_.get("cameras")
    if c:
        t.add_row("camera centre error, max (mm / % of distance)",
                  f"{c['centre_error_mm_max']:.4f} / {c['centre_error_pct_max']:.3f} %")
        t.add_row("camera rotation error, max (deg)", f"{c['rotation_error_deg_max']:.4f}")
    console.print(t)
    return 0


# ------------------------------------------------------------------ main


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="scant", description="Scan small specimens into textured 3D models.")
    sub = p.add_subparsers(dest="command", required=True)

    c = sub.add_parser("config", help="check, show, create and import scan configurations")
    cs = c.add_subparsers(dest="config_command", required=True)
    v = cs.add_parser("validate", help="check a scan.yaml; one line per problem")
    v.add_argument("file")
    v.set_defaults(func=cmd_config_validate)
    s = cs.add_parser("show", help="print a scan.yaml with every default filled in, and its scan plan")
    s.add_argument("file")
    s.set_defaults(func=cmd_config_show)
    i = cs.add_parser("init", help="write a scan.yaml with the defaults")
    i.add_argument("-o", "--output", default="scan.yaml")
    i.add_argument("--force", action="store_true")
    i.set_defaults(func=cmd_config_init)
    r = cs.add_parser("import-reference", help="convert a reference scanner (scAnt) config")
    r.add_argument("file")
    r.add_argument("-o", "--output", required=True)
    r.add_argument("--force", action="store_true")
    r.set_defaults(func=cmd_config_import_reference)

    dv = sub.add_parser("devices", help="list connected Tic controllers with serial numbers and state")
    dv.add_argument("--simulate", action="store_true", help="list the simulated scanner's Tics")
    dv.set_defaults(func=cmd_devices)
    h = sub.add_parser("home", help="home the X and Z axes on their limit switches")
    h.add_argument("--config", help="scan.yaml with the hardware calibration")
    h.add_argument("--simulate", action="store_true")
    h.set_defaults(func=cmd_home)
    mv = sub.add_parser("move", help="move axes to positions in degrees / millimetres")
    mv.add_argument("--x", type=float)
    mv.add_argument("--y", type=float)
    mv.add_argument("--z", type=float)
    mv.add_argument("--config")
    mv.add_argument("--home", action="store_true", help="home first")
    mv.add_argument("--simulate", action="store_true")
    mv.set_defaults(func=cmd_move)
    sc = sub.add_parser("scan", help="run a scan (every view a focus stack) into a project folder")
    sc.add_argument("config", nargs="?", help="scan.yaml")
    sc.add_argument("--out", help="project folder (default: the project name)")
    sc.add_argument("--resume", metavar="DIR", help="finish an interrupted scan in DIR")
    sc.add_argument("--simulate", action="store_true", help="simulated Tics and camera")
    sc.add_argument("--json", action="store_true", help="print the result as one JSON line")
    sc.set_defaults(func=cmd_scan)

    st = sub.add_parser("stack", help="fuse a focus stack (images in Z order) into one EDOF image")
    st.add_argument("images", nargs="+")
    st.add_argument("--output", "-o", required=True)
    st.add_argument("--depth-map", help="write the source-slice index per pixel here (PNG)")
    st.add_argument("--record", help="write the per-stack record (JSON) here")
    st.add_argument("--threshold", type=float, help="sharpness threshold (default: automatic)")
    st.add_argument("--keep-all", action="store_true", help="do not drop blurred slices")
    st.add_argument("--no-align", action="store_true")
    st.add_argument("--reference", type=int, help="index of the slice whose frame the output is in")
    st.add_argument("--motion", choices=("rail", "lens"), default="rail",
                    help="how focus moved between slices: rail = camera or specimen moved along the axis "
                         "(this scanner's slider, macro rails; default), lens = the focus ring turned")
    st.add_argument("--json", action="store_true", help="print the result as one JSON line")
    st.set_defaults(func=cmd_stack)
    mk = sub.add_parser("mask", help="remove the background of one image: a mask, optionally an RGBA cut-out")
    mk.add_argument("image")
    mk.add_argument("--output", "-o", required=True, help="mask PNG (white = specimen)")
    mk.add_argument("--cutout", help="RGBA PNG with the mask as alpha")
    mk.add_argument("--jpeg", action="store_true", help="also a black-background JPEG next to the cut-out")
    mk.add_argument("--threshold", type=float, help="relative distance from the dome (default: automatic)")
    mk.add_argument("--work-px", type=int, default=1280, help="long side at which the outline is traced")
    mk.add_argument("--structured-model", help="use OpenCV's structured-edge detector with this model file")
    mk.add_argument("--json", action="store_true", help="print the result as one JSON line")
    mk.set_defaults(func=cmd_mask)

    pr = sub.add_parser("process", help="run the processing stages on a project: stacking (edof/), masks, cut-outs, EXIF")
    pr.add_argument("project")
    pr.add_argument("--force", action="store_true", help="redo views that are already done")
    pr.add_argument("--no-report", action="store_true", help="do not write report/index.html at the end")
    pr.add_argument("--json", action="store_true", help="print what was done as JSON")
    pr.set_defaults(func=cmd_process)

    bt = sub.add_parser("batch", help="process many projects on a Dask cluster (one task per view for stacking and "
                        "masking, one per project for poses and reconstruction); writes each project's edof/, "
                        "masks/, cutouts/, cameras/, model/, report/ and batch/ (done/ records and log.jsonl)")
    bt.add_argument("projects", nargs="+", help="project folders (on storage every worker sees)")
    bt.add_argument("--scheduler", help="tcp://HOST:PORT of a running Dask scheduler (default: a local cluster "
                    "on 127.0.0.1)")
    bt.add_argument("--workers", type=int, default=2, help="worker processes of the local cluster")
    bt.add_argument("--stages", default="stack,mask,poses,reconstruct", help="comma-separated subset of "
                    "stack, mask, poses, reconstruct")
    bt.add_argument("--force", action="store_true", help="redo tasks whose inputs have not changed")
    bt.add_argument("--no-report", action="store_true", help="do not write report/index.html")
    bt.add_argument("--json", action="store_true", help="print the summary as JSON")
    bt.set_defaults(func=cmd_batch)

    rp = sub.add_parser("report", help="write report/index.html: one self-contained page with contact sheets, "
                        "focus curves, cameras, metrics, a model preview and timings")
    rp.add_argument("project")
    rp.add_argument("--no-preview", action="store_true", help="skip the model preview picture")
    rp.add_argument("--json", action="store_true", help="print where the report went as JSON")
    rp.set_defaults(func=cmd_report)

    po = sub.add_parser("poses", help="camera poses from the scanner geometry: cameras/cameras.json, "
                        "cameras/cameras.sfm (Meshroom), cameras/colmap/ (COLMAP text model)")
    po.add_argument("project")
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

    ev = sub.add_parser("evaluate", help="score model/ and cameras/ of a synthetic project against ground_truth/; "
                        "writes model/evaluation.json")
    ev.add_argument("project")
    ev.add_argument("--json", action="store_true", help="print the scores as JSON")
    ev.set_defaults(func=cmd_evaluate)

    d = sub.add_parser("demo", help="render a simulated scan with ground truth into a project folder")
    d.add_argument("--out", default="demo_project")
    d.add_argument("--quick", action="store_true", help="a small scan that finishes in well under a minute")
    d.add_argument("--seed", type=int, default=None)
    d.add_argument("--scene", choices=["arthropod", "gauge_blocks"], default="arthropod")
    d.add_argument("--config", help="render this scan.yaml instead of the demo plan")
    d.add_argument("--workers", type=int, default=1, help="processes rendering the ground truth while scanning")
    d.add_argument("--overwrite", action="store_true", help="replace a scan already in --out")
    d.set_defaults(func=cmd_demo)
    return p


def _describe(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Every command's --help opens with what it does and writes where (its one-line help)."""
    for action in parser._subparsers._group_actions if parser._subparsers else []:
        for choice in action._choices_actions:
            sp = action.choices[choice.dest]
            sp.description = sp.description or choice.help
            _describe(sp)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = _describe(build_parser()).parse_args(argv)
    if getattr(args, "command", None) == "demo" and args.seed is None and not args.config:
        args.seed = 0
    try:
        return args.func(args)
    except (ConfigError, ProjectError, FileExistsError) as exc:
        return _err(str(exc))
    except RuntimeError as exc:  # hardware errors are one line naming the device
        from .hardware.cameras.base import CameraError
        from .hardware.scanner import ScannerError
        from .hardware.tic import TicError

        if isinstance(exc, (TicError, ScannerError, CameraError)):
            return _err(str(exc), EXIT_HARDWARE)
        raise
    except KeyboardInterrupt:
        console.print("interrupted; everything captured so far is on disk and listed in manifest.jsonl")
        return 130


if __name__ == "__main__":
    sys.exit(main())
