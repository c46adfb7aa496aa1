"""``scant synth-data``: labelled training images of rigged specimens (COCO, YOLO, DeepLabCut)."""

from __future__ import annotations

from pathlib import Path

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from .common import EXIT_PROCESSING, _emit, _err, console


def cmd_synth_data(args) -> int:
    from ..synthdata.generate import SynthError, SynthOptions, generate, model_files, parse_size
    from ..synthdata.labels import LabelError

    try:
        width, height = parse_size(args.size)
        opts = SynthOptions(n=args.n, out=Path(args.out), width=width, height=height, seed=args.seed,
                            formats=tuple(f.strip() for f in args.formats.split(",") if f.strip()),
                            engine=args.engine, samples=args.samples, backgrounds=args.backgrounds,
                            workers=args.workers, scheduler=args.scheduler, per_task=args.per_task,
                            threads=args.threads, image_format=args.image_format,
                            max_individuals=args.max_individuals, pose_mode=args.pose, mesh=args.mesh,
                            camera_shake=args.camera_shake, animal_motion=args.animal_motion,
                            passes=tuple(x.strip() for x in args.passes.split(",") if x.strip()))
        opts.check()  # bad options and models fail in one line before the progress bar starts
        for m in args.models:
            model_files(Path(m), opts.mesh)
        with Progress(TextColumn("[progress.description]{task.description}"), BarColumn(), MofNCompleteColumn(),
                      TimeElapsedColumn(), TimeRemainingColumn(), console=console) as bar:
            task = bar.add_task("synth-data", total=None)

            def progress(done, total, what):
                bar.update(task, total=total, completed=done, description=what)

            result = generate([Path(m) for m in args.models], opts, progress=progress)
    except (SynthError, LabelError) as exc:
        return _err(str(exc))
    for err in result.failed.values():
        console.print(f"[yellow]failed:[/] {err.splitlines()[-1] if err else ''}", highlight=False)
    s = result.summary()
    if args.json:
        _emit(args, s)
    else:
        console.print(f"{s['rendered']} samples rendered, {s['skipped']} already done, {len(result.failed)} tasks "
                      f"failed, {s['bytes_per_sample'] / 1e3:.0f} KB a sample, in {s['seconds']:.1f} s; "
                      f"contact sheet: {result.out / 'report' / 'contact_sheet.jpg'}", highlight=False)
    return EXIT_PROCESSING if result.failed else 0


def add_parsers(sub) -> None:
    sd = sub.add_parser("synth-data", help="render labelled training images of rigged specimens (random poses, "
                        "individuals, scenes, lights and cameras) on a Dask cluster; writes OUT/samples/, "
                        "OUT/coco/, OUT/yolo/, OUT/dlc/ and OUT/report/contact_sheet.jpg")
    sd.add_argument("models", nargs="+", metavar="MODEL", help="rigged specimens: a project folder with "
                    "ground_truth/specimen.json, or a .blend with a mesh bound to an armature")
    sd.add_argument("--n", type=int, default=100, help="samples to render (default 100)")
    sd.add_argument("--out", required=True, help="output folder (rerunning into it renders only what is missing)")
    sd.add_argument("--formats", default="coco,yolo,dlc", help="comma-separated subset of coco, yolo, dlc")
    sd.add_argument("--size", default="1024x1024", help="image size WIDTHxHEIGHT (default 1024x1024)")
    sd.add_argument("--seed", type=int, default=0, help="data-set seed: the same seed gives the same samples")
    sd.add_argument("--engine", choices=("eevee", "cycles"), default="cycles",
                    help="renderer for the pictures (the masks always come from a flat Cycles pass)")
    sd.add_argument("--samples", type=int, default=None, help="render samples per pixel (default: 8 with "
                    "Cycles, 1 with EEVEE)")
    sd.add_argument("--backgrounds", type=Path, help="folder of ground images (.jpg, .png) and HDRIs (.hdr, .exr) "
                    "drawn from for three samples in four")
    sd.add_argument("--workers", type=int, default=1, help="worker processes of the local cluster (default 1: "
                    "one Blender process already uses every core)")
    sd.add_argument("--scheduler", help="tcp://HOST:PORT of a running Dask scheduler (default: a local cluster)")
    sd.add_argument("--per-task", type=int, default=8, help="samples per Blender process (default 8)")
    sd.add_argument("--threads", type=int, default=0, help="render threads per process (default 0: all cores)")
    sd.add_argument("--image-format", choices=("jpg", "png"), default="jpg", help="picture format (default jpg)")
    sd.add_argument("--max-individuals", type=int, default=3, help="individuals per image, 1 to this (default 3)")
    sd.add_argument("--pose", choices=("mixed", "random", "symmetric", "gait"), default="mixed",
                    help="pose mode (default mixed: one of the others per individual)")
    sd.add_argument("--camera-shake", type=float, default=0.2, help="probability of camera shake (motion "
                    "blur) in a sample (default 0.2)")
    sd.add_argument("--animal-motion", type=float, default=0.15, help="probability that an individual moves "
                    "while the shutter is open (motion blur; labels at the shutter's middle; default 0.15)")
    sd.add_argument("--mesh", choices=("model", "truth"), default="model", help="for project folders: the "
                    "reconstructed model/specimen.obj where there is one (default), or the ground-truth mesh")
    sd.add_argument("--passes", default="", help="extra exact passes, comma-separated: depth (camera-frame z, mm), "
                    "normal (world-space); 32/16-bit EXR beside each picture")
    sd.add_argument("--json", action="store_true", help="print the summary as JSON")
    sd.set_defaults(func=cmd_synth_data)
