"""A report people look at: ``report/index.html``, one static, self-contained page per project.

Everything the page shows is in the one file (pictures as embedded JPEG/PNG,
charts as inline SVG), so it can be mailed, archived with the specimen, or
opened from a file share without a server. It reads only what the stages
wrote (the project folder is the contract): the stacks' records for the focus
curves and timings, the masks' records, the cameras as ``cameras/cameras.json``
holds them (never estimated again here; the refinement's "before" is the same
recorded positions under the prior correction), the model's records and, on
synthetic scans, the scores against the ground truth as ``scant evaluate`` wrote
them (``model/evaluation.json``): the report itself reads no ground truth.
"""

from __future__ import annotations

import base64
import html
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .project import ProjectPaths


@dataclass
class ReportResult:
    path: Path
    views: int
    sections: list[str]
    seconds: float


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


def _data_uri(img: np.ndarray, fmt: str = ".jpg", quality: int = 85) -> str:
    """An RGB (or grey) array as a data: URI."""
    arr = img[:, :, ::-1] if img.ndim == 3 else img
    params = [cv2.IMWRITE_JPEG_QUALITY, quality] if fmt == ".jpg" else []
    ok, buf = cv2.imencode(fmt, arr, params)
    if not ok:
        raise ValueError("could not encode a report picture")
    mime = "image/jpeg" if fmt == ".jpg" else "image/png"
    return f"data:{mime};base64," + base64.b64encode(buf.tobytes()).decode("ascii")


def _thumb(path: Path, width: int) -> np.ndarray | None:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR | cv2.IMREAD_ANYDEPTH)
    if img is None:
        return None
    if img.dtype == np.uint16:
        img = (img / 257).astype(np.uint8)
    h = max(1, round(img.shape[0] * width / img.shape[1]))
    return cv2.resize(img, (width, h), interpolation=cv2.INTER_AREA)[:, :, ::-1]


def contact_sheet(paths: list[Path], labels: list[str], width: int = 220, columns: int = 6) -> np.ndarray | None:
    """Thumbnails in a grid, each with its view name underneath."""
    thumbs = [(t, lb) for t, lb in ((_thumb(p, width), lb) for p, lb in zip(paths, labels)) if t is not None]
    if not thumbs:
        return None
    h = max(t.shape[0] for t, _ in thumbs) + 18
    rows = (len(thumbs) + columns - 1) // columns
    sheet = np.full((rows * h, min(columns, len(thumbs)) * width, 3), 255, np.uint8)
    for i, (t, lb) in enumerate(thumbs):
        r, c = divmod(i, columns)
        sheet[r * h:r * h + t.shape[0], c * width:c * width + t.shape[1]] = t
        cv2.putText(sheet, lb, (c * width + 4, r * h + h - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (40, 40, 40), 1,
                    cv2.LINE_AA)
    return sheet


def focus_curve_svg(record: dict, width: int = 260, height: int = 120) -> str:
    """Sharpness against Z for one stack: kept slices filled, dropped hollow, the threshold dashed."""
    z = np.asarray(record.get("slices_z_mm") or [], float)
    slices = record.get("slices") or []
    if len(z) != len(slices) or not len(z):
        return ""
    score = np.array([max(s.get("score") or 0.0, 1e-9) for s in slices])
    kept = [bool(s.get("kept")) for s in slices]
    thr = record.get("threshold")
    top = max(score.max(), thr or 0) * 1.1
    pad = 22

    def xy(zz, ss):
        x = pad + (zz - z.min()) / max(np.ptp(z), 1e-9) * (width - 2 * pad)
        y = height - pad - ss / top * (height - 2 * pad)
        return x, y

    pts = " ".join(f"{x:.1f},{y:.1f}" for x, y in (xy(a, b) for a, b in zip(z, score)))
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" class="curve">',
           f'<text x="4" y="12" class="t">{html.escape(record.get("view", ""))}</text>',
           f'<polyline points="{pts}" fill="none" stroke="#555" stroke-width="1"/>']
    if thr:
        _, ty = xy(z.min(), thr)
        out.append(f'<line x1="{pad}" x2="{width - pad}" y1="{ty:.1f}" y2="{ty:.1f}" stroke="#c33" '
                   'stroke-dasharray="3,3"/>')
    for a, b, k in zip(z, score, kept):
        x, y = xy(a, b)
        out.append(f'<circle cx="{x:.1f}" cy="{y:.1f}" r="3" fill="{"#2a7" if k else "white"}" stroke="#2a7"/>')
    out.append(f'<text x="{pad}" y="{height - 4}" class="t">Z {z.min():.1f}</text>')
    out.append(f'<text x="{width - pad - 40}" y="{height - 4}" class="t">{z.max():.1f} mm</text>')
    out.append("</svg>")
    return "".join(out)


