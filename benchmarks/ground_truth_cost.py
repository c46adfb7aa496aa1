"""Benchmark: CPU seconds per view of a synthetic scan's ground truth (render, truths, files written).

    .venv/bin/python benchmarks/ground_truth_cost.py [--scan small|demo|realistic] [--views 6] [--root DIR]

``--root``: a folder holding another ``scant_core`` to time instead (old code, e.g. from
``git archive HEAD scant_core | tar -x -C /tmp/old``), so old and new run on the same machine.
small: the tests' small scan (``tests/conftest.py``, 512 x 384); demo / realistic: ``scant demo``'s
views (1024 x 768) on the ideal or the realistic scanner. CPU time of the process (all threads).
"""

from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scan", choices=("small", "demo", "realistic"), default="small")
    ap.add_argument("--views", type=int, default=6)
    ap.add_argument("--root", type=Path, default=ROOT, help="the folder whose scant_core is timed")
    args = ap.parse_args()
    sys.path.insert(0, str(args.root.resolve()))
    import scant_core

    if not Path(scant_core.__file__).resolve().is_relative_to(args.root.resolve()):
        raise SystemExit(f"{args.root}: no scant_core there (imported {scant_core.__file__})")
    from scant_core.synthetic import SyntheticCamera
    from scant_core.synthetic.demo import demo_config
    from scant_core.synthetic.scan import write_view_ground_truth

    if args.scan == "small":
        sys.path.insert(0, str(ROOT / "tests"))
        from conftest import small_scan_config

        cfg = small_scan_config()
    else:
        cfg = demo_config(False, 0, "arthropod", "realistic" if args.scan == "realistic" else "ideal")
    sc = SyntheticCamera(cfg)
    views = cfg.views()[:: max(1, len(cfg.views()) // args.views)][: args.views]
    out = Path(tempfile.mkdtemp(prefix="gt_cost_"))
    write_view_ground_truth(cfg, sc, out, *views[0])  # warm: ray grids and caches
    cpu0, wall0 = _cpu(), time.perf_counter()
    for x, y in views:
        write_view_ground_truth(cfg, sc, out, x, y)
    n = len(views)
    print(f"{args.scan} ({cfg.camera.width_px} x {cfg.camera.height_px}, {cfg.simulation.scanner} scanner, {n} views, "
          f"scant_core from {args.root}): {(_cpu() - cpu0) / n:.3f} CPU s / view, "
          f"{(time.perf_counter() - wall0) / n:.3f} wall s / view")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
