"""Benchmark: what a scan costs per capture outside the camera.

Runs a 24-view x 20-slice scan on the simulated scanner (Tics simulated at the
USB level, the simulated camera rendering each capture) and splits the wall
time into rendering (the camera's share) and everything else: USB traffic and
motion supervision, writing the TIFF, the fsynced manifest line. It also
reports the simulated mechanical time per capture (moves at the calibrated
speeds and accelerations), and compares both with the reference scanner's
figure of about 1.6 s per raw image (camera included).

    .venv/bin/python benchmarks/scan_overhead.py [--views-x 3 --views-y 8 --slices 20]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _scan_plans import grid_config  # noqa: E402
from scant_core.hardware.simulated import SimulatedScannerRig  # noqa: E402
from scant_core.scanning import ScanRunner  # noqa: E402

REFERENCE_S_PER_IMAGE = 1.6  # scAnt on its hardware (reference-scanner.md)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views-x", type=int, default=3)
    ap.add_argument("--views-y", type=int, default=8)
    ap.add_argument("--slices", type=int, default=20)
    ap.add_argument("--width", type=int, default=1024)
    ap.add_argument("--height", type=int, default=768)
    args = ap.parse_args()
    cfg = grid_config(args.views_x, args.views_y, args.slices, args.width, args.height)

    rig = SimulatedScannerRig(cfg.hardware)
    cam = rig.camera(cfg)
    render = {"s": 0.0}
    plain = cam.capture

    def timed_capture():
        t = time.perf_counter()
        frame = plain()
        render["s"] += time.perf_counter() - t
        return frame

    cam.capture = timed_capture
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        res = ScanRunner(cfg, Path(tmp) / "scan", rig.scanner(), cam).run()
        wall = time.perf_counter() - t0
    n = res.captured_now
    overhead = (wall - render["s"]) / n
    mech = rig.clock() / n
    t = Table(title=f"scan overhead: {len(cfg.views())} views x {len(cfg.slices())} slices = {n} captures at "
                    f"{args.width} x {args.height}")
    t.add_column("per capture")
    t.add_column("seconds", justify="right")
    t.add_column("vs reference 1.6 s", justify="right")
    t.add_row("software outside the camera (USB, motion supervision, TIFF write, manifest fsync)", f"{overhead:.4f}",
              f"{REFERENCE_S_PER_IMAGE / overhead:.0f}x less")
    t.add_row("simulated camera rendering (not counted)", f"{render['s'] / n:.4f}", "")
    t.add_row("simulated mechanics (moves at the calibrated speeds, homing)", f"{mech:.3f}",
              f"{REFERENCE_S_PER_IMAGE / mech:.1f}x less")
    t.add_row("reference scanner, all included", f"{REFERENCE_S_PER_IMAGE:.1f}", "1x")
    Console().print(t)
    return 0


if __name__ == "__main__":
    sys.exit(main())
