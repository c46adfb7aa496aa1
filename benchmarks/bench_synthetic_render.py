"""Benchmark: the synthetic scanner against Blender Cycles rendering the same captures.

Renders a 24-view x 10-slice scan at 1024 x 768 with scant's renderer (Embree
ray casting + layered thin-lens depth of field, 2 worker processes, files
written), then renders a few of the same captures with Cycles on the CPU
(bpy, thin-lens camera with the same aperture, focus and field of view, the
same mesh, a procedural noise texture) in a subprocess, and prints both with
their ratio. The target from the foundation issue: the whole scan in under 60 s.

    .venv/bin/python benchmarks/bench_synthetic_render.py
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
# The Cycles driver sits beside its Blender script; imported from that folder, not through the
# add-on package (whose __init__ loads bpy), so neither this process nor its workers load bpy.
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "blender_addon" / "helpers"))

from _scan_plans import grid_config  # noqa: E402
from reference_render import render_with_cycles  # noqa: E402
from scant_core.synthetic import SyntheticCamera  # noqa: E402
from scant_core.synthetic.scan import render_synthetic_scan  # noqa: E402



def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views-x", type=int, default=3)
    ap.add_argument("--views-y", type=int, default=8)
    ap.add_argument("--slices", type=int, default=10)
    ap.add_argument("--width", type=int, default=1024)
    ap.add_argument("--height", type=int, default=768)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--cycles-captures", type=int, default=2)
    ap.add_argument("--cycles-samples", type=int, default=16)
    ap.add_argument("--json", help="also write the results here")
    ap.add_argument("--keep", help="copy the first capture of each renderer into this folder")
    args = ap.parse_args()
    console = Console()
    cfg = grid_config(args.views_x, args.views_y, args.slices, args.width, args.height)
    n = len(cfg.views()) * len(cfg.slices())

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        render_synthetic_scan(cfg, Path(tmp) / "scan", workers=args.workers)
        ours = time.perf_counter() - t0

        sc = SyntheticCamera(cfg)
        z_mid = cfg.slices()[len(cfg.slices()) // 2]
        cams = [sc.camera(x, y, z_mid) for x, y in cfg.views()[: args.cycles_captures]]
        pngs, cycles = render_with_cycles(cfg, sc.specimen, cams, Path(tmp) / "cycles", samples=args.cycles_samples,
                                          dof=True, texture=True, threads=args.workers)
        if args.keep:
            import shutil

            from scant_core.project import slice_name, view_name

            keep = Path(args.keep)
            keep.mkdir(parents=True, exist_ok=True)
            x, y = cfg.views()[0]
            shutil.copy(Path(tmp) / "scan" / "raw" / view_name(x, y) / f"{slice_name(z_mid)}.tif", keep / "scant.tif")
            shutil.copy(pngs[0], keep / "cycles.png")

    per_ours = ours / n
    per_cycles = float(np.mean(cycles))
    t = Table(title=f"synthetic scan: {len(cfg.views())} views x {len(cfg.slices())} slices at "
                    f"{args.width} x {args.height}, {args.workers} workers")
    t.add_column("renderer")
    t.add_column("captures", justify="right")
    t.add_column("s / capture", justify="right")
    t.add_column("whole scan (s)", justify="right")
    t.add_row("scant (Embree + layered thin-lens DoF, files written)", str(n), f"{per_ours:.3f}", f"{ours:.1f}")
    t.add_row(f"Blender Cycles CPU, {args.cycles_samples} samples, DoF (anchor)", str(len(cycles)),
              f"{per_cycles:.3f}", f"{per_cycles * n:.1f} (extrapolated)")
    t.add_row("ratio (Cycles / scant)", "", f"{per_cycles / per_ours:.1f}x", "")
    console.print(t)
    console.print(f"target: whole scan under 60 s -> {'met' if ours < 60 else 'NOT met'} ({ours:.1f} s)")
    if args.json:
        Path(args.json).write_text(json.dumps({"ours_s": ours, "captures": n, "cycles_s_per_capture": per_cycles,
                                               "cycles_samples": args.cycles_samples}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
