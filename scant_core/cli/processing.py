"""Image processing commands: ``scant stack``, ``mask`` and ``process``."""

from __future__ import annotations

import json
from pathlib import Path

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from ..config import ConfigError
from ..project import ProjectError, write_image
from .common import EXIT_PROCESSING, _emit, _err, _write_report, console


def cmd_stack(args) -> int:
    from ..project import write_json
    from ..stacking import StackingError, StackOptions, focus_stack

    opts = StackOptions(drop_blurred=not args.keep_all, sharpness_threshold=args.threshold, align=not args.no_align,
                        reference=args.reference, motion=args.motion)
    try:
        result = focus_stack([Path(p) for p in args.images], opts)
    except StackingError as exc:
        return _err(str(exc))
    edof = result.edof
    from ..project import EIGHT_BIT_SUFFIXES
    from ..rawimage import is_raw, to_display8

    if Path(args.output).suffix.lower() in EIGHT_BIT_SUFFIXES and all(is_raw(p) for p in args.images):
        edof = to_display8(edof)  # RAW slices are linear: a JPEG is for viewing, so sRGB's curve
    write_image(Path(args.output), edof)
    if args.depth_map:
        write_image(Path(args.depth_map), result.depth)
    if args.record:
        write_json(Path(args.record), result.record())
    for s in result.slices:
        if not s.kept:
            console.print(f"[yellow]not used:[/] {s.source}: {s.reason}", highlight=False)
    if result.motion and result.motion.get("chosen_by") == "auto":
        console.print(f"motion: {result.motion['reason']}", highlight=False)
    note = " (passed through: fewer than two usable slices)" if result.passed_through else ""
    console.print(f"wrote {args.output}: {len(result.kept)} of {len(result.slices)} slices fused in "
                  f"{result.timings['total']:.1f} s{note}", highlight=False)
    _emit(args, {"output": args.output, "kept": len(result.kept), "slices": len(result.slices),
                 "passed_through": result.passed_through, "seconds": result.timings["total"]})
    return 0


def cmd_mask(args) -> int:
    from ..masking import MaskOptions, mask_image, write_cutouts
    from ..project import read_image

    try:
        image = read_image(Path(args.image))
    except ProjectError as exc:
        return _err(str(exc))
    if not 0 < args.gamma <= 3:
        return _err(f"--gamma {args.gamma}: the camera's tone curve (encoded = linear ** gamma) must be in (0, 3]; "
                    "1 for linear or RAW-derived images, about 0.45 for sRGB JPEGs")
    opts = MaskOptions(threshold=args.threshold, work_px=args.work_px, background=args.background,
                       gamma=args.gamma)
    if args.structured_model:
        opts.detector, opts.structured_model = "structured", args.structured_model
    try:
        result = mask_image(image, opts)
    except (ValueError, FileNotFoundError) as exc:
        return _err(f"{args.image}: {exc}")
    write_image(Path(args.output), result.mask)
    if result.membrane is not None:  # the transparent membrane's own label, beside the mask
        write_image(Path(args.output).with_suffix(".membrane.png"), result.membrane)
    if result.silhouette is not None:  # the superset for a visual hull, beside the mask
        write_image(Path(args.output).with_suffix(".silhouette.png"), result.silhouette)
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
    from ..pipeline import process_project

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
    masked = f"{len(summary.masked)} masked and tagged (masks/, cutouts/)" if summary.tagged == summary.masked \
        else f"{len(summary.masked)} masked (masks/, cutouts/), {len(summary.tagged)} tagged (EXIF)"
    console.print(f"{len(summary.stacked)} views stacked (edof/), {masked}, {len(summary.skipped)} already done, "
                  f"{len(summary.failed)} not processed", highlight=False)
    if not args.no_report:
        _write_report(root)
    if getattr(args, "json", False):
        print(json.dumps({"stacked": summary.stacked, "masked": summary.masked, "tagged": summary.tagged,
                          "skipped": summary.skipped, "failed": summary.failed, "warnings": summary.warnings}))
    return EXIT_PROCESSING if summary.failed else 0


def add_parsers(sub) -> None:
    st = sub.add_parser("stack", help="fuse a focus stack (images in Z order) into one EDOF image")
    st.add_argument("images", nargs="+", help="the slices: JPEG, PNG, 8/16-bit TIFF, or camera RAW (CR2, NEF, ARW, "
                    "DNG, ...: decoded linear 16-bit with rawpy)")
    st.add_argument("--output", "-o", required=True, help="the EDOF image: a TIFF or PNG keeps 16 bits (linear for "
                    "RAW slices); a JPEG is 8-bit, sRGB for RAW slices")
    st.add_argument("--depth-map", help="write the source-slice index per pixel here (PNG)")
    st.add_argument("--record", help="write the per-stack record (JSON) here")
    st.add_argument("--threshold", type=float, help="sharpness threshold (default: automatic)")
    st.add_argument("--keep-all", action="store_true", help="do not drop blurred slices")
    st.add_argument("--no-align", action="store_true")
    st.add_argument("--reference", type=int, help="index of the slice whose frame the output is in")
    st.add_argument("--motion", choices=("auto", "rail", "lens"), default="auto",
                    help="how focus moved between slices: rail = camera or specimen moved along the axis "
                         "(this scanner's slider, macro rails), lens = the focus ring turned; auto (default) = "
                         "chosen from the stack (the record's 'motion' says which and why)")
    st.add_argument("--json", action="store_true", help="print the result as one JSON line")
    st.set_defaults(func=cmd_stack)
    mk = sub.add_parser("mask", help="remove the background of one image: a mask, optionally an RGBA cut-out")
    mk.add_argument("image")
    mk.add_argument("--output", "-o", required=True, help="mask PNG (white = specimen)")
    mk.add_argument("--cutout", help="RGBA PNG with the mask as alpha")
    mk.add_argument("--jpeg", action="store_true", help="also a black-background JPEG next to the cut-out")
    mk.add_argument("--threshold", type=float, help="relative distance from the dome (default: automatic)")
    mk.add_argument("--work-px", type=int, default=1280, help="long side at which the outline is traced")
    mk.add_argument("--background", choices=("auto", "dome", "chroma"), default="auto",
                    help="dome (the illumination dome), chroma (a green or blue screen: shadows stay background), "
                    "or auto: chroma when the background is saturated (default)")
    mk.add_argument("--gamma", type=float, default=1.0,
                    help="the camera's tone curve, encoded = linear ** gamma (scan.yaml camera.gamma; about 0.45 for "
                    "sRGB JPEGs): the outline is placed by coverage in linear light (default 1: as encoded)")
    mk.add_argument("--structured-model", help="use OpenCV's structured-edge detector with this model file")
    mk.add_argument("--json", action="store_true", help="print the result as one JSON line")
    mk.set_defaults(func=cmd_mask)

    pr = sub.add_parser("process", help="run the processing stages on a project: stacking (edof/), masks and "
                        "cut-outs, then the camera's EXIF in the EDOF images and cut-outs")
    pr.add_argument("project")
    pr.add_argument("--force", action="store_true", help="redo views that are already done")
    pr.add_argument("--no-report", action="store_true", help="do not write report/index.html at the end")
    pr.add_argument("--json", action="store_true", help="print what was done as JSON")
    pr.set_defaults(func=cmd_process)
