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


def write_measurements_csv(path: Path, specimen: str, rows: list[dict]) -> Path:
    """Append measurement rows (dicts with ``quantity``, ``value``, ``unit`` and more) for a specimen.

    The file is written next to its old self and moved into place, so a crash
    never leaves half a table; an existing file's rows are kept.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fields = ["specimen", "quantity", "value", "unit", "detail"]
    old = []
    if path.exists():
        with open(path, newline="") as fh:
            old = list(csv.DictReader(fh))
    tmp = path.with_name(f".{path.name}.partial")
    with open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=fields)
        w.writeheader()
        for r in old:
            w.writerow({k: r.get(k, "") for k in fields})
        for r in rows:
            w.writerow({"specimen": specimen, "quantity": r["quantity"], "value": r["value"],
                        "unit": r.get("unit", ""), "detail": r.get("detail", "")})
    os.replace(tmp, path)
    return path


def step_rows(rows: list[StepMeasurement]) -> list[dict]:
    """Gauge steps as CSV rows."""
    out = []
    for r in rows:
        d = asdict(r)
        out.append({"quantity": f"gauge_step_{r.step}", "value": "" if r.mean_mm is None else f"{r.mean_mm:.5f}",
                    "unit": "mm", "detail": f"nominal {r.nominal_mm} mm, std {d['std_mm']}, n {r.points}"})
    return out
