"""Benchmark: scant's masking beside Otsu and GrabCut on two worlds in one run.

* the independent world (``benchmarks/independent_masks.py``, drawn without scant_core.synthetic:
  crossing legs enclosing dome, sub-pixel hairs, a semi-transparent wing, highlights, dust,
  uneven light and dark vignetted corners; normal, pale-on-pale and dark-on-dark); truth:
  coverage >= 0.5 from a 4x rendering;
* today's project world (``random_view``, benchmark seed 31 as in ``benchmarks/masking.py``);
  truth: coverage >= 1/2, estimated with up to 8 x 8 rays a pixel (``SyntheticCamera.coverage``;
  ``--project-old-truth N``: also scored against the truth before 2026-12-22, a pixel any of 2 x 2
  rays hits).

Columns: IoU; boundary F within 1 px; thin-structure recall (legs and antennae); enclosed-
background recall (truth background not reachable from the border through background, more
than 1 px from the specimen: the share that stays background); outline bias (predicted minus
true area per unit of outline length, px: positive = too wide) and mean outline distance (px,
symmetric, pixel outlines), both counting only predicted pixels within 8 px of the true
specimen (what lies farther, dark corners or dust, is counted by IoU and by "far px", the
predicted pixels farther than that per image); membrane recall (the share of the bare wing
membrane's pixels, truth ``wing`` >= 0.5, in the mask) and membrane IoU (of scant's membrane label,
``masks/<view>.membrane.png``, against that truth; independent world only: the project world's
wings are opaque); seconds per image.

    .venv/bin/python benchmarks/masking_worlds.py [--views 6] [--chroma-views 4] [--project-views 6] [--size 1280x960]
        [--seed 1000] [--per-view] [--breakdown] [--project-old-truth N] [--methods scant,Otsu]

scant is given each view's camera tone curve (MaskOptions.gamma: the project world's views are
encoded linear ** gamma, 0.45-1; the independent world is drawn in linear light).

``--breakdown`` adds, per view, scant's wrong pixels by kind: extra pixels in enclosed background,
within 1.5 px of the true outline, 1.5-8 px from it (hairs, junctions), farther (dark corners, dust),
and missed pixels.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from independent_masks import enclosed_background, make_view  # noqa: E402
from masking import BENCH_SEED, grabcut_mask, otsu_mask  # noqa: E402

from scant_core.evaluate import boundary_f_score, iou, recall, thin_mask  # noqa: E402
from scant_core.masking import MaskOptions, mask_image  # noqa: E402


def _outline(m: np.ndarray) -> np.ndarray:
    m = (m > 0).astype(np.uint8)
    return m & ~cv2.erode(m, cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3)), borderType=cv2.BORDER_REPLICATE)


def outline_length(truth: np.ndarray) -> float:
    cnts, _ = cv2.findContours(truth.astype(np.uint8), cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
    return float(sum(cv2.arcLength(c, True) for c in cnts))


def outline_bias(pred: np.ndarray, truth_area: float, length: float) -> float:
    """(predicted area - true area) / outline length: how much too wide every outline is, px."""
    return float((np.count_nonzero(pred) - truth_area) / max(length, 1.0))


def outline_distance(pred: np.ndarray, truth: np.ndarray) -> float:
    """Mean distance between the two pixel outlines (both ways), px."""
    bp, bt = _outline(pred), _outline(truth)
    if not bp.any() or not bt.any():
        return float("inf")
    dt = cv2.distanceTransform((bt == 0).astype(np.uint8), cv2.DIST_L2, 5)
    dp = cv2.distanceTransform((bp == 0).astype(np.uint8), cv2.DIST_L2, 5)
    return 0.5 * float(dt[bp > 0].mean() + dp[bt > 0].mean())


NEAR_PX = 8  # outline metrics count only pixels this close to the true outline


def scores(pred, truth, thin, truth_area, length, wing=None, membrane=None, has_label=False) -> dict:
    pred = pred > 0
    enc = enclosed_background(truth)
    # Errors farther than NEAR_PX from the specimen (dark corners, dust) are not outline errors:
    # IoU counts them; the outline columns do not.
    near = cv2.dilate(truth.astype(np.uint8), np.ones((2 * NEAR_PX + 1,) * 2, np.uint8)) > 0
    pn = pred & near
    return {"iou": iou(pred, truth), "boundary_f1": boundary_f_score(pred, truth, 1.0),
            "thin_recall": recall(pred, thin & truth),
            "enclosed_recall": float((~pred[enc]).mean()) if enc.any() else 1.0,
            "bias_px": outline_bias(pn, truth_area, length), "outline_px": outline_distance(pn, truth),
            "far_px": int(np.count_nonzero(pred & ~near)),
            "membrane_recall": float(pred[wing].mean()) if wing is not None and wing.any() else float("nan"),
            # Only scant writes a membrane label; a view where it found none scores 0.
            "membrane_iou": (iou(membrane > 0, wing) if membrane is not None else 0.0)
            if wing is not None and wing.any() and has_label else float("nan")}


METHODS = {
    # Each takes the image and its camera's tone curve (ScanConfig.camera.gamma; 1 on the independent world).
    "scant": lambda img, g: mask_image(img, MaskOptions(gamma=g)),  # the MaskResult: mask and membrane label
    # The same without the membrane step (issue 19: membranes kept whole and labelled apart).
    "scant without the membrane step": lambda img, g: mask_image(img, MaskOptions(gamma=g, membrane=None)).mask,
    # What mask_image did before issue 19's masking fixes: a quarter of the local contrast, and
    # holes under min_hole_fraction filled whatever their colour.
    "scant before (edge_fraction 0.25, holes by size)":
        lambda img, g: mask_image(img, MaskOptions(edge_fraction=0.25, enclosed_min_px=0)).mask,
    # The share of the contrast taken on the encoded values, the camera's tone curve ignored (as before
    # 2026-12-22; the same on the independent world, drawn in linear light).
    "scant, tone curve ignored": lambda img, g: mask_image(img).mask,
    # The outline at the half-coverage point (MaskOptions.edge_fraction 0.5, in linear light): IoU >= 0.98
    # on both worlds against coverage >= 1/2; the default since 2026-12-22, when the scan's
    # ground_truth/masks became coverage >= 1/2 too (docs/masking.md, "One outline share").
    "scant, outline at half coverage (edge_fraction 0.5)":
        lambda img, g: mask_image(img, MaskOptions(gamma=g, edge_fraction=0.5)),
    "scant, half coverage, tone curve ignored": lambda img, g: mask_image(img, MaskOptions(edge_fraction=0.5)).mask,
    # The same without the dome-rim rule (MaskOptions.rim_max_sine): dark frame corners as before.
    "scant without the rim rule": lambda img, g: mask_image(img, MaskOptions(gamma=g, rim_max_sine=0.0)).mask,
    # The same pipeline with the learned edge forest for the outline (the default thresholds the distance).
    "scant with the edge forest": lambda img, g: mask_image(img, MaskOptions(gamma=g, detector="forest")).mask,
    # The background model forced to the dome's (the default is auto: chroma on a saturated screen).
    "scant, background: dome": lambda img, g: mask_image(img, MaskOptions(gamma=g, background="dome")).mask,
    "Otsu on dome distance": lambda img, g: otsu_mask(img),
    "GrabCut from Otsu": lambda img, g: grabcut_mask(img),
}


def independent_world(n: int, size, variant: str | None = None, first_seed: int = 1000):
    out = []
    for i in range(n):
        v = make_view(first_seed + i, size, variant)
        out.append((v.image, v.truth, thin_mask(v.labels, v.label_names), float(v.coverage.sum()), v.variant,
                    v.wing >= 0.5, 1.0))  # drawn in linear light
    return out


def project_world(n: int, size, old_truth: bool = False):
    """Today's world; truth: the pixels the specimen covers at least half of, as the independent
    world's, or (``old_truth``) every pixel any of 2 x 2 rays hits."""
    from scant_core.masking.train import random_view

    rng = np.random.default_rng(BENCH_SEED)
    out = []
    for i in range(n):
        img, mask, labels, names, cfg, cov = random_view(rng, i, BENCH_SEED, size, with_coverage=True,
                                                         truth_level=None if old_truth else 0.5)
        truth = mask > 0
        area = float(truth.sum()) if old_truth else float(cov.sum())  # the rendered coverage's area
        # Each view's camera encodes linear ** gamma (0.45-1); scan.yaml says so, and so does it here.
        out.append((img, truth, thin_mask(labels, names), area, "project", None, cfg.camera.gamma))
    return out