def cameras_svg(before: dict[str, np.ndarray], after: dict[str, np.ndarray] | None, size: int = 420) -> str:
    """Camera centres seen obliquely: the scan's (grey) and, when refined, the refined ones (green)."""
    pts = np.array(list(before.values()))
    if not len(pts):
        return ""
    yaw, pitch = np.radians(35), np.radians(25)
    Rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    Rx = np.array([[1, 0, 0], [0, np.cos(pitch), -np.sin(pitch)], [0, np.sin(pitch), np.cos(pitch)]])
    P = Rx @ Rz
    everything = np.vstack([pts] + ([np.array(list(after.values()))] if after else []))
    proj = everything @ P.T
    scale = (size / 2 - 20) / max(np.abs(proj[:, [0, 2]]).max(), 1e-9)

    def xy(p):
        q = P @ p
        return size / 2 + q[0] * scale, size / 2 - q[2] * scale

    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{size}" height="{size}" class="cams">']
    ox, oy = xy(np.zeros(3))
    for axis, col in ((np.array([1.0, 0, 0]), "#c33"), (np.array([0, 1.0, 0]), "#3a3"), (np.array([0, 0, 1.0]), "#33c")):
        x, y = xy(axis * 0.25 * np.abs(pts).max())
        out.append(f'<line x1="{ox:.1f}" y1="{oy:.1f}" x2="{x:.1f}" y2="{y:.1f}" stroke="{col}"/>')
    for p in before.values():
        x, y = xy(p)
        out.append(f'<circle cx="{x:.1f}" cy="{y:.1f}" r="4" fill="none" stroke="#888"/>')
    for p in (after or {}).values():
        x, y = xy(p)
        out.append(f'<circle cx="{x:.1f}" cy="{y:.1f}" r="2" fill="#2a7"/>')
    out.append("</svg>")
    return "".join(out)


def _table(rows: list[tuple], head: tuple | None = None) -> str:
    out = ["<table>"]
    if head:
        out.append("<tr>" + "".join(f"<th>{html.escape(str(h))}</th>" for h in head) + "</tr>")
    for r in rows:
        out.append("<tr>" + "".join(f"<td>{html.escape(_fmt(c))}</td>" for c in r) + "</tr>")
    out.append("</table>")
    return "".join(out)


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _timings(paths: ProjectPaths, stacks: list[dict], masks: list[dict]) -> list[tuple]:
    rows = []
    s = [r.get("timings_s", {}).get("total") for r in stacks if isinstance(r.get("timings_s"), dict)]
    if s:
        rows.append(("stacking", f"{sum(s):.1f} s", f"{len(s)} views, {np.mean(s):.2f} s each"))
    m = [r.get("timings_s", {}).get("total") for r in masks if isinstance(r.get("timings_s"), dict)]
    if m:
        rows.append(("masking", f"{sum(m):.1f} s", f"{len(m)} views, {np.mean(m):.2f} s each"))
    ref = _read_json(paths.refinement_json)
    if ref and isinstance(ref.get("seconds"), dict) and ref["seconds"]:
        t = ref["seconds"]
        rows.append(("pose refinement", f"{t.get('total', sum(t.values())):.1f} s",
                     ", ".join(f"{k} {v:.0f} s" for k, v in t.items() if k != "total")))
    rec = _read_json(paths.reconstruction_json)
    if rec and rec.get("timings_s"):
        t = rec["timings_s"]
        total = t.get("total", sum(v for v in t.values() if isinstance(v, (int, float))))
        rows.append(("reconstruction", f"{total:.1f} s",
                     ", ".join(f"{k} {v:.0f} s" for k, v in t.items() if k != "total" and isinstance(v, (int, float)))))
    return rows


