"""``scant config``: validate, show, init and import-reference."""

from __future__ import annotations

from pathlib import Path

from rich.table import Table

from ..config import ScanConfig, dump_config, load_config, save_config
from .common import _err, console, out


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
    from ..reference_config import import_reference_config

    result = import_reference_config(args.file)
    path = Path(args.output)
    if path.exists() and not args.force:
        return _err(f"{path}: exists; pass --force to overwrite")
    save_config(result.config, path)
    for note in result.assumptions:
        console.print(f"[yellow]assumed:[/] {note}", highlight=False)
    for note in result.not_imported:
        console.print(f"[yellow]not imported:[/] {note}", highlight=False)
    cfg = result.config
    out.print(f"wrote {path}: X {cfg.scan.x.min_deg:g}..{cfg.scan.x.max_deg:g} deg step {cfg.scan.x.step_deg:g}, "
              f"Y {cfg.scan.y.min_deg:g}..{cfg.scan.y.max_deg:g} deg step {cfg.scan.y.step_deg:g}, "
              f"Z {cfg.scan.z.min_mm:g}..{cfg.scan.z.max_mm:g} mm step {cfg.scan.z.step_mm:g}", highlight=False)
    return 0


def add_parsers(sub) -> None:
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
