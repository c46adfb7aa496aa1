"""Measurements on a specimen mesh: distance, area, volume, plane fits, gauge-block step heights, CSV export.

The gauge-block measurement follows the reference scanner's validation (its
paper's Table 5): the tread tops are fitted with parallel planes, and a step's
height is the distance between neighbouring planes; the table gives each
step's nominal height, the mean and standard deviation of the upper tread's
point distances from the lower plane, and the relative error.
"""

from __future__ import annotations

import csv
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np


def surface_area(vertices: np.ndarray, faces: np.ndarray) -> float:
    v = np.asarray(vertices, float)[np.asarray(faces)]
    return float(0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1).sum())


def enclosed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Volume enclosed by a closed, consistently oriented mesh (divergence theorem)."""
    v = np.asarray(vertices, float)[np.asarray(faces)]
    return float(abs(np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum()) / 6.0)


def fit_plane(points: np.ndarray, facing: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Total least-squares plane through the points: their centroid and the plane's unit normal.

    The normal points towards the point ``facing`` (a camera centre) when it
    is given, otherwise towards +Z where it can.
    """
    p = np.asarray(points, float)
    c = p.mean(axis=0)
    n = np.linalg.svd(p - c, full_matrices=False)[2][-1]
    if facing is None:
        if n[2] < 0:
            n = -n
    elif not n @ (np.asarray(facing, float) - c) > 0:
        n = -n
    return c, n


