"""Benchmark: masking time at 20 MP, scant beside the Otsu baseline, and the cut-out's soft alpha.

An independent-world view (benchmarks/independent_masks.py) drawn at 1368 x 912 and enlarged to
5472 x 3648 (the reference scanner's frame): the time of scant's mask, of the soft alpha the cut-out
adds (matting.py), and of the Otsu baseline, best of three each, in one run; wall and CPU time; and
scant's IoU and enclosed-background recall against the view's coverage >= 1/2, enlarged alike.

    .venv/bin/python benchmarks/masking_20mp.py [--seed 1000] [--repeat 3]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from independent_masks import enclosed_background, make_view  # noqa: E402
from masking import otsu_mask  # noqa: E402

from scant_core.evaluate import iou  # noqa: E402
from scant_core.masking import mask_image  # noqa: E402
from scant_core.masking.matting import soft_alpha  # noqa: E402


def best(fn, repeat: int) -> tuple[float, float]:
    """The best wall time and the best CPU time (all threads) of ``repeat`` runs: on a shared machine
    the CPU time says more."""
    times, cpu = [], []
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        fn()
        times.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return min(times), min(cpu)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    view = make_view(args.seed, (1368, 912))
    image = cv2.resize(view.image, (5472, 3648), interpolation=cv2.INTER_CUBIC)
    mask_image(image[:64, :64].copy())  # imports and first-call set-up outside the timing
    mask = mask_image(image).mask
    # Scored too, against the coverage enlarged alike (>= 1/2): its edges are four times softer than a
    # camera's, which the enclosed-dome rule must allow for (MaskOptions.pocket_sharpness).
    truth = cv2.resize(view.coverage, (5472, 3648), interpolation=cv2.INTER_LINEAR) >= 0.5
    enclosed = enclosed_background(truth)
    print(f"scant mask: IoU {iou(mask > 0, truth):.4f}, enclosed-background recall "
          f"{float((mask[enclosed] == 0).mean()):.4f}")
    rows = {"scant mask": best(lambda: mask_image(image), args.repeat),
            "scant soft alpha (cut-out)": best(lambda: soft_alpha(image, mask), args.repeat),
            "Otsu baseline": best(lambda: otsu_mask(image), args.repeat)}
    base = rows["Otsu baseline"][0]
    print("| step, 5472 x 3648 | s | CPU s | vs Otsu |\n|---|---|---|---|")
    for name, (s, c) in rows.items():
        print(f"| {name} | {s:.2f} | {c:.2f} | {s / base:.1f}x |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
