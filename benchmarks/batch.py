"""Benchmark: batch throughput (views per minute) on Dask against plain sequential `scant process`.

Renders a few synthetic projects once, then processes copies of them three
ways in the same run: `scant process` on each in turn (the anchor), and
`scant batch` with a one- and a two-worker LocalCluster (stacking and
masking: one task per view). Prints views per minute and the ratio to the
anchor, and the per-view cost the scaling estimate in docs/scaling.md uses.

    .venv/bin/python benchmarks/batch.py [--projects 3 --views-y 8 --slices 11 --width 1024]
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from scant_core.batch import BatchOptions, run_batch  # noqa: E402
from scant_core.synthetic.demo import demo_config  # noqa: E402
from scant_core.config import ScanConfig  # noqa: E402
from scant_core.pipeline import process_project  # noqa: E402
from scant_core.synthetic.scan import render_synthetic_scan  # noqa: E402


def config(seed: int, views_y: int, slices: int, width: int) -> ScanConfig:
    cfg = demo_config(False, seed, "arthropod")
    cfg.project_name = f"bench_{seed}"
    cfg.camera.width_px, cfg.camera.height_px = width, width * 3 // 4
    cfg.scan.x = {"min_deg": 0.0, "max_deg": 0.0, "step_deg": 30.0}
    cfg.scan.y = {"min_deg": 0.0, "max_deg": 360.0, "step_deg": 360.0 / views_y}
    z = cfg.scan.z
    cfg.scan.z = {"min_mm": z.min_mm, "max_mm": z.max_mm, "step_mm": (z.max_mm - z.min_mm) / max(1, slices - 1)}
    return ScanConfig.model_validate(cfg.model_dump())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--projects", type=int, default=3)
    ap.add_argument("--views-y", type=int, default=8)
    ap.add_argument("--slices", type=int, default=11)
    ap.add_argument("--width", type=int, default=1024)
    args = ap.parse_args()
    console = Console()
    work = Path(tempfile.mkdtemp(prefix="scant-bench-batch-"))
    try:
        raw = []
        t = time.perf_counter()
        for i in range(args.projects):
            p = work / "raw" / f"p{i}"
            render_synthetic_scan(config(i, args.views_y, args.slices, args.width), p, workers=2)
            raw.append(p)
        console.print(f"rendered {args.projects} projects in {time.perf_counter() - t:.0f} s")
        views = args.projects * args.views_y

        def fresh(tag: str) -> list[Path]:
            out = []
            for p in raw:
                dst = work / tag / p.name
                shutil.copytree(p, dst)
                out.append(dst)
            return out

        rows = []
        seq = fresh("sequential")
        t = time.perf_counter()
        for p in seq:
            s = process_project(p)
            assert not s.failed, s.failed
        anchor = time.perf_counter() - t
        rows.append(("scant process, one project after another", anchor, anchor))
        for workers in (1, 2):
            ps = fresh(f"batch{workers}")
            t = time.perf_counter()
            r = run_batch(ps, BatchOptions(workers=workers, stages=("stack", "mask", "metadata")))
            dt = time.perf_counter() - t
            assert r.count("failed") == 0, r.summary()
            busy = sum(o.seconds for o in r.outcomes)  # time inside the tasks, summed over the workers
            rows.append((f"scant batch, LocalCluster {workers} worker{'s' if workers > 1 else ''}", dt, busy))
        tab = Table(title=f"{args.projects} projects x {args.views_y} views x {args.slices} slices at "
                          f"{args.width} x {args.width * 3 // 4} (stack + mask + metadata), same run")
        for c in ("run", "wall s", "views / min", "vs scant process", "task s / view"):
            tab.add_column(c, justify="right" if c != "run" else "left")
        for name, dt, busy in rows:
            tab.add_row(name, f"{dt:.1f}", f"{views / dt * 60:.1f}", f"{anchor / dt:.2f}x", f"{busy / views:.2f}")
        console.print(tab)
        console.print(f"per view (sequential): {anchor / views:.2f} s for stacking and masking "
                      f"{args.slices} slices at {args.width} px")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