def breakdown(views, method) -> str:
    """A markdown table of ``method``'s wrong pixels by kind, one row per view."""
    lines = ["", "| view | IoU | extra: enclosed bg | extra: <= 1.5 px | extra: 1.5-8 px | extra: farther | missed |",
             "|---|---|---|---|---|---|---|"]
    for k, (img, truth, *rest) in enumerate(views):
        m = method(img, rest[-1])
        pred = (m.mask if hasattr(m, "mask") else m) > 0
        extra = pred & ~truth
        enc = enclosed_background(truth, 0.0)
        away = cv2.distanceTransform((~truth).astype(np.uint8), cv2.DIST_L2, 5)
        kinds = [extra & enc, extra & ~enc & (away <= 1.5), extra & ~enc & (away > 1.5) & (away <= NEAR_PX),
                 extra & ~enc & (away > NEAR_PX), ~pred & truth]
        counts = " | ".join(str(int(x.sum())) for x in kinds)
        lines.append(f"| {k} ({rest[2]}) | {iou(pred, truth):.4f} | {counts} |")
    return "\n".join(lines)


def run(views, methods):
    rows = {}
    for name, fn in methods.items():
        per, times = [], []
        for img, truth, thin, area, _, wing, gamma in views:
            t0 = time.perf_counter()
            m = fn(img, gamma)
            times.append(time.perf_counter() - t0)
            label = hasattr(m, "mask")  # a MaskResult, with the membrane label
            m, membrane = (m.mask, m.membrane) if label else (m, None)
            per.append(scores(m, truth, thin, area, outline_length(truth), wing, membrane, label))
        rows[name] = {k: float(np.mean([s[k] for s in per])) for k in per[0]}
        rows[name]["min_iou"] = float(np.min([s["iou"] for s in per]))
        rows[name]["seconds"] = float(np.median(times))
        rows[name]["per_view"] = per
    return rows