def plane_fit(points: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Total least-squares plane: unit normal (pointing +Z where it can), offset d (n.x = d), RMS."""
    p = np.asarray(points, float)
    c, n = fit_plane(p)
    d = float(n @ c)
    return n, d, float(np.sqrt(np.mean((p @ n - d) ** 2)))


@dataclass
class GaugeRegion:
    """Where one tread's top face is: a footprint in x, y and its expected height (mm)."""

    name: str
    lo: tuple[float, float]
    hi: tuple[float, float]
    height: float


@dataclass
class StepMeasurement:
    step: int
    nominal_mm: float
    mean_mm: float | None
    std_mm: float | None
    relative_error: float | None
    points: int
    plane_rms_mm: float | None = None

    @property
    def error_um(self) -> float | None:
        return None if self.mean_mm is None else 1000.0 * (self.mean_mm - self.nominal_mm)


def gauge_regions_from_truth(vertices, faces, labels, label_names, margin_mm: float = 0.3) -> list[GaugeRegion]:
    """Tread footprints of the synthetic gauge scene (labels ``tread_0``, ``tread_1``, ...)."""
    out = []
    labels = np.asarray(labels)
    i = 0
    while f"tread_{i}" in label_names:
        tv = np.asarray(vertices)[np.asarray(faces)[labels == label_names.index(f"tread_{i}")]].reshape(-1, 3)
        lo, hi = tv.min(0) + margin_mm, tv.max(0) - margin_mm
        out.append(GaugeRegion(f"tread_{i}", (float(lo[0]), float(lo[1])), (float(hi[0]), float(hi[1])),
                               float(tv[:, 2].mean())))
        i += 1
    return out


def region_points(vertices: np.ndarray, normals: np.ndarray, region: GaugeRegion, band_mm: float = 0.5) -> np.ndarray:
    """Surface points over a footprint, facing up, within ``band_mm`` of its expected height."""
    v = np.asarray(vertices, float)
    sel = (np.asarray(normals)[:, 2] > 0.9) & np.all((v[:, :2] >= region.lo) & (v[:, :2] <= region.hi), axis=1)
    sel &= np.abs(v[:, 2] - region.height) < band_mm
    return v[sel]


def measure_steps(tops: list[np.ndarray], nominal_mm: list[float], min_points: int = 20,
                  parallel: bool = True, trim_sigma: float = 2.5) -> list[StepMeasurement]:
    """Step heights between successive top faces (top i+1 above top i).

    ``parallel`` (the default) fits all tops at once with one shared normal
    and an offset each, as step-height metrology does (two or more parallel
    planes; ISO 5436-1 fits parallel lines): a tread 1.4 mm across fixes its
    own tilt poorly, and a tilted fit extrapolated to the next tread turns a
    little surface error near a riser into a step error several times
    larger. Points farther than ``trim_sigma`` robust standard deviations
    from their plane are left out (a rounded edge, a speck), over a few
    rounds. Otherwise each step is the distance of the upper tread's points
    from the plane fitted to the lower tread alone.
    """
    if len(tops) != len(nominal_mm) + 1:
        raise ValueError(f"{len(nominal_mm)} nominal steps need {len(nominal_mm) + 1} top faces, got {len(tops)}")
    ok = [len(t) >= min_points for t in tops]
    if not parallel or sum(ok) < 2:
        rows = []
        for i, nominal in enumerate(nominal_mm):
            ref, top = tops[i], tops[i + 1]
            if not (ok[i] and ok[i + 1]):
                rows.append(StepMeasurement(i + 1, nominal, None, None, None, min(len(ref), len(top))))
                continue
            n, d, rms = plane_fit(ref)
            h = top @ n - d
            mean = float(h.mean())
            rows.append(StepMeasurement(i + 1, float(nominal), mean, float(h.std(ddof=1)), mean / nominal - 1.0,
                                        len(top), rms))
        return rows
    use = [i for i in range(len(tops)) if ok[i]]
    pts = np.vstack([tops[i] for i in use])
    which = np.concatenate([np.full(len(tops[i]), k) for k, i in enumerate(use)])
    centre = pts.mean(axis=0)
    A = np.zeros((len(pts), 2 + len(use)))
    A[:, :2] = pts[:, :2] - centre[:2]
    A[np.arange(len(pts)), 2 + which] = 1.0
    z = pts[:, 2]
    keep = np.ones(len(z), bool)
    for _ in range(5):
        coef, *_ = np.linalg.lstsq(A[keep], z[keep], rcond=None)
        resid = z - A @ coef
        sigma = max(1.4826 * float(np.median(np.abs(resid[keep]))), 1e-6)  # 1 nm: exact data stays in
        new = np.abs(resid) < trim_sigma * sigma
        if (new == keep).all():
            break
        keep = new
    n = np.array([-coef[0], -coef[1], 1.0])
    cos = 1.0 / np.linalg.norm(n)  # z offsets to distances between the parallel planes
    offset = {i: coef[2 + k] for k, i in enumerate(use)}
    rows = []
    for i, nominal in enumerate(nominal_mm):
        if i not in offset or i + 1 not in offset:
            rows.append(StepMeasurement(i + 1, float(nominal), None, None, None, min(len(tops[i]), len(tops[i + 1]))))
            continue
        k = use.index(i + 1)
        sel = keep & (which == k)
        # Each upper-tread point's distance from the lower plane: the mean is the step, the spread its std.
        h = (resid[sel] + (offset[i + 1] - offset[i])) * cos
        mean = float((offset[i + 1] - offset[i]) * cos)
        rms = float(np.sqrt(np.mean(resid[keep & ((which == k) | (which == use.index(i)))] ** 2)))
        rows.append(StepMeasurement(i + 1, float(nominal), mean, float(h.std(ddof=1)), mean / nominal - 1.0,
                                    int(sel.sum()), rms))
    return rows


def format_gauge_table(rows: list[StepMeasurement]) -> str:
    """A plain-text table: step, nominal, mean, standard deviation, relative error (as Table 5)."""
    lines = [f"{'step':>4}  {'nominal mm':>10}  {'mean mm':>9}  {'std mm':>8}  {'error µm':>8}  {'rel. error':>10}  {'points':>6}"]
    for r in rows:
        if r.mean_mm is None:
            lines.append(f"{r.step:>4}  {r.nominal_mm:>10.3f}  {'-':>9}  {'-':>8}  {'-':>8}  {'-':>10}  {r.points:>6}")
        else:
            lines.append(f"{r.step:>4}  {r.nominal_mm:>10.3f}  {r.mean_mm:>9.4f}  {r.std_mm:>8.4f}  "
                         f"{r.error_um:>8.1f}  {100 * r.relative_error:>9.2f}%  {r.points:>6}")
    return "\n".join(lines)


MEASUREMENT_FIELDS = ["specimen", "quantity", "part", "value", "unit", "detail", "date", "software", "steps"]


def software_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return f"scant {version('scant')}"
    except PackageNotFoundError:
        return "scant (not installed)"


def write_measurements_csv(path: Path, specimen: str, rows: list[dict], steps: str = "") -> Path:
    """Write measurement rows (dicts with ``quantity``, ``value``, ``unit``; ``part``, ``detail``
    optional) for a specimen, one row per measurement.

    A row replaces the file's row for the same specimen, quantity and part, so measuring again
    updates the table instead of adding duplicates; other rows are kept. Each row carries the date
    (UTC), the software version and the clean-up ``steps`` applied before measuring. The file is
    written next to its old self and moved into place, so a crash never leaves half a table.
    """
    from datetime import datetime, timezone

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    old = []
    if path.exists():
        with open(path, newline="") as fh:
            old = list(csv.DictReader(fh))
    date = datetime.now(timezone.utc).isoformat(timespec="seconds")
    new = [{"specimen": specimen, "quantity": r["quantity"], "part": r.get("part", ""), "value": r["value"],
            "unit": r.get("unit", ""), "detail": r.get("detail", ""), "date": date, "software": software_version(),
            "steps": steps} for r in rows]
    keys = {(r["specimen"], r["quantity"], r["part"]) for r in new}
    kept = [r for r in old if (r.get("specimen", ""), r.get("quantity", ""), r.get("part") or "") not in keys]
    tmp = path.with_name(f".{path.name}.partial")
    with open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=MEASUREMENT_FIELDS)
        w.writeheader()
        for r in kept + new:
            w.writerow({k: r.get(k) or "" for k in MEASUREMENT_FIELDS})
    os.replace(tmp, path)
    return path


