"""The ``scant`` command."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from .config import ConfigError, ScanConfig, dump_config, load_config, save_config
from .project import ProjectError

console = Console(stderr=True)
out = Console()


def _err(msg: str) -> int:
    for line in str(msg).splitlines():
        console.print(f"[bold red]error:[/] {line}", highlight=False, soft_wrap=True)
    return 2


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
    return ScanConfig.model_validate(cfg.model_dump())


def cmd_demo(args) -> int:
    from .synthetic.scan import render_synthetic_scan

    cfg = load_config(args.config) if args.config else demo_config(args.quick, args.seed, args.scene)
    if args.config and args.seed is not None:
        cfg.simulation.seed = args.seed
    out_dir = Path(args.out)
    n = len(cfg.views())
    console.print(f"rendering a simulated scan of a {cfg.simulation.scene.replace('_', ' ')} "
                  f"({n} views x {len(cfg.slices())} slices, {cfg.camera.width_px} x {cfg.camera.height_px}) "
                  f"into {out_dir}", highlight=False)
    with Progress(TextColumn("[progress.description]{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), TimeRemainingColumn(), console=console, transient=False) as bar:
        task = bar.add_task("views", total=n)

        def progress(done, total, view):
            bar.update(task, completed=done, description=f"view {view}")

        result = render_synthetic_scan(cfg, out_dir, workers=args.workers, progress=progress,
                                       overwrite=args.overwrite)
    t = Table(title=f"wrote {result.root} in {result.seconds:.1f} s")
    t.add_column("what")
    t.add_column("count", justify="right")
    t.add_column("where")
    where = {"raw images": "raw/<view>/<slice>.tif", "ground-truth EDOF images": "ground_truth/edof/",
             "ground-truth masks": "ground_truth/masks/", "depth maps": "ground_truth/depth/",
             "meshes": "ground_truth/specimen.ply", "specimen record": "ground_truth/specimen.json"}
    for k, v in result.written.items():
        t.add_row(k, str(v), where.get(k, ""))
    t.add_row("manifest", str(result.captures), "manifest.jsonl")
    t.add_row("config", "1", "scan.yaml")
    t.add_row("cameras", str(len(result.views)), "ground_truth/cameras.json")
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

    d = sub.add_parser("demo", help="render a simulated scan with ground truth into a project folder")
    d.add_argument("--out", default="demo_project")
    d.add_argument("--quick", action="store_true", help="a small scan that finishes in well under a minute")
    d.add_argument("--seed", type=int, default=None)
    d.add_argument("--scene", choices=["arthropod", "gauge_blocks"], default="arthropod")
    d.add_argument("--config", help="render this scan.yaml instead of the demo plan")
    d.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    d.add_argument("--overwrite", action="store_true", help="replace a scan already in --out")
    d.set_defaults(func=cmd_demo)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if getattr(args, "command", None) == "demo" and args.seed is None and not args.config:
        args.seed = 0
    try:
        return args.func(args)
    except (ConfigError, ProjectError, FileExistsError) as exc:
        return _err(str(exc))
    except KeyboardInterrupt:
        console.print("interrupted; everything captured so far is on disk and listed in manifest.jsonl")
        return 130


if __name__ == "__main__":
    sys.exit(main())
