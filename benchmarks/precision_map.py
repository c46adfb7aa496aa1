"""Diagnostic: where a synthetic scan's model is imprecise (its surface farther than tau from the truth).

Samples the model's surface, measures each point's distance to the true surface (moved into the
project's frame as `scant evaluate` does), the nearest true part (face labels) and whether the
point lies outside it (fat), and sums the imprecise area by region: body facing down, body
elsewhere, leg/antenna-body junctions, legs and antennae away from the body, wings, near the pin.
Points nearest the pin are left out, as the scorer does. Reads ground_truth/ on purpose.

    .venv/bin/python benchmarks/precision_map.py PROJECT MESH.ply|STAGE.npz [SAMPLES] [OUT.npz]

(MESH: `model/specimen.ply`, or a stage's mesh from `reconstruction_breakdown.py --keep`.)
"""
import sys
from pathlib import Path

import numpy as np
import trimesh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
from scipy.spatial import cKDTree  # noqa: E402
from reconstruction_breakdown import _truth  # noqa: E402
from scant_core.project import ProjectPaths  # noqa: E402
from scant_core.evaluate import surface_distances  # noqa: E402

root, src = Path(sys.argv[1]), sys.argv[2]
n = int(sys.argv[3]) if len(sys.argv) > 3 else 50000
truth, labels, names, info, _ = _truth(ProjectPaths(root), "project")
labels = np.asarray(labels)
if src.endswith(".npz"):
    d = np.load(src); v, f = d["vertices"], d["faces"]
else:
    m = trimesh.load(src, process=False, force="mesh"); v, f = m.vertices, m.faces
pred = trimesh.Trimesh(v, f, process=True)
tau = 0.005 * info["length_mm"]
pts, pf = trimesh.sample.sample_surface(pred, n, seed=3)
pn = pred.face_normals[pf]
# dense labelled truth samples, with normals
ts, tf = trimesh.sample.sample_surface(truth, 2_000_000, seed=1)
tl, tn = labels[tf], truth.face_normals[tf]
tree = cKDTree(ts)
dist = surface_distances(pts, truth)
_, nn = tree.query(pts, k=1, workers=-1)
lab = tl[nn]
sign = np.sign(np.einsum("ij,ij->i", pts - ts[nn], tn[nn]))  # + outside the nearest part
group = np.array([("body" if nm in ("head", "thorax", "abdomen") else nm.split("_")[0]) for nm in names])
g = group[lab]
pin = names.index("pin")
keep = lab != pin  # the scorer leaves points nearest the pin out
def dist_to(sel):
    t = cKDTree(ts[sel]); dd, _ = t.query(pts, k=1, workers=-1); return dd
d_body = dist_to(np.isin(tl, [names.index(x) for x in ("head", "thorax", "abdomen")]))
d_leg = dist_to(group[tl] == "leg")
d_ant = dist_to(group[tl] == "antenna")
d_wing = dist_to(group[tl] == "wing")
d_pin = dist_to(tl == pin)
bad = keep & (dist > tau)
print(f"tau {tau:.3f} mm; scored points {keep.sum()}, precision {1 - bad.sum() / keep.sum():.3f}")
J = 0.6  # mm: a "junction" is within this of both a leg/antenna and the body
cls = np.full(len(pts), "other", object)
body_like = g == "body"
junction = ((np.minimum(d_leg, d_ant) < J) & (d_body < J))
cls[body_like & ~junction & (pn[:, 2] < -0.5)] = "body, facing down"
cls[body_like & ~junction & (pn[:, 2] >= -0.5)] = "body, elsewhere"
cls[junction] = "leg/antenna-body junction (both within 0.6 mm)"
cls[(g == "leg") & ~junction] = "leg, away from body"
cls[(g == "antenna") & ~junction] = "antenna, away from body"
cls[(g == "wing")] = "wing"
cls[(d_pin < 1.0) & keep & ~((g == "wing"))] = "within 1 mm of pin"
area_pt = pred.area / n
print(f"{'class':50s} {'pts':>6s} {'bad':>6s} {'share of bad':>12s} {'bad rate':>8s} {'median d':>8s} {'p90 d':>7s} {'outside':>7s}  mm2 bad")
for c in sorted(set(cls[keep])):
    s = keep & (cls == c); b = s & bad
    print(f"{c:50s} {s.sum():6d} {b.sum():6d} {b.sum() / bad.sum():12.3f} {b.sum() / max(s.sum(), 1):8.3f} "
          f"{np.median(dist[b]) if b.any() else 0:8.3f} {np.percentile(dist[b], 90) if b.any() else 0:7.3f} "
          f"{(sign[b] > 0).mean() if b.any() else 0:7.2f}  {b.sum() * area_pt:.1f}")
print("bad outside the truth (fat):", round(float((sign[bad] > 0).mean()), 3))
# bad by distance bands
for lo, hi in ((tau, 2 * tau), (2 * tau, 4 * tau), (4 * tau, 1e9)):
    s = bad & (dist >= lo) & (dist < hi)
    print(f"  d in [{lo:.2f},{hi:.2f}): {s.sum() / bad.sum():.3f}")
# per label (nearest part) share of bad
ul, cnt = np.unique(lab[bad], return_counts=True)
print("by nearest part:", {names[a]: round(c / bad.sum(), 3) for a, c in sorted(zip(ul, cnt), key=lambda x: -x[1])[:12]})
if len(sys.argv) > 4:
    np.savez(sys.argv[4], pts=pts, dist=dist, lab=lab, sign=sign, cls=cls.astype(str), keep=keep, pn=pn)
