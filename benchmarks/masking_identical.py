"""Check: a change to masking's speed leaves every mask the same, pixel for pixel.

Draws the views once (cached under ``--cache``): the digest test's image, the 20 MP benchmark view
(benchmarks/masking_20mp.py), and benchmarks/masking_worlds.py's three worlds (independent, green
screen, project world, each view with its camera's tone curve). Then masks them all with two
scant_core trees, each in its own process: ``--old`` (for example ``git archive HEAD scant_core |
tar -x -C /tmp/old_speed``) and this checkout, at every ``--fractions`` share (MaskOptions.
edge_fraction), and compares the masks and membrane labels with ``np.array_equal``. Exit status 1
if any differs.

    .venv/bin/python benchmarks/masking_identical.py --old /tmp/old_speed [--fractions 0.3,0.5]
        [--views 6 --chroma-views 4 --project-views 6] [--no-20mp]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def draw(args) -> dict[str, tuple[np.ndarray, float]]:
    """name -> (image, camera gamma)."""
    import cv2

    sys.path.insert(0, str(REPO))
    sys.path.insert(0, str(REPO / "benchmarks"))
    sys.path.insert(0, str(REPO / "tests"))
    from masking_worlds import independent_world, project_world
    from test_output_digests import _dome_image

    views = {"digest": (_dome_image(), 1.0)}
    size = (1280, 960)
    for i, v in enumerate(independent_world(args.views, size, first_seed=1000)):
        views[f"independent_{i}"] = (v[0], v[-1])
    for i, v in enumerate(independent_world(args.chroma_views, size, "chroma", 1000)):
        views[f"chroma_{i}"] = (v[0], v[-1])
    for i, v in enumerate(project_world(args.project_views, (1024, 768))):
        views[f"project_{i}"] = (v[0], v[-1])
    if args.big:
        from independent_masks import make_view

        view = make_view(1000, (1368, 912))
        views["20mp"] = (cv2.resize(view.image, (5472, 3648), interpolation=cv2.INTER_CUBIC), 1.0)
    return views


def mask_all(root: str, cache: str, fractions: str, out: str) -> None:
    """In a process of its own: mask every cached view with the scant_core under ``root``."""
    sys.path.insert(0, root)
    from scant_core.masking import MaskOptions, mask_image

    import scant_core

    assert Path(scant_core.__file__).resolve().is_relative_to(Path(root).resolve()), scant_core.__file__
    data = np.load(cache)
    results, seconds = {}, 0.0
    for name in data.files:
        if name.endswith("__gamma"):
            continue
        image, gamma = data[name], float(data[name + "__gamma"])
        for f in fractions.split(","):
            t = time.process_time()
            r = mask_image(image, MaskOptions(gamma=gamma, edge_fraction=float(f)))
            seconds += time.process_time() - t
            results[f"{name}@{f}"] = np.packbits(r.mask > 0)
            results[f"{name}@{f}__membrane"] = np.packbits(r.membrane > 0) if r.membrane is not None else np.zeros(0)
    np.savez(out, **results)
    print(f"{root}: {len(results) // 2} masks, {seconds:.1f} CPU s", flush=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old", required=True, help="a scant_core tree to compare with (its parent folder)")
    ap.add_argument("--new", default=str(REPO), help="the tree under test (default: this checkout)")
    ap.add_argument("--fractions", default="0.3,0.5")
    ap.add_argument("--views", type=int, default=6)
    ap.add_argument("--chroma-views", type=int, default=4)
    ap.add_argument("--project-views", type=int, default=6)
    ap.add_argument("--no-20mp", dest="big", action="store_false")
    ap.add_argument("--cache", default="/tmp/masking_identical_views.npz")
    ap.add_argument("--_mask", nargs=3, metavar=("ROOT", "CACHE", "OUT"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args._mask:
        mask_all(args._mask[0], args._mask[1], args.fractions, args._mask[2])
        return 0
    cache = Path(args.cache)
    if not cache.is_file():
        views = draw(args)
        arrays = {k: v[0] for k, v in views.items()} | {k + "__gamma": np.float64(v[1]) for k, v in views.items()}
        np.savez(cache, **arrays)
    outs = []
    for tag, root in (("old", args.old), ("new", args.new)):
        out = cache.with_name(cache.stem + f"_{tag}.npz")
        subprocess.run([sys.executable, __file__, "--old", args.old, "--fractions", args.fractions,
                        "--_mask", root, str(cache), str(out)], check=True)
        outs.append(np.load(out))
    old, new = outs
    differ = [k for k in old.files if k not in new.files or not np.array_equal(old[k], new[k])]
    masks = [k for k in old.files if not k.endswith("__membrane")]
    for k in masks:
        same = k not in differ and k + "__membrane" not in differ
        print(f"{k:24s} {'same' if same else 'DIFFERENT'}")
    print(f"{len(masks) - len({k.split('__')[0] for k in differ})} of {len(masks)} masks (and membrane labels) "
          "identical")
    return 1 if differ else 0


if __name__ == "__main__":
    raise SystemExit(main())