COLS = (("IoU", "iou", "{:.4f}"), ("min IoU", "min_iou", "{:.4f}"), ("boundary F (1 px)", "boundary_f1", "{:.4f}"),
        ("thin recall", "thin_recall", "{:.4f}"), ("enclosed bg recall", "enclosed_recall", "{:.4f}"),
        ("outline bias px", "bias_px", "{:+.2f}"), ("outline dist px", "outline_px", "{:.2f}"),
        ("far px", "far_px", "{:.0f}"), ("membrane recall", "membrane_recall", "{:.4f}"),
        ("membrane IoU", "membrane_iou", "{:.3f}"), ("s / image", "seconds", "{:.2f}"))


def markdown(title: str, rows: dict) -> str:
    lines = [title, "", "| method | " + " | ".join(c[0] for c in COLS) + " |", "|---" * (len(COLS) + 1) + "|"]
    for name, r in rows.items():
        lines.append(f"| {name} | " + " | ".join("–" if np.isnan(r[k]) else fmt.format(r[k]) for _, k, fmt in COLS)
                     + " |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=6, help="independent views (normal, pale, dark in turn)")
    ap.add_argument("--size", default="1280x960")
    ap.add_argument("--project-views", type=int, default=6)
    ap.add_argument("--chroma-views", type=int, default=4, help="independent views on a green screen with cast "
                    "shadows (variant chroma)")
    ap.add_argument("--project-size", default="1024x768")
    ap.add_argument("--project-old-truth", type=int, default=0, metavar="N",
                    help="also N project views scored against the truth before 2026-12-22 (any of 2 x 2 rays)")
    ap.add_argument("--per-view", action="store_true")
    ap.add_argument("--breakdown", action="store_true", help="scant's wrong pixels by kind, per view")
    ap.add_argument("--seed", type=int, default=1000, help="the independent world's first seed (a second set, "
                    "never tuned on: 7000)")
    ap.add_argument("--methods", default="", help="only the methods whose names contain one of these "
                    "comma-separated words (quick runs)")
    args = ap.parse_args()
    words = [w for w in args.methods.split(",") if w]
    methods = {k: f for k, f in METHODS.items() if not words or any(w in k for w in words)}
    size = tuple(int(v) for v in args.size.split("x"))
    psize = tuple(int(v) for v in args.project_size.split("x"))
    mask_image(np.full((64, 64, 3), 200, np.uint8))  # load the forest outside the timing
    t0 = time.perf_counter()
    worlds = [(f"independent world, {args.views} views at {size[0]} x {size[1]}, seeds {args.seed}..",
               independent_world(args.views, size, first_seed=args.seed))]
    if args.chroma_views:
        worlds.append((f"independent world on a green screen with cast shadows, {args.chroma_views} views at "
                       f"{size[0]} x {size[1]}", independent_world(args.chroma_views, size, "chroma", args.seed)))
    if args.project_views:
        worlds.append((f"project world (random_view, seed {BENCH_SEED}), {args.project_views} views at "
                       f"{psize[0]} x {psize[1]}", project_world(args.project_views, psize)))
    if args.project_old_truth:
        worlds.append((f"project world scored against the old truth (any of 2 x 2 rays), {args.project_old_truth} "
                       f"views at {psize[0]} x {psize[1]}", project_world(args.project_old_truth, psize, True)))
    print(f"rendered in {time.perf_counter() - t0:.0f} s", flush=True)
    for title, views in worlds:
        rows = run(views, methods)
        print()
        print(markdown(title + ":", rows))
        if args.breakdown:
            print(breakdown(views, METHODS["scant"]))
        if args.per_view:
            for name, r in rows.items():
                print(name, [(v[4], round(s["iou"], 4), round(s["enclosed_recall"], 3), round(s["bias_px"], 2))
                             for v, s in zip(views, r["per_view"])])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
