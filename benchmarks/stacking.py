"""Benchmark: focus stacking against Hugin (align_image_stack + enfuse) and a plain baseline, same run.

For each stack size it renders a synthetic focus stack of one view (and its
all-in-focus ground truth), then runs, each in its own process so that peak
RSS is that tool's alone:

* scant, generic (its own alignment, no scan geometry): ``scant stack`` on the files;
* scant with the scan geometry (each slice's known magnification), as
  ``scant process`` runs it on a project;
* a plain NumPy/OpenCV baseline: ECC neighbour alignment, argmax of
  Gaussian-smoothed Laplacian energy, Laplacian-pyramid blend of the hard
  masks, everything in memory;
* Hugin ``align_image_stack -m -x -y -c 100`` + ``enfuse --exposure-weight=0
  --saturation-weight=0 --contrast-weight=1 --hard-mask --contrast-edge-scale=1``
  (installed with apt when run as root);
* decoding the files only (the floor).

PSNR and SSIM are measured against the ground truth inside the rectangle
every slice covers; "edge PSNR" in a band around depth discontinuities,
where halos live.

    .venv/bin/python benchmarks/stacking.py --sizes 2mp:30
    .venv/bin/python benchmarks/stacking.py --sizes 2mp:30,20mp:30 --memory 20mp:50

Hugin is stopped after ``--hugin-timeout`` seconds (its time is then a lower bound, and so is
every ratio against it); ``--stacks DIR`` keeps the rendered stacks for the next run (delete
it when the synthetic scanner changes: the stacks are not re-checked against it).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

SIZES = {"2mp": (1728, 1152), "20mp": (5472, 3648), "vga": (640, 480)}


# --------------------------------------------------------------------------- the plain baseline


def baseline(files: list[str], out: str, ref: int) -> None:
    imgs = [cv2.imread(f)[:, :, ::-1].astype(np.float32) for f in files]
    greys = [cv2.cvtColor(i, cv2.COLOR_RGB2GRAY) / 255.0 for i in imgs]
    h, w = greys[0].shape
    warps = [np.eye(3) for _ in imgs]
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-5)
    for k in range(len(imgs)):  # neighbour pairs, chained towards the reference
        if k == ref:
            continue
        step = 1 if k < ref else -1
        nb = k + step
        W = np.eye(2, 3, dtype=np.float32)
        try:
            _, W = cv2.findTransformECC(greys[k], greys[nb], W, cv2.MOTION_AFFINE, crit, None, 5)
        except cv2.error:
            pass
        warps[k] = np.vstack([W, [0, 0, 1]])
    order = sorted(range(len(imgs)), key=lambda k: abs(k - ref))
    for k in order:  # compose: k -> neighbour -> ... -> ref
        if k != ref:
            step = 1 if k < ref else -1
            warps[k] = warps[k + step] @ warps[k] if k + step != ref else warps[k]
    aligned = [i if k == ref else cv2.warpAffine(i, warps[k][:2].astype(np.float32), (w, h), flags=cv2.INTER_LINEAR,
                                                 borderMode=cv2.BORDER_REFLECT) for k, i in enumerate(imgs)]
    energy = np.stack([cv2.GaussianBlur(cv2.Laplacian(cv2.cvtColor(a, cv2.COLOR_RGB2GRAY), cv2.CV_32F) ** 2,
                                        (0, 0), 2.0) for a in aligned])
    idx = energy.argmax(0)
    levels = int(np.log2(min(h, w) / 32))
    acc = None
    for k, a in enumerate(aligned):
        m = (idx == k).astype(np.float32)
        g = [a]
        gm = [m]
        for _ in range(levels - 1):
            g.append(cv2.pyrDown(g[-1]))
            gm.append(cv2.pyrDown(gm[-1]))
        lap = [g[i] - cv2.pyrUp(g[i + 1], dstsize=(g[i].shape[1], g[i].shape[0])) for i in range(levels - 1)] + [g[-1]]
        c = [lp * mm[..., None] for lp, mm in zip(lap, gm)]
        acc = c if acc is None else [x + y for x, y in zip(acc, c)]
    img = acc[-1]
    for lp in reversed(acc[:-1]):
        img = cv2.pyrUp(img, dstsize=(lp.shape[1], lp.shape[0])) + lp
    cv2.imwrite(out, np.clip(np.rint(img), 0, 255).astype(np.uint8)[:, :, ::-1])


# --------------------------------------------------------------------------- measuring


class Stopped(Exception):
    """A command ran past its time limit and was stopped (with everything it started)."""


def run_measured(cmd: list[str], env=None, timeout: float | None = None) -> tuple[float, float]:
    """Wall time (s) and peak RSS (MB) of a command.

    Measured by /usr/bin/time around it: a child forked straight from this
    (large) Python process would count the parent's pages in its own peak.
    Past ``timeout`` seconds its whole process group is killed and Stopped raised.
    """
    timer = shutil.which("time") or "/usr/bin/time"
    t = time.perf_counter()
    proc = subprocess.Popen([timer, "-f", "%M", *cmd], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env=env, start_new_session=True)
    try:
        _, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, 9)
        proc.communicate()
        raise Stopped(cmd[0]) from None
    wall = time.perf_counter() - t
    if proc.returncode != 0:
        raise RuntimeError(f"{cmd[0]} failed: {err[-800:]}")
    return wall, int(err.strip().splitlines()[-1]) / 1024.0


def ensure_hugin() -> bool:
    if shutil.which("align_image_stack") and shutil.which("enfuse"):
        return True
    if os.geteuid() == 0 and shutil.which("apt-get"):
        subprocess.run(["apt-get", "install", "-y", "-q", "hugin-tools", "enfuse"], check=False,
                       stdout=subprocess.DEVNULL)
    return bool(shutil.which("align_image_stack") and shutil.which("enfuse"))


def render_stack(folder: Path, width: int, height: int, slices: int, seed: int = 0, reuse: bool = False):
    """A synthetic stack of one view in ``folder``: (config, files, reference, ground truth, depth).

    With ``reuse``, the ground truth and depth are saved beside the slices, and a folder that
    already holds them is read instead of rendered again (the renderer is deterministic).
    """
    from _scan_plans import grid_config

    from scant_core.project import write_image
    from scant_core.synthetic import SyntheticCamera

    cfg = grid_config(1, 1, slices, width, height)
    zs = cfg.slices()
    ref = len(zs) // 2
    names = [folder / f"z{z:+08.3f}.tif" for z in zs]
    if reuse and (folder / "gt.npy").exists() and all(n.exists() for n in names):
        return cfg, [str(n) for n in names], ref, np.load(folder / "gt.npy"), np.load(folder / "depth.npy")
    sc = SyntheticCamera(cfg)
    rng = np.random.default_rng(seed)
    x, y = 20.0, 60.0
    files = [str(write_image(n, sc.capture(x, y, z, rng).image)) for n, z in zip(names, zs)]
    gt = sc.all_in_focus(x, y, zs[ref])
    mask, depth, _ = sc.coverage(gt.trace.camera, samples=1)
    if reuse:
        np.save(folder / "gt.npy", gt.image)
        np.save(folder / "depth.npy", depth)
    return cfg, files, ref, gt.image, depth


def edge_band(depth: np.ndarray, px: int) -> np.ndarray:
    """Pixels within ``px`` of a depth discontinuity (> 1 mm) or the silhouette."""
    d = np.nan_to_num(depth, nan=1e4).astype(np.float32)
    k = np.ones((3, 3), np.uint8)
    jump = (cv2.dilate(d, k) - cv2.erode(d, k)) > 1.0
    return cv2.dilate(jump.astype(np.uint8), np.ones((2 * px + 1, 2 * px + 1), np.uint8)).astype(bool)


def scores(img, gt, valid, band) -> dict:
    from skimage.metrics import structural_similarity

    a, b = img.astype(np.float64), gt.astype(np.float64)
    err = (a - b) ** 2
    y0, y1, x0, x1 = valid
    ssim = structural_similarity(img[y0:y1, x0:x1], gt[y0:y1, x0:x1], channel_axis=2, data_range=255)
    sub = err[y0:y1, x0:x1]
    bsub = band[y0:y1, x0:x1]
    return {"psnr": 10 * np.log10(255**2 / sub.mean()), "ssim": ssim,
            "edge_psnr": 10 * np.log10(255**2 / sub[bsub].mean())}


def _say(row: dict) -> None:
    """One line per tool as soon as it is measured (a long run never loses what it has)."""
    print(f"  {row['tool']}: {row['wall']:.1f} s" + (f", {row['rss']:.0f} MB" if row.get("rss") else ""),
          file=sys.stderr, flush=True)


def bench_size(name: str, slices: int, tmp: Path, hugin: bool, memory_only: bool = False,
               hugin_timeout: float | None = None, reuse: bool = False) -> list[dict]:
    from scant_core.stacking import magnifications_for_stack

    w, h = SIZES[name]
    folder = tmp / f"{name}_{slices}"
    folder.mkdir(exist_ok=True)
    t = time.perf_counter()
    cfg, files, ref, gt, depth = render_stack(folder, w, h, slices, reuse=reuse)
    print(f"[{name} x {slices}] ready in {time.perf_counter() - t:.0f} s", file=sys.stderr)
    rows = []
    py = sys.executable
    t = time.perf_counter()
    for f in files:
        cv2.imread(f)
    rows.append({"tool": "decode only (floor)", "wall": time.perf_counter() - t, "rss": None})
    _say(rows[-1])

    ours = folder / "scant.tif"
    wall, rss = run_measured([py, "-m", "scant_core.cli", "stack", *files, "-o", str(ours), "--reference", str(ref),
                              "--record", str(folder / "scant.json")])
    rows.append({"tool": "scant stack (generic)", "wall": wall, "rss": rss, "out": ours})
    _say(rows[-1])
    rec = json.loads((folder / "scant.json").read_text())
    if not memory_only:
        mags = magnifications_for_stack(cfg.camera.focus_distance_mm,
                                        [cfg.hardware.geometry.pupil_distance.at(z) for z in cfg.slices()], ref)
        script = ("import sys, json; from scant_core.stacking import *; from scant_core.project import write_image; "
                  "a = json.loads(sys.argv[1]); r = focus_stack(a['files'], StackOptions(reference=a['ref'], "
                  "magnifications=a['mags'])); write_image(__import__('pathlib').Path(a['out']), r.edof)")
        geo = folder / "scant_geo.tif"
        wall, rss = run_measured([py, "-c", script, json.dumps({"files": files, "ref": ref, "mags": mags,
                                                                "out": str(geo)})])
        rows.append({"tool": "scant with scan geometry (scant process)", "wall": wall, "rss": rss, "out": geo})
        _say(rows[-1])
        base = folder / "baseline.tif"
        wall, rss = run_measured([py, str(Path(__file__)), "--run-baseline", str(base), str(ref), *files])
        rows.append({"tool": "plain baseline (ECC + argmax + pyramid)", "wall": wall, "rss": rss, "out": base})
        _say(rows[-1])
        if hugin:
            order = [files[ref]] + [f for i, f in enumerate(files) if i != ref]  # Hugin aligns to the first
            for old in folder.glob("ais_*.tif"):
                old.unlink()
            try:
                w1, r1 = run_measured(["align_image_stack", "-m", "-x", "-y", "-c", "100", "-a",
                                       str(folder / "ais_"), *order], timeout=hugin_timeout)
                aligned = sorted(str(p) for p in folder.glob("ais_*.tif"))
                enf = folder / "enfuse.tif"
                w2, r2 = run_measured(["enfuse", "--exposure-weight=0", "--saturation-weight=0",
                                       "--contrast-weight=1", "--hard-mask", "--contrast-edge-scale=1", "-o", str(enf),
                                       *aligned], timeout=None if hugin_timeout is None else hugin_timeout - w1)
                rows.append({"tool": "Hugin align_image_stack + enfuse", "wall": w1 + w2, "rss": max(r1, r2),
                             "out": enf})
            except Stopped as exc:
                # Its wall time is then a lower bound: every ratio against it is too.
                rows.append({"tool": f"Hugin align_image_stack + enfuse (stopped in {exc} at the limit)",
                             "wall": float(hugin_timeout), "rss": None, "stopped": True})
            _say(rows[-1])
    x0, y0, cw, ch = rec["common_rect"] or (0, 0, w, h)
    valid = (y0, y0 + ch, x0, x0 + cw)
    band = edge_band(depth, max(2, w // 400))
    for r in rows:
        if "out" in r:
            img = cv2.imread(str(r["out"]), cv2.IMREAD_COLOR)[:, :, ::-1]
            r.update(scores(img, gt, valid, band))
        r["size"] = f"{w}x{h} x {slices}"
    return rows


def print_table(rows: list[dict]) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title="focus stacking, one run")
    for c in ("stack", "tool", "wall s", "vs Hugin", "vs floor", "peak RSS MB", "PSNR dB", "SSIM", "edge PSNR dB"):
        t.add_column(c, justify="right" if c not in ("stack", "tool") else "left")
    by_size: dict[str, list[dict]] = {}
    for r in rows:
        by_size.setdefault(r["size"], []).append(r)
    for size, rs in by_size.items():
        hugin = next((r for r in rs if r["tool"].startswith("Hugin")), None)
        floor = next(r for r in rs if r["tool"].startswith("decode"))
        more = ">" if hugin and hugin.get("stopped") else ""  # a stopped Hugin: lower bounds
        for r in rs:
            t.add_row(size, r["tool"], f"{more}{r['wall']:.1f}" if r is hugin else f"{r['wall']:.1f}",
                      f"{more}{hugin['wall'] / r['wall']:.1f}x" if hugin else "",
                      f"{r['wall'] / floor['wall']:.1f}x",
                      f"{r['rss']:.0f}" if r.get("rss") else "",
                      f"{r['psnr']:.2f}" if "psnr" in r else "", f"{r['ssim']:.4f}" if "ssim" in r else "",
                      f"{r['edge_psnr']:.2f}" if "edge_psnr" in r else "")
    Console(width=170).print(t)


def main() -> int:
    if len(sys.argv) > 1 and sys.argv[1] == "--run-baseline":
        baseline(sys.argv[4:], sys.argv[2], int(sys.argv[3]))
        return 0
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="2mp:30", help="comma-separated SIZE:SLICES (sizes: 2mp, 20mp, vga)")
    ap.add_argument("--memory", default="", help="SIZE:SLICES stacks run for peak memory only (scant)")
    ap.add_argument("--no-hugin", action="store_true")
    ap.add_argument("--hugin-timeout", type=float, default=1800.0,
                    help="stop Hugin after this many seconds; its time is then reported as a lower bound")
    ap.add_argument("--stacks", help="keep the rendered stacks in this folder and reuse them in later runs")
    ap.add_argument("--json", help="write the rows here too")
    args = ap.parse_args()
    hugin = not args.no_hugin and ensure_hugin()
    rows = []
    jobs = [(s, False) for s in filter(None, args.sizes.split(","))] + \
        [(s, True) for s in filter(None, args.memory.split(","))]
    for spec, memory_only in jobs:
        name, n = spec.split(":")
        with tempfile.TemporaryDirectory() as tmp:  # one stack on disk at a time (unless --stacks)
            where = Path(args.stacks) if args.stacks else Path(tmp)
            where.mkdir(parents=True, exist_ok=True)
            rows += bench_size(name, int(n), where, hugin and not memory_only, memory_only=memory_only,
                               hugin_timeout=args.hugin_timeout, reuse=bool(args.stacks))
        print_table(rows)  # after every stack: a long run never loses what it measured
        if args.json:
            Path(args.json).write_text(json.dumps([{k: v for k, v in r.items() if k != "out"} for r in rows],
                                                  indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
