"""Benchmark: Remove Pin and Fill Holes on the pipeline's own reconstructed models, scored against the truth.

For each synthetic project with a reconstructed model (``model/specimen.obj``) the add-on's
functions run as the buttons do (Import Scan, Remove Pin, Fill Holes) in bpy, and the result is
scored against the true specimen without its pin, in the model's frame
(``scant_core.evaluate_pin``): pin vertices left more than
0.1 mm outside the body, watertightness, volume against the true body's, and body vertices
deleted. The model's own volume error before removal is printed beside it: the pin is a
fraction of a percent of the volume, the reconstruction's own error (a coarse 8-view hull is
tens of percent too fat) is most of the rest.

    .venv/bin/python benchmarks/pin_removal.py /tmp/demo_real /tmp/rs_self      # existing projects
    .venv/bin/scant demo --quick --seed 1 --out /tmp/q1 && .venv/bin/python benchmarks/pin_removal.py /tmp/q1
"""

from __future__ import annotations

import bpy  # noqa: F401  (before pymeshlab / trimesh's embree users: see platform-notes)

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def run(project: Path) -> dict:
    from blender_addon.postprocess import mesh as pm
    from blender_addon.postprocess import scene as sc
    from scant_core.evaluate_pin import pin_removal_scores, truth_body

    bpy.ops.wm.read_factory_settings(use_empty=True)
    body, pin = truth_body(project)
    obj = sc.import_model(project)
    before = pin_removal_scores(*pm.mesh_arrays(obj), body, pin)
    t = time.perf_counter()
    res = pm.remove_pin(obj)
    seconds = time.perf_counter() - t
    holes = pm.fill_holes_report(obj)
    after = pin_removal_scores(*pm.mesh_arrays(obj), body, pin, removed_points=res.removed_points)
    return {"project": str(project), "seconds": round(seconds, 2),
            "cuts": [{"direction": c.direction, "height_mm": round(c.height, 3), "radius_mm": round(c.radius, 3)}
                     for c in res.pin.cuts],
            "before": before, "after": after, "fill_holes_after": holes.summary()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("projects", nargs="+", type=Path)
    ap.add_argument("--json", type=Path, help="also write the results here")
    args = ap.parse_args(argv)
    rows = [run(p) for p in args.projects]
    print(f"{'project':<28} {'cuts':>4} {'pin left >0.1mm':>15} {'max out mm':>10} {'watertight':>10} "
          f"{'vol err % before':>16} {'after':>7} {'body v removed':>14} {'s':>5}")
    for r in rows:
        b, a = r["before"], r["after"]
        print(f"{Path(r['project']).name:<28} {len(r['cuts']):>4} {b['pin_vertices_outside']:>6} -> {a['pin_vertices_outside']:<6} "
              f"{a['pin_outside_max_mm']:>10.3f} {str(a['watertight']):>10} {b['volume_error_pct'] or float('nan'):>16.2f} "
              f"{a['volume_error_pct'] or float('nan'):>7.2f} {a.get('body_vertices_removed', 0):>5} of {a.get('removed_vertices', 0):<6}"
              f"{r['seconds']:>5.1f}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
