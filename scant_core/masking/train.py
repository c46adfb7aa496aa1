"""Train the edge forest on synthetic scans with known outlines.

    python -m scant_core.masking.train [--seed 0] [--images 48] [--independent 0] [--out scant_core/masking/edge_forest.yml.gz]

Every training image is a different procedural specimen (seed, size, with or
without wings, sometimes gauge blocks) seen from a random gimbal pose, on a
dome of random brightness and gradient, at a random exposure, gamma and
white balance, with sensor noise and a little residual blur such as an EDOF
image has. Labels are the true outline: the two-pixel band where the
ground-truth mask changes, coverage >= 1/2 (``--truth-level``, up to 8 x 8 rays a
pixel on the outline; ``any``: every pixel any of 2 x 2 rays hits, the truth the
shipped forest was trained on before 2026-12-22). Positive and
negative candidates are sampled in equal numbers. The same seed gives the
same images, samples and forest; the seeds of the masking tests and the
benchmark are outside the training range.

``--independent N`` adds N views of the independent mask world (``benchmarks/independent_masks.py``,
drawn without scant_core.synthetic: crossing legs, sub-pixel hairs, a semi-transparent wing,
highlights, dust, vignetted corners, pale-on-pale and dark-on-dark), seeds from
:data:`INDEPENDENT_SEED_BASE`, outside the benchmark's (1000...) and the tests' (2000...). It needs a
source checkout (the benchmarks folder).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..config import ScanConfig
from .background import fit_background, relative_distance
from .edges import FEATURES, MODEL_NOTE, MODEL_PATH, edge_features

TRAIN_SEED_BASE = 100_000  # specimen seeds used for training start here
INDEPENDENT_SEED_BASE = 50_000  # independent-world seeds used for training start here


@dataclass
class TrainOptions:
    seed: int = 0
    images: int = 48
    samples_per_class: int = 2500
    trees: int = 40
    max_depth: int = 12
    min_samples: int = 10
    independent: int = 0  # views of the independent mask world (benchmarks/independent_masks.py) added
    # The truth the labels follow: coverage >= this share (the masks' and the scan's ground_truth/masks);
    # None: every pixel any of 2 x 2 rays hits (the shipped forest's, trained before 2026-12-22).
    truth_level: float | None = 0.5


def random_view(rng: np.random.Generator, index: int, seed: int, size: tuple[int, int] | None = None,
                with_coverage: bool = False, truth_level: float | None = 0.5):
    """One synthetic view: 8-bit RGB image, ground-truth mask and labels, label names, config; and,
    ``with_coverage``, the share of each pixel the specimen covers as rendered (float32) last.

    The truth is the pixels the specimen covers at least ``truth_level`` of (up to 8 x 8 rays a pixel,
    ``SyntheticCamera.coverage``; 1/2, as the scan's ``ground_truth/masks``), or with ``truth_level=None``
    every pixel any of 2 x 2 rays hits (the scan's ``ground_truth/silhouettes``, and the shipped edge
    forest's training labels). The labels are the nearest surface's on that truth."""
    from ..synthetic import SyntheticCamera

    cfg = ScanConfig()
    sim = cfg.simulation
    sim.seed = TRAIN_SEED_BASE + seed * 1000 + index
    sim.scene = "gauge_blocks" if rng.random() < 0.1 else "arthropod"
    sim.length_mm = float(rng.uniform(10, 28))
    sim.wings = bool(rng.random() < 0.6)
    sim.dome_radiance = float(rng.uniform(0.55, 1.0))
    sim.dome_gradient = float(rng.uniform(-0.08, 0.15))
    cam = cfg.camera
    choice = [(640, 480), (800, 600), (1024, 768)][int(rng.integers(0, 3))]
    cam.width_px, cam.height_px = size or choice
    if size:  # same field of view at any resolution: the sensor keeps its size
        cam.sensor_height_mm = cam.sensor_width_mm * size[1] / size[0]
    cam.exposure_us = float(rng.uniform(16000, 42000))
    cam.gamma = float(rng.uniform(0.45, 1.0))
    cam.white_balance.red = float(rng.uniform(0.85, 1.2))
    cam.white_balance.blue = float(rng.uniform(0.85, 1.2))
    cfg = ScanConfig.model_validate(cfg.model_dump())
    sc = SyntheticCamera(cfg)
    x, y = float(rng.uniform(-45, 45)), float(rng.uniform(0, 360))
    z = float(rng.uniform(cfg.scan.z.min_mm, cfg.scan.z.max_mm))
    pin = sc.camera(x, y, z)
    tr = sc.trace(pin)
    lin = sc._background * (1.0 - tr.alpha[:, :, None]) + tr.radiance
    blur = float(rng.uniform(0.0, 0.9))
    if blur > 0.2:
        lin = cv2.GaussianBlur(lin, (0, 0), blur)
    img = sc.expose(lin, rng)
    mask, _, labels = sc.coverage(pin, samples=2, level=truth_level)
    if with_coverage:
        return img, mask, labels, sc.specimen.label_names, cfg, tr.alpha
    return img, mask, labels, sc.specimen.label_names, cfg


def outline_band(mask: np.ndarray) -> np.ndarray:
    """Pixels on either side of the silhouette's edge (4-neighbourhood)."""
    m = mask.astype(np.uint8)
    cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
    return (cv2.dilate(m, cross) != cv2.erode(m, cross))


def view_samples(img: np.ndarray, mask: np.ndarray, rng: np.random.Generator, per_class: int,
                 clahe_clip: float = 1.0, clahe_tiles: int = 7):
    bg = fit_background(img)
    dist = relative_distance(img, bg)
    thr = max(1.25 * bg.noise, 0.03)
    feats, cand = edge_features(img, bg.image, dist, thr, clahe_clip, clahe_tiles)
    band = outline_band(mask)
    out_x, out_y = [], []
    for label, sel in ((1, cand & band), (0, cand & ~band)):
        idx = np.flatnonzero(sel.ravel())
        if len(idx) == 0:
            continue
        pick = rng.choice(idx, size=min(per_class, len(idx)), replace=False)
        out_x.append(feats.reshape(-1, len(FEATURES))[pick])
        out_y.append(np.full(len(pick), label, np.int32))
    return np.concatenate(out_x), np.concatenate(out_y), float((band & ~cand).sum() / max(band.sum(), 1))


def train(opts: TrainOptions, out: Path = MODEL_PATH, log=print) -> dict:
    t0 = time.perf_counter()
    rng = np.random.default_rng(opts.seed)
    xs, ys, missed = [], [], []
    for i in range(opts.images):
        img, mask, *_ = random_view(rng, i, opts.seed, truth_level=opts.truth_level)
        x, y, miss = view_samples(img, mask, rng, opts.samples_per_class)
        xs.append(x)
        ys.append(y)
        missed.append(miss)
        log(f"image {i + 1}/{opts.images}: {len(y)} samples")
    if opts.independent:
        make_view = _independent_world()
        for i in range(opts.independent):
            v = make_view(INDEPENDENT_SEED_BASE + opts.seed * 1000 + i)
            x, y, miss = view_samples(v.image, v.truth, rng, opts.samples_per_class)
            xs.append(x)
            ys.append(y)
            missed.append(miss)
            log(f"independent image {i + 1}/{opts.independent} ({v.variant}): {len(y)} samples")
    X = np.concatenate(xs).astype(np.float32)
    Y = np.concatenate(ys).astype(np.int32)
    cv2.setRNGSeed(opts.seed)  # the forest's bootstrap and feature draws
    model = cv2.ml.RTrees_create()
    model.setMaxDepth(opts.max_depth)
    model.setMinSampleCount(opts.min_samples)
    model.setActiveVarCount(4)
    model.setCalculateVarImportance(True)
    model.setTermCriteria((cv2.TERM_CRITERIA_MAX_ITER, opts.trees, 0))
    model.train(X, cv2.ml.ROW_SAMPLE, Y)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    model.save(str(out))
    _, pred = model.predict(X)
    importance = model.getVarImportance().ravel()
    note = {
        "features": list(FEATURES),
        "trained_with": f"python -m scant_core.masking.train --seed {opts.seed} --images {opts.images}"
                        + (f" --independent {opts.independent}" if opts.independent else "")
                        + f" --truth-level {'any' if opts.truth_level is None else opts.truth_level}",
        "options": opts.__dict__,
        "data": f"{opts.images} synthetic views (scant_core.synthetic): arthropods with seeds "
                f"{TRAIN_SEED_BASE + opts.seed * 1000}..{TRAIN_SEED_BASE + opts.seed * 1000 + opts.images - 1} "
                "(10 % gauge blocks), 10-28 mm, wings in 60 %, random gimbal pose, dome radiance 0.55-1.0 "
                "and gradient -0.08..0.15, exposure 16-42 ms, gamma 0.45-1.0, white balance 0.85-1.2, "
                "sensor noise, residual blur sigma 0-0.9 px; 640x480 to 1024x768; labels: the outline of "
                + ("every pixel any of 2 x 2 rays hits" if opts.truth_level is None
                   else f"coverage >= {opts.truth_level}")
                + (f"; and {opts.independent} views of the independent mask world (benchmarks/independent_masks.py, "
                   f"seeds {INDEPENDENT_SEED_BASE + opts.seed * 1000}.., 1280x960)" if opts.independent else ""),
        "samples": int(len(Y)), "outline_samples": int(Y.sum()),
        "training_accuracy": round(float((pred.ravel() == Y).mean()), 4),
        "outline_outside_candidates": round(float(np.mean(missed)), 4),
        "importance": {f: round(float(v), 4) for f, v in zip(FEATURES, importance)},
        "seconds": round(time.perf_counter() - t0, 1),
        "size_bytes": out.stat().st_size,
    }
    out.with_name(out.name.replace(".yml.gz", ".json")).write_text(json.dumps(note, indent=1))
    return note


def _independent_world():
    """``make_view`` of benchmarks/independent_masks.py, from the source checkout this module is in."""
    import sys

    bench = Path(__file__).resolve().parents[2] / "benchmarks"
    if not (bench / "independent_masks.py").is_file():
        raise SystemExit(f"{bench}/independent_masks.py: not found; --independent needs scant's source checkout")
    sys.path.insert(0, str(bench))
    from independent_masks import make_view

    return make_view


def _truth_level(text: str) -> float:
    try:
        level = float(text)
    except ValueError:
        level = -1.0
    if not 0 < level < 1:
        raise SystemExit(f"--truth-level {text}: a share between 0 and 1 (0.5: half covered), or 'any'")
    return level


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--images", type=int, default=TrainOptions.images)
    ap.add_argument("--trees", type=int, default=TrainOptions.trees)
    ap.add_argument("--independent", type=int, default=TrainOptions.independent,
                    help="also this many views of the independent mask world (a source checkout's benchmarks/)")
    ap.add_argument("--truth-level", default=str(TrainOptions.truth_level),
                    help="labels: the outline of coverage >= this share; 'any': of every pixel any of 2 x 2 rays "
                         "hits (how the shipped forest was trained)")
    ap.add_argument("--out", type=Path, default=MODEL_PATH)
    args = ap.parse_args(argv)
    level = None if args.truth_level == "any" else _truth_level(args.truth_level)
    note = train(TrainOptions(seed=args.seed, images=args.images, trees=args.trees, independent=args.independent,
                              truth_level=level), args.out)
    print(json.dumps({k: note[k] for k in ("samples", "training_accuracy", "size_bytes", "seconds")}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())


__all__ = ["TrainOptions", "train", "random_view", "outline_band", "MODEL_NOTE"]
