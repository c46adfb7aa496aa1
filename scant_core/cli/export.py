"""``scant export``: the project's model for other tools (GLB in metres, STL / PLY / OBJ in mm, a JSON sidecar)."""

from __future__ import annotations

from pathlib import Path

from .common import _emit, _err, console


def cmd_export(args) -> int:
    from ..meshio import EXPORT_FORMATS, EXPORT_UNITS, export_specimen
    from ..project import ProjectPaths

    root = Path(args.project)
    if not ProjectPaths(root).config.exists():
        return _err(f"{root}: not a scan project (no scan.yaml); pass the project folder")
    formats = [f.strip().lower() for f in args.format.split(",") if f.strip()]
    bad = [f for f in formats if f not in EXPORT_FORMATS]
    if bad or not formats:
        return _err(f"--format {args.format!r}: choose from {','.join(EXPORT_FORMATS)}")
    try:
        files = export_specimen(root, formats, Path(args.out) if args.out else None)
    except FileNotFoundError as exc:
        return _err(str(exc))
    for fmt, path in files.items():
        unit = EXPORT_UNITS.get(fmt, "")
        console.print(f"wrote {path}" + (f" ({unit})" if unit else " (sidecar)"), highlight=False)
    _emit(args, {k: str(v) for k, v in files.items()})
    return 0


def add_parsers(sub) -> None:
    p = sub.add_parser("export", help="export the model for other tools: GLB (metres), STL, PLY, OBJ (mm) and a JSON "
                                      "sidecar, in PROJECT/export/ (or --out)")
    p.add_argument("project")
    p.add_argument("--format", default="glb,stl,ply,obj", help="comma-separated: glb, stl, ply, obj (default: all)")
    p.add_argument("--out", default=None, help="folder to write to (default: PROJECT/export)")
    p.add_argument("--json", action="store_true", help="the written files as one JSON line on stdout")
    p.set_defaults(func=cmd_export)
