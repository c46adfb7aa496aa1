"""``scant export``: the project's model for other tools (GLB in metres, STL / PLY / OBJ in mm, a JSON
sidecar; ``--web``: a decimated, textured GLB for the web)."""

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
    if args.web_faces < 4:
        return _err(f"--web-faces {args.web_faces}: give a face budget of at least 4")
    if args.web_texture < 16:
        return _err(f"--web-texture {args.web_texture}: give at least 16 pixels")
    try:
        files = export_specimen(root, formats, Path(args.out) if args.out else None, web=args.web,
                                web_faces=args.web_faces, web_texture_px=args.web_texture)
    except (FileNotFoundError, ValueError) as exc:
        return _err(str(exc).splitlines()[0])
    for fmt, path in files.items():
        unit = EXPORT_UNITS.get(fmt, "")
        what = f"{unit}, " if unit else "sidecar, "
        console.print(f"wrote {path} ({what}{path.stat().st_size / 1e6:.2f} MB)", highlight=False, soft_wrap=True)
    _emit(args, {k: str(v) for k, v in files.items()})
    return 0


def add_parsers(sub) -> None:
    p = sub.add_parser("export", help="export the model for other tools: GLB (metres), STL, PLY, OBJ (mm) and a JSON "
                                      "sidecar, in PROJECT/export/ (or --out); --web adds a decimated web GLB")
    p.add_argument("project")
    p.add_argument("--format", default="glb,stl,ply,obj", help="comma-separated: glb, stl, ply, obj (default: all)")
    p.add_argument("--out", default=None, help="folder to write to (default: PROJECT/export)")
    p.add_argument("--web", action="store_true",
                   help="also specimen_web.glb: decimated, textured (JPEG) for Sketchfab, model-viewer, three.js")
    p.add_argument("--web-faces", type=int, default=100_000, help="the web version's face budget (default 100000)")
    p.add_argument("--web-texture", type=int, default=2048,
                   help="the web version's texture, longest side in pixels (default 2048)")
    p.add_argument("--json", action="store_true", help="the written files as one JSON line on stdout")
    p.set_defaults(func=cmd_export)