def _model_preview(paths: ProjectPaths, width: int = 640) -> np.ndarray | None:
    """The textured model from an oblique camera, by the project's own ray-cast renderer."""
    model = paths.model_file("obj")
    if not model.exists():
        return None
    import trimesh

    from .geometry import PinholeCamera
    from .reconstruct.preview import render_mesh

    m = trimesh.load(model, process=False, force="mesh")
    v = np.asarray(m.vertices)
    centre, radius = (v.min(0) + v.max(0)) / 2, np.linalg.norm(np.ptp(v, axis=0)) / 2
    d = np.array([np.cos(np.radians(30)) * np.cos(np.radians(35)), np.cos(np.radians(30)) * np.sin(np.radians(35)),
                  np.sin(np.radians(30))])
    C = centre + d * radius * 4.0
    z = (centre - C) / np.linalg.norm(centre - C)
    x = np.cross(z, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    h = width * 3 // 4
    f = width / 2 / np.tan(np.arcsin(1 / 4.0)) * 0.9
    cam = PinholeCamera(K=np.array([[f, 0, width / 2], [0, f, h / 2], [0, 0, 1.0]]), R=R, t=-R @ C, width=width,
                        height=h)
    uv = getattr(m.visual, "uv", None)
    tex = None
    png = paths.model_file("png")
    if uv is not None and png.exists():
        tex = cv2.imread(str(png), cv2.IMREAD_COLOR)[:, :, ::-1]
    return render_mesh(v, np.asarray(m.faces), cam, uv=uv if tex is not None else None, texture=tex)


def _prior_centres(cfg, cams: dict, prior: dict) -> dict[str, np.ndarray]:
    """Camera centres before refinement: the recorded positions cameras.json lists, under the prior
    correction (the scanner model of ``poses.camera_for_position``; nothing is estimated again)."""
    from .poses import CalibrationCorrection, camera_for_position

    corr = CalibrationCorrection(**prior)
    out = {}
    for v in cams["views"]:
        pos = v["position"]
        cam = camera_for_position(cfg, pos["x_deg"], pos["y_deg"], pos["z_mm"], corr, (v["width"], v["height"]))
        out[v["view"]] = cam.center
    return out


CSS = """body{font-family:system-ui,sans-serif;margin:24px;color:#222;max-width:1400px}
h1{font-size:22px}h2{font-size:17px;margin-top:28px;border-bottom:1px solid #ddd}
table{border-collapse:collapse;margin:8px 0}td,th{border:1px solid #ddd;padding:3px 8px;font-size:13px;text-align:left}
img{max-width:100%}.curves svg{margin:2px;border:1px solid #eee}.t{font-size:10px;fill:#444}
.note{color:#666;font-size:13px}"""


def write_report(root: Path, preview: bool = True) -> ReportResult:
    """Write ``report/index.html`` for a project; returns where and what it holds."""
    t0 = time.perf_counter()
    paths = ProjectPaths(Path(root))
    if not paths.config.exists():
        raise FileNotFoundError(f"{paths.config}: not a scan project (no scan.yaml)")
    from .config import load_config

    cfg = load_config(paths.config)
    views = sorted({p.stem for p in paths.edof_images()})
    stacks = [r for r in (_read_json(paths.edof_record(v)) for v in views) if r]
    masks = [r for r in (_read_json(paths.mask_record(v)) for v in views) if r]
    sections, body = [], []
    body.append(f"<h1>{html.escape(cfg.project_name)}</h1>")
    body.append(f'<p class="note">{html.escape(str(paths.root))} · {len(cfg.views())} views × '
                f"{len(cfg.slices())} slices planned · {len(views)} stacked · report written "
                f"{time.strftime('%Y-%m-%d %H:%M')}</p>")

    sheet = contact_sheet([paths.edof_image(v) for v in views], views)
    if sheet is not None:
        sections.append("edof")
        body.append("<h2>EDOF images</h2>" + f'<img alt="EDOF contact sheet" src="{_data_uri(sheet)}">')
    mviews = [v for v in views if paths.mask(v).exists()]
    msheet = contact_sheet([paths.cutout_jpg(v) if paths.cutout_jpg(v).exists() else paths.mask(v) for v in mviews],
                           mviews)
    if msheet is not None:
        sections.append("masks")
        body.append("<h2>Masks (cut-outs on black)</h2>" + f'<img alt="mask contact sheet" src="{_data_uri(msheet)}">')
        warn = [(m["view"], "; ".join(m["warnings"])) for m in masks if m.get("warnings")]
        if warn:
            body.append(_table(warn, ("view", "warning")))
    curves = [c for c in (focus_curve_svg(r) for r in stacks) if c]
    if curves:
        sections.append("focus")
        kept = sum(sum(1 for s in r.get("slices", []) if s.get("kept")) for r in stacks)
        total = sum(len(r.get("slices", [])) for r in stacks)
        body.append("<h2>Focus curves</h2>"
                    f'<p class="note">sharpness (variance of the Laplacian) against Z per view; filled: kept, '
                    f"hollow: dropped, dashed: the stack's threshold. {kept} of {total} slices kept.</p>"
                    f'<div class="curves">{"".join(curves)}</div>')
    cams = _read_json(paths.cameras_json)
    if cams:
        sections.append("cameras")
        after = {v["view"]: np.asarray(v["center"], float) for v in cams["views"]}
        ref = _read_json(paths.refinement_json)
        before = after
        if ref and ref.get("prior"):
            try:
                before = _prior_centres(cfg, cams, ref["prior"])
            except Exception:  # noqa: BLE001 - a report shows what it can
                before = after
        svg = cameras_svg(before, after if before is not after else None)
        rows = [("views", len(after)), ("correction", json.dumps(cams.get("correction", {})))]
        if ref:
            rows += [("refined: reprojection before, px", ref.get("reprojection_before_px")),
                     ("refined: reprojection after, px", ref.get("reprojection_after_px")),
                     ("refined: X offset, deg", ref.get("correction", {}).get("x_offset_deg")),
                     ("refined: distance scale", ref.get("correction", {}).get("distance_scale"))]
            svg += '<p class="note">grey rings: cameras from the prior calibration; green dots: refined.</p>'
        body.append("<h2>Cameras</h2>" + svg + _table(rows))
    else:
        body.append("<h2>Cameras</h2>" + f'<p class="note">no {html.escape(paths.relative(paths.cameras_json))} '
                    "(or not readable): run <code>scant poses</code> to write the cameras.</p>")
    ev = _read_json(paths.evaluation_json)
    # Scores against the ground truth are `scant evaluate`'s (model/evaluation.json); the report reads no truth.
    if ev and ev.get("masks"):
        sections.append("masking metrics")
        m = ev["masks"]
        body.append("<h2>Masks against the ground truth</h2>" + _table(
            [("views", m.get("views")), ("IoU mean", m.get("iou_mean")), ("IoU worst", m.get("iou_worst"))]))
    if ev and ev.get("mesh"):
        sections.append("reconstruction metrics")
        m = ev["mesh"]
        rows = [(k.replace("_", " "), m[k]) for k in ("tau_mm", "f_score", "accuracy_mm", "completeness_mm",
                                                      "chamfer_mm", "volume_error", "area_error") if k in m]
        thin = m.get("thin_completeness") or {}
        if thin:
            rows.append(("thin parts complete (worst)", min(thin.values())))
        apps = m.get("appendages") or {}
        if apps:
            rows.append(("legs, antennae one piece with the body",
                         f"{sum(a['connected'] for a in apps.values())} of {len(apps)}"))
            rows += [(f"{k}: connected / length error / reach",
                      f"{'yes' if a['connected'] else 'no'} / {a['length_error']:+.1%} / {a['reach']:.0%}")
                     for k, a in apps.items()]
        tex = ev.get("texture") or {}
        if tex.get("colour_error_mean") is not None:
            rows.append(("texture colour error against the true all-in-focus images (mean / median, of 255)",
                         f"{tex['colour_error_mean']:.1f} / {tex['colour_error_median']:.1f}"))
        body.append("<h2>Model against the ground truth</h2>" + _table(rows))
        if ev.get("cameras"):
            body.append(_table(sorted(ev["cameras"].items()), ("camera error", "value")))
    if preview:
        img = _model_preview(paths)
        if img is not None:
            sections.append("model")
            body.append("<h2>Model</h2>" + f'<img alt="model preview" src="{_data_uri(img)}">')
    times = _timings(paths, stacks, masks)
    if times:
        sections.append("timings")
        body.append("<h2>Time per stage</h2>" + _table(times, ("stage", "time", "detail")))
    # On load the page notes how many of its pictures decoded (a check for archives and tests).
    check = ("<script>addEventListener('load',()=>{const i=[...document.images];"
             "document.body.dataset.images=i.length;"
             "document.body.dataset.broken=i.filter(x=>!(x.complete&&x.naturalWidth>0)).length;});</script>")
    page = (f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(cfg.project_name)} · scant"
            f"</title><style>{CSS}</style></head><body>{''.join(body)}{check}</body></html>")
    out = paths.report_html
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(".index.html.partial")
    tmp.write_text(page, encoding="utf-8")
    os.replace(tmp, out)
    return ReportResult(out, len(views), sections, time.perf_counter() - t0)
