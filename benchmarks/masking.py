"""Benchmark: scant's masking against GrabCut and an Otsu threshold, scored on synthetic ground truth.

The views are synthetic specimens with thin legs, antennae and (mostly)
wings, from seeds outside both the edge forest's training range and the
tests' (``random_view`` seed 31), each at a random pose, exposure, gamma,
white balance and dome brightness, with sensor noise and a little residual
blur. Every method sees the same 8-bit images; scant is also given each
view's tone curve (``MaskOptions.gamma``, the camera's, as the pipeline passes
it). Scores: intersection over union, boundary F-score (outline pixels matched
within 2 px) and recall of leg and antenna pixels against the ground-truth
masks, coverage >= 1/2 (since 2026-12-22; before, every pixel any of 2 x 2 rays
hits); time per image. A 20 MP view (5472 x 3648) is rendered for timing, and
scored too.

    .venv/bin/python benchmarks/masking.py [--views 16] [--size 1632x1224] [--big 5472x3648]

Baselines:
* Otsu: Otsu's threshold on the same fitted-dome distance scant uses, then
  the largest component with its holes filled (what a careful script does).
* GrabCut (OpenCV, 5 iterations) started from that Otsu mask: probable
  foreground on it, probable background within 15 px, background beyond.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np
from rich.console import Console
from rich.table import Table

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from scant_core.evaluate import mask_scores  # noqa: E402
from scant_core.masking import MaskOptions, fit_background, mask_image, relative_distance  # noqa: E402
from scant_core.masking.train import random_view  # noqa: E402

BENCH_SEED = 31


def otsu_mask(img: np.ndarray) -> np.ndarray:
    bg = fit_background(img)
    d = relative_distance(img, bg)
    _, m = cv2.threshold(d, 0, 1, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    if n <= 1:
        return np.zeros_like(m)
    keep = (labels == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))).astype(np.uint8)
    flood = keep.copy()
    h, w = keep.shape
    cv2.floodFill(flood, np.zeros((h + 2, w + 2), np.uint8), (0, 0), 1)
    return (keep | (1 - flood)).astype(np.uint8) * 255


def grabcut_mask(img: np.ndarray) -> np.ndarray:
    seed = otsu_mask(img) > 0
    gc = np.full(seed.shape, cv2.GC_BGD, np.uint8)
    near = cv2.dilate(seed.astype(np.uint8), np.ones((31, 31), np.uint8)) > 0
    gc[near] = cv2.GC_PR_BGD
    gc[seed] = cv2.GC_PR_FGD
    out = np.zeros(seed.shape, np.uint8)
    if not seed.any():
        return out
    # Only the box around the uncertain band: GrabCut's cost grows with the pixels it may change.
    ys, xs = np.nonzero(near)
    pad = 40
    y0, y1 = max(ys.min() - pad, 0), min(ys.max() + pad + 1, seed.shape[0])
    x0, x1 = max(xs.min() - pad, 0), min(xs.max() + pad + 1, seed.shape[1])
    roi = np.ascontiguousarray(gc[y0:y1, x0:x1])
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    crop = np.ascontiguousarray(cv2.cvtColor(img[y0:y1, x0:x1], cv2.COLOR_RGB2BGR))
    cv2.grabCut(crop, roi, None, bgd, fgd, 5, cv2.GC_INIT_WITH_MASK)
    out[y0:y1, x0:x1] = np.where((roi == cv2.GC_FGD) | (roi == cv2.GC_PR_FGD), 255, 0)
    return out


METHODS = {
    # Each takes the image and its camera's tone curve (ScanConfig.camera.gamma); the baselines ignore it.
    "scant (dome distance)": lambda img, g: mask_image(img, MaskOptions(gamma=g)).mask,
    "scant with the edge forest": lambda img, g: mask_image(img, MaskOptions(gamma=g, detector="forest")).mask,
    "Otsu on dome distance (baseline)": lambda img, g: otsu_mask(img),
    "GrabCut from Otsu (baseline)": lambda img, g: grabcut_mask(img),
}


def run(views, methods, repeat_time: bool = False):
    rows = {}
    for name, fn in methods.items():
        scores, times = [], []
        for img, truth, labels, names, cfg in views:
            g = cfg.camera.gamma
            fn(img, g) if repeat_time else None  # warm caches (model load) outside the timing
            t0 = time.perf_counter()
            mask = fn(img, g)
            times.append(time.perf_counter() - t0)
            scores.append(mask_scores(mask, truth.astype(np.uint8) * 255, labels, names))
        rows[name] = {k: float(np.mean([s[k] for s in scores])) for k in scores[0]}
        rows[name]["min_iou"] = float(np.min([s["iou"] for s in scores]))
        rows[name]["seconds"] = float(np.median(times))
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=16)
    ap.add_argument("--size", default="1632x1224", help="the scored set (2 MP)")
    ap.add_argument("--big", default="5472x3648", help="the 20 MP view (timing); '' to skip")
    ap.add_argument("--big-views", type=int, default=2)
    ap.add_argument("--no-grabcut-big", action="store_true", help="skip GrabCut at 20 MP (minutes)")
    args = ap.parse_args()
    console = Console(width=160)
    size = tuple(int(v) for v in args.size.split("x"))
    rng = np.random.default_rng(BENCH_SEED)
    t0 = time.perf_counter()
    views = [random_view(rng, i, BENCH_SEED, size) for i in range(args.views)]
    console.print(f"rendered {len(views)} views at {size[0]} x {size[1]} in {time.perf_counter() - t0:.0f} s")
    mask_image(views[0][0], MaskOptions(detector="forest"))  # load the forest once
    tables = [(f"{len(views)} views at {size[0]} x {size[1]} ({size[0] * size[1] / 1e6:.1f} MP)", run(views, METHODS))]
    if args.big:
        big = tuple(int(v) for v in args.big.split("x"))
        rng = np.random.default_rng(BENCH_SEED + 1)
        t0 = time.perf_counter()
        bviews = [random_view(rng, 100 + i, BENCH_SEED, big) for i in range(args.big_views)]
        console.print(f"rendered {len(bviews)} views at {big[0]} x {big[1]} in {time.perf_counter() - t0:.0f} s")
        methods = dict(METHODS)
        if args.no_grabcut_big:
            methods.pop("GrabCut from Otsu (baseline)")
        tables.append((f"{len(bviews)} views at {big[0]} x {big[1]} ({big[0] * big[1] / 1e6:.1f} MP)",
                       run(bviews, methods)))
    for title, rows in tables:
        t = Table(title=title)
        for col in ("method", "IoU", "min IoU", "boundary F (2 px)", "thin recall", "s / image", "time vs scant"):
            t.add_column(col, justify="left" if col == "method" else "right")
        ours = rows["scant (dome distance)"]["seconds"]
        for name, r in rows.items():
            t.add_row(name, f"{r['iou']:.4f}", f"{r['min_iou']:.4f}", f"{r['boundary_f']:.4f}",
                      f"{r['thin_recall']:.4f}", f"{r['seconds']:.2f}", f"{r['seconds'] / ours:.1f}x")
        console.print(t)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