def is_closed(faces: np.ndarray) -> bool:
    """Every edge of the triangles is shared by exactly two of them (closed, manifold)."""
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    if not len(f):
        return False
    e = np.sort(np.r_[f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    return bool((counts == 2).all())


def is_oriented(faces: np.ndarray, tolerance: float = 1e-3) -> bool:
    """Neighbouring triangles run their shared edge in opposite directions (a consistent winding),
    which the divergence-theorem volume needs as much as a closed surface. A few flipped slivers
    (under ``tolerance`` of the edges: a reconstruction's clean-up leaves some, 34 of 178 626 on
    seed 4242) change the volume by a negligible amount and are allowed."""
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    d = np.r_[f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]
    return len(d) - len(np.unique(d, axis=0)) <= tolerance * len(d)


def diameter(points: np.ndarray) -> float:
    """The largest distance between two of the points (on their convex hull), mm."""
    p = np.asarray(points, float).reshape(-1, 3)
    if len(p) < 2:
        return 0.0
    if len(p) > 50:
        from scipy.spatial import ConvexHull, QhullError

        try:
            p = p[ConvexHull(p).vertices]
        except QhullError:  # flat or degenerate: all of them
            pass
    # In blocks of rows: a rounded specimen keeps most of its points on the hull, and all pairs at once
    # would be an N x N x 3 array (2.4 GB for 10k points).
    p = p - p.mean(axis=0)  # centred: the squared-norm form loses digits far from the origin
    sq = (p * p).sum(axis=1)
    best = 0.0
    for i in range(0, len(p), 1024):
        block = sq[i:i + 1024, None] + sq[None, :] - 2.0 * (p[i:i + 1024] @ p.T)
        best = max(best, float(block.max()))
    return float(np.sqrt(max(best, 0.0)))


def span(a: np.ndarray, b: np.ndarray) -> float:
    """The largest distance from a point of ``a`` to one of ``b`` (an appendage's base to its tip)."""
    a, b = np.asarray(a, float).reshape(-1, 3), np.asarray(b, float).reshape(-1, 3)
    if not len(a) or not len(b):
        return 0.0
    return float(max(np.linalg.norm(b - x, axis=1).max() for x in a))


def _natural_key(name: str):
    import re

    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name)]


def natural_sorted(names) -> list[str]:
    """Names with their numbers in numeric order: gauge_2 before gauge_10."""
    return sorted(names, key=_natural_key)


BODY_PARTS = ("head", "thorax", "abdomen")


def chains(groups: list[str]) -> dict[str, list[str]]:
    """Appendages as chains of segment groups, base first: ``leg_front_left`` -> femur, tibia, tarsus."""
    order = {"coxa": 0, "trochanter": 1, "femur": 2, "tibia": 3, "tarsus": 4, "scape": 0, "pedicel": 1,
             "flagellum": 2}
    out: dict[str, list[str]] = {}
    for g in groups:
        head, _, seg = g.rpartition("_")
        if head and seg in order and (head.startswith("leg_") or head.startswith("antenna_")):
            out.setdefault(head, []).append(g)
    return {k: sorted(v, key=lambda g: order[g.rpartition("_")[2]])
            for k, v in sorted(out.items(), key=lambda kv: _natural_key(kv[0])) if len(v) >= 2}


def morphometry(vertices: np.ndarray, faces: np.ndarray, groups: dict[str, np.ndarray] | None = None,
                distances: dict[str, tuple] | None = None) -> tuple[list[dict], list[str]]:
    """Measurement rows for a mesh as posed (world mm) and messages for what could not be measured.

    Whole mesh: surface area, and volume only when the mesh is closed (otherwise no number and a
    message why). Per vertex group (``groups``: name -> vertex indices; a rig's segments): the
    area of the faces wholly in the group, its volume where those faces close on themselves, its
    length (the largest distance between two of its points). Body length: the largest distance
    across head, thorax and abdomen together, or across the whole mesh without those groups.
    Appendages (``leg_*``/``antenna_*`` chains): the span from the base segment to the tip
    segment, which is what a pose changes. ``distances``: named pairs of points (mm).
    """
    v = np.asarray(vertices, float)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    rows: list[dict] = []
    notes: list[str] = []
    rows.append({"quantity": "surface_area", "value": f"{surface_area(v, f):.4f}", "unit": "mm^2"})
    if is_closed(f) and is_oriented(f):
        rows.append({"quantity": "volume", "value": f"{enclosed_volume(v, f):.4f}", "unit": "mm^3"})
    else:
        msg = ("the mesh is not watertight (open or non-manifold edges): no volume; run Fill Holes first"
               if not is_closed(f) else "the mesh is not watertight: its faces are not consistently oriented "
               "(some turned inside out): no volume; Mesh > Normals > Recalculate Outside first")
        rows.append({"quantity": "volume", "value": "", "unit": "mm^3", "detail": msg})
        notes.append(msg)
    groups = {k: np.asarray(idx, np.int64) for k, idx in (groups or {}).items() if len(idx)}
    body = [g for g in BODY_PARTS if g in groups]
    pts = np.concatenate([groups[g] for g in body]) if body else np.arange(len(v))
    rows.append({"quantity": "body_length", "value": f"{diameter(v[pts]):.4f}", "unit": "mm",
                 "detail": ("across " + ", ".join(body)) if body else "across the whole mesh"})
    for name in natural_sorted(groups):
        idx = groups[name]
        inside = np.zeros(len(v), bool)
        inside[idx] = True
        pf = f[inside[f].all(axis=1)]
        rows.append({"quantity": "length", "part": name, "value": f"{diameter(v[idx]):.4f}", "unit": "mm"})
        rows.append({"quantity": "surface_area", "part": name, "value": f"{surface_area(v, pf):.4f}", "unit": "mm^2"})
        if len(pf) and is_closed(pf):
            rows.append({"quantity": "volume", "part": name, "value": f"{enclosed_volume(v, pf):.4f}", "unit": "mm^3"})
    for name, segs in chains(list(groups)).items():
        rows.append({"quantity": "span", "part": name, "value": f"{span(v[groups[segs[0]]], v[groups[segs[-1]]]):.4f}",
                     "unit": "mm", "detail": f"from {segs[0]} to {segs[-1]}"})
    for name, (a, b) in (distances or {}).items():
        rows.append({"quantity": name, "value": f"{np.linalg.norm(np.asarray(a, float) - np.asarray(b, float)):.4f}",
                     "unit": "mm", "detail": "between two picked points"})
    return rows, notes


def step_rows(rows: list[StepMeasurement]) -> list[dict]:
    """Gauge steps as CSV rows."""
    out = []
    for r in rows:
        d = asdict(r)
        out.append({"quantity": f"gauge_step_{r.step}", "value": "" if r.mean_mm is None else f"{r.mean_mm:.5f}",
                    "unit": "mm", "detail": f"nominal {r.nominal_mm} mm, std {d['std_mm']}, n {r.points}"})
    return out
