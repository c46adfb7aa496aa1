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
where halos live. A second table adds, on every stack, PSNR on the 20 %
most textured pixels, on the rest and in that edge band (each against the plain baseline), the
worst 32 x 32 block's RMS error and, on the independent stack
(``--independent``, benchmarks/independent_stack.py: made without the
synthetic scanner, with true transforms), the worst corner error of the slices in each
tool's output, and each ``scant stack`` run's wall and CPU against a decode floor measured
right before it.
``--compare DIR`` runs another version's scant_core too (before/after rows).

    .venv/bin/python benchmarks/stacking.py --sizes 2mp:30                 # + the independent 2 MP x 10
    .venv/bin/python benchmarks/stacking.py --sizes 2mp:30,20mp:30 --memory 20mp:50 --independent 2mp:10,20mp:30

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


def baseline(files: list[str], out: str, ref: int, warps_out: str | None = None) -> None:
    """ECC between neighbours (affine, full resolution) chained towards the reference, arg-max of
    the Gaussian-smoothed squared Laplacian, Laplacian-pyramid blend of the hard masks.

    Streamed (three reads per slice), so that 20 MP x 30 fits in memory; the arithmetic is the
    all-in-memory version's (until 2027-01 it held every slice, aligned copy and energy map at
    once: 20 GB at 20 MP x 30).
    """
    def read(k):
        return cv2.imread(files[k])[:, :, ::-1].astype(np.float32)

    def grey(k):
        return cv2.cvtColor(read(k), cv2.COLOR_RGB2GRAY) / 255.0

    n = len(files)
    h, w = cv2.imread(files[ref]).shape[:2]
    steps = {}
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-5)
    for side in (range(ref - 1, -1, -1), range(ref + 1, n)):  # neighbour pairs, chained towards the reference
        nb_grey = None
        for k in side:
            nb = k + 1 if k < ref else k - 1
            g_nb = grey(nb) if nb_grey is None else nb_grey
            g_k = grey(k)
            W = np.eye(2, 3, dtype=np.float32)
            try:
                _, W = cv2.findTransformECC(g_k, g_nb, W, cv2.MOTION_AFFINE, crit, None, 5)
            except cv2.error:
                pass
            steps[k] = np.vstack([W, [0, 0, 1]])
            nb_grey = g_k
    warps = {ref: np.eye(3)}
    for k in sorted(range(n), key=lambda k: abs(k - ref)):  # compose: k -> neighbour -> ... -> ref
        if k != ref:
            warps[k] = warps[k + 1 if k < ref else k - 1] @ steps[k]

    def aligned(k):
        i = read(k)
        return i if k == ref else cv2.warpAffine(i, warps[k][:2].astype(np.float32), (w, h), flags=cv2.INTER_LINEAR,
                                                 borderMode=cv2.BORDER_REFLECT)

    best = idx = None
    for k in range(n):
        e = cv2.GaussianBlur(cv2.Laplacian(cv2.cvtColor(aligned(k), cv2.COLOR_RGB2GRAY), cv2.CV_32F) ** 2, (0, 0), 2.0)
        if best is None:
            best, idx = e, np.zeros((h, w), np.int16)
        else:
            better = e > best
            best[better], idx[better] = e[better], k
    del best
    levels = int(np.log2(min(h, w) / 32))
    acc = None
    for k in range(n):
        m = (idx == k).astype(np.float32)
        if not m.any():
            continue
        g = [aligned(k)]
        gm = [m]
        for _ in range(levels - 1):
            g.append(cv2.pyrDown(g[-1]))
            gm.append(cv2.pyrDown(gm[-1]))
        lap = [g[i] - cv2.pyrUp(g[i + 1], dstsize=(g[i].shape[1], g[i].shape[0])) for i in range(levels - 1)] + [g[-1]]
        del g
        c = [lp * mm[..., None] for lp, mm in zip(lap, gm)]
        del lap, gm
        if acc is None:
            acc = c
        else:
            for a, b in zip(acc, c):
                a += b
        del c
    img = acc[-1]
    for lp in reversed(acc[:-1]):
        img = cv2.pyrUp(img, dstsize=(lp.shape[1], lp.shape[0])) + lp
    cv2.imwrite(out, np.clip(np.rint(img), 0, 255).astype(np.uint8)[:, :, ::-1])
    if warps_out:
        Path(warps_out).write_text(json.dumps([warps[k][:2].tolist() for k in range(n)]))


# --------------------------------------------------------------------------- measuring


class Stopped(Exception):
    """A command ran past its time limit and was stopped (with everything it started)."""


def run_measured(cmd: list[str], env=None, timeout: float | None = None, cwd=None) -> tuple[float, float]:
    """Wall time (s) and peak RSS (MB) of a command.

    Measured by /usr/bin/time around it: a child forked straight from this
    (large) Python process would count the parent's pages in its own peak.
    Past ``timeout`` seconds its whole process group is killed and Stopped raised.
    """
    timer = shutil.which("time") or "/usr/bin/time"
    t = time.perf_counter()
    proc = subprocess.Popen([timer, "-f", "%M %U %S", *cmd], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True, env=env, start_new_session=True, cwd=cwd)
    try:
        _, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, 9)
        proc.communicate()
        raise Stopped(cmd[0]) from None
    wall = time.perf_counter() - t
    if proc.returncode != 0:
        raise RuntimeError(f"{cmd[0]} failed: {err[-800:]}")
    rss, user, system = err.strip().splitlines()[-1].split()
    run_measured.cpu = float(user) + float(system)  # CPU seconds: steadier than wall on a shared machine
    return wall, int(rss) / 1024.0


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


def edge_band(depth: np.ndarray, px: int, step: float = 1.0) -> np.ndarray:
    """Pixels within ``px`` of a depth discontinuity (> ``step``: 1 mm on the scanner's stacks) or
    the silhouette."""
    d = np.nan_to_num(depth, nan=1e4).astype(np.float32)
    k = np.ones((3, 3), np.uint8)
    jump = (cv2.dilate(d, k) - cv2.erode(d, k)) > step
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


def texture_mask(gt: np.ndarray, fraction: float = 0.2) -> np.ndarray:
    """The ``fraction`` of pixels with the most fine texture in the truth (local energy of the
    grey's 3x3 Laplacian over a 2-px Gaussian window): fine detail, where smoothing shows."""
    g = cv2.cvtColor(gt, cv2.COLOR_RGB2GRAY).astype(np.float32)
    e = cv2.GaussianBlur(cv2.Laplacian(g, cv2.CV_32F) ** 2, (0, 0), 2.0)
    return e >= np.quantile(e, 1.0 - fraction)


def detail_scores(img, gt, valid, textured, block: int = 32, band=None) -> dict:
    """PSNR over the valid rectangle, on its textured and flat pixels (and, given ``band``, in the
    band round depth steps, where halos live), and the worst ``block`` x ``block`` block's RMS
    error (8-bit levels)."""
    y0, y1, x0, x1 = valid
    err = ((img[y0:y1, x0:x1].astype(np.float64) - gt[y0:y1, x0:x1].astype(np.float64)) ** 2).mean(axis=2)
    t = textured[y0:y1, x0:x1]
    hh, ww = (err.shape[0] // block) * block, (err.shape[1] // block) * block
    blocks = err[:hh, :ww].reshape(hh // block, block, ww // block, block).mean(axis=(1, 3))

    def p(e):
        return float(10 * np.log10(255**2 / max(e.mean(), 1e-12)))

    out = {"psnr_all": p(err), "psnr_tex": p(err[t]), "psnr_flat": p(err[~t]),
           "worst_block": float(np.sqrt(blocks.max()))}
    if band is not None:
        out["psnr_edge"] = p(err[band[y0:y1, x0:x1]])
    return out


def covered_rect(transforms, w: int, h: int, inset: int = 3) -> tuple[int, int, int, int]:
    """(y0, y1, x0, x1) of the reference frame that every slice covers, from the true transforms
    (slice -> reference), ``inset`` px inside."""
    c = np.array([[0, 0, 1], [w - 1, 0, 1], [0, h - 1, 1], [w - 1, h - 1, 1]], float).T
    x0 = y0 = 0.0
    x1, y1 = w - 1.0, h - 1.0
    for t in transforms:
        p = np.asarray(t)[:2] @ c
        x0, x1 = max(x0, p[0, [0, 2]].max()), min(x1, p[0, [1, 3]].min())
        y0, y1 = max(y0, p[1, [0, 1]].max()), min(y1, p[1, [2, 3]].min())
    return (int(np.ceil(y0)) + inset, int(np.floor(y1)) - inset + 1,
            int(np.ceil(x0)) + inset, int(np.floor(x1)) - inset + 1)


def corner_errors(transforms, truth, w: int, h: int) -> float | None:
    """The worst slice's corner error (px) against the true transforms (slices without one: skipped)."""
    from independent_stack import corner_error

    errs = [corner_error(t, tt, w, h) for t, tt in zip(transforms, truth) if t is not None]
    return max(errs) if errs else None


def _decode_floor(files) -> dict:
    """Reading the slices and nothing else: the floor every tool's time is compared with."""
    t, c = time.perf_counter(), time.process_time()
    for f in files:
        cv2.imread(f)
    return {"tool": "decode only (floor)", "wall": time.perf_counter() - t, "rss": None, "cpu": time.process_time() - c}


def _say(row: dict) -> None:
    """One line per tool as soon as it is measured (a long run never loses what it has)."""
    print(f"  {row['tool']}: {row['wall']:.1f} s" + (f", {row['rss']:.0f} MB" if row.get("rss") else ""),
          file=sys.stderr, flush=True)


def bench_size(name: str, slices: int, tmp: Path, hugin: bool, memory_only: bool = False,
               hugin_timeout: float | None = None, reuse: bool = False, compare: str | None = None) -> list[dict]:
    from scant_core.stacking import magnifications_for_stack

    w, h = SIZES[name]
    folder = tmp / f"{name}_{slices}"
    folder.mkdir(exist_ok=True)
    t = time.perf_counter()
    cfg, files, ref, gt, depth = render_stack(folder, w, h, slices, reuse=reuse)
    print(f"[{name} x {slices}] ready in {time.perf_counter() - t:.0f} s", file=sys.stderr)
    rows = []
    py = sys.executable
    rows.append(_decode_floor(files))
    _say(rows[-1])

    ours = folder / "scant.tif"
    wall, rss = run_measured([py, "-m", "scant_core.cli", "stack", *files, "-o", str(ours), "--reference", str(ref),
                              "--record", str(folder / "scant.json")])
    rows.append({"tool": "scant stack (generic)", "wall": wall, "rss": rss, "out": ours, "cpu": run_measured.cpu})
    _say(rows[-1])
    rec = json.loads((folder / "scant.json").read_text())
    if compare and not memory_only:
        cmp_out = folder / "scant_cmp.tif"
        wall, rss = run_measured([py, "-m", "scant_core.cli", "stack", *files, "-o", str(cmp_out), "--reference",
                                  str(ref)], cwd=compare)
        rows.append({"tool": f"{Path(compare).name}: scant stack (generic)", "wall": wall, "rss": rss, "out": cmp_out,
                     "cpu": run_measured.cpu})
        _say(rows[-1])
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
    tex = texture_mask(gt)
    for r in rows:
        if "out" in r:
            img = cv2.imread(str(r["out"]), cv2.IMREAD_COLOR)[:, :, ::-1]
            r.update(scores(img, gt, valid, band))
            r.update(detail_scores(img, gt, valid, tex, band=band))
        r["size"] = f"{w}x{h} x {slices}"
    return rows


def make_independent(folder: Path, width: int, height: int, slices: int, reuse: bool):
    """The independent stack (benchmarks/independent_stack.py) as uncompressed TIFFs in ``folder``:
    (files, truth, true transforms, depth). With ``reuse``, a folder that holds one is read back
    (a depth map it lacks, from stacks kept before it was saved, is drawn again: the same map)."""
    from independent_stack import make_stack, stack_depth

    from scant_core.project import write_image

    names = [folder / f"s{k:03d}.tif" for k in range(slices)]
    if reuse and (folder / "truth.npy").exists() and all(n.exists() for n in names):
        if not (folder / "depth.npy").exists():
            np.save(folder / "depth.npy", stack_depth(width, height, slices, seed=1))
        return ([str(n) for n in names], np.load(folder / "truth.npy"), list(np.load(folder / "transforms.npy")),
                np.load(folder / "depth.npy"))
    st = make_stack(width, height, slices, seed=1)
    for n, img in zip(names, st.slices):
        write_image(n, img)
    np.save(folder / "truth.npy", st.truth)
    np.save(folder / "transforms.npy", np.array(st.transforms))
    np.save(folder / "depth.npy", st.depth)
    return [str(n) for n in names], st.truth, st.transforms, st.depth


def bench_independent(name: str, slices: int, tmp: Path, reuse: bool = False, compare: str | None = None) -> list[dict]:
    """scant (``scant stack``: default ``--motion auto``, ``rail`` and ``lens``) and the plain baseline on the
    independent stack, in one run, scored against its truth in slice 0's frame. ``compare``: a
    folder holding another version's ``scant_core`` (e.g. ``git archive HEAD scant_core | tar -x
    -C DIR``), run the same way for before/after rows."""
    w, h = SIZES[name]
    folder = tmp / f"indep_{name}_{slices}"
    folder.mkdir(exist_ok=True)
    t = time.perf_counter()
    files, truth, true_T, depth = make_independent(folder, w, h, slices, reuse)
    print(f"[independent {name} x {slices}] ready in {time.perf_counter() - t:.0f} s", file=sys.stderr)
    size = f"independent {w}x{h} x {slices}"
    rows = []
    rows.append(_decode_floor(files))
    _say(rows[-1])
    py = sys.executable
    runs = [("scant stack (default: --motion auto)", [], None),
            ("scant stack --motion rail", ["--motion", "rail"], None),
            ("scant stack --motion lens", ["--motion", "lens"], None)]
    if compare:
        runs += [(f"{Path(compare).name}: {t}", e, compare) for t, e, _ in runs]
    for label, extra, where in runs:
        tag = "_".join(extra) + ("_cmp" if where else "")
        out, rec = folder / f"scant{tag}.tif", folder / f"scant{tag}.json"
        floor = _decode_floor(files)  # again right before it: the machine's speed drifts between runs
        wall, rss = run_measured([py, "-m", "scant_core.cli", "stack", *files, "-o", str(out), "--reference", "0",
                                  "--record", str(rec), *extra], cwd=where)
        record = json.loads(rec.read_text())
        # The slices in the output only (older versions reported the dropped ones' transforms too).
        fused = [s["transform"] if s["kept"] else None for s in record["slices"]]
        if (record.get("motion") or {}).get("chosen_by") == "auto":  # older versions record no choice
            label += f" -> {record['motion']['model']}"
        rows.append({"tool": label, "wall": wall, "rss": rss, "out": out, "transforms": fused,
                     "fused": f"{sum(t is not None for t in fused)}/{len(fused)}", "cpu": run_measured.cpu,
                     "floor_wall": floor["wall"], "floor_cpu": floor["cpu"]})
        _say(rows[-1])
    base, bw, bt = folder / "baseline.tif", folder / "baseline_warps.json", folder / "baseline_time.json"
    label = "plain baseline (ECC + argmax + pyramid)"
    if reuse and base.exists() and bw.exists() and bt.exists():  # its code does not change: measured once
        wall, rss = json.loads(bt.read_text())
        label += " (kept from an earlier run)"
    else:
        wall, rss = run_measured([py, str(Path(__file__)), "--run-baseline", str(base), "0", f"--warps={bw}", *files])
        bt.write_text(json.dumps([wall, rss]))
    warps = json.loads(bw.read_text())
    rows.append({"tool": label, "wall": wall, "rss": rss, "out": base, "transforms": warps,
                 "fused": f"{len(warps)}/{len(warps)}", "baseline": True})
    _say(rows[-1])
    valid = covered_rect(true_T, w, h)
    tex = texture_mask(truth)
    # Depth steps of more than one of the stack's depth layers (14 over 0..1): the terraces' edges,
    # not the tilted plane's layer contours.
    band = edge_band(depth, max(2, w // 400), step=1.5 / 13)
    for r in rows:
        if "out" in r:
            img = cv2.imread(str(r["out"]), cv2.IMREAD_COLOR)[:, :, ::-1]
            r.update(detail_scores(img, truth, valid, tex, band=band))
            r["corner_px"] = corner_errors(r.pop("transforms"), true_T, w, h)  # the slices in its output
        r["size"] = size
    return rows


def print_detail_table(rows: list[dict]) -> None:
    """PSNR overall / on the textured 20 % / on the rest, each against the plain baseline of the
    same stack, the worst 32 x 32 block's RMS error, the worst slice's corner error, time."""
    from rich.console import Console
    from rich.table import Table

    t = Table(title="focus stacking against the plain baseline, one run (PSNR dB; edge: the band round depth steps, "
                    "where halos live; worst block: RMS, 8-bit levels; corner px: the worst transform error at the "
                    "frame's corners of the slices in the output, fused of all; vs floor: wall and CPU against "
                    "decoding the files once, measured right before the tool where a floor column is shown)")
    for c in ("stack", "tool", "wall s", "CPU s", "floor s", "vs floor", "CPU vs floor", "vs baseline", "PSNR", "Δ",
              "textured 20 %", "Δ", "flat", "Δ", "edge", "Δ", "worst block", "corner px", "fused"):
        t.add_column(c, justify="right" if c not in ("stack", "tool") else "left")
    by_size: dict[str, list[dict]] = {}
    for r in rows:
        by_size.setdefault(r["size"], []).append(r)
    for size, rs in by_size.items():
        floor = next(r for r in rs if r["tool"].startswith("decode"))
        base = next((r for r in rs if r["tool"].startswith("plain baseline")), None)
        for r in rs:
            if r is not floor and "psnr_all" not in r:
                continue

            def d(key):
                return f"{r[key] - base[key]:+.2f}" if base and key in r and r is not base else ""

            fw, fc = r.get("floor_wall", floor["wall"]), r.get("floor_cpu", floor["cpu"])
            t.add_row(size, r["tool"], f"{r['wall']:.1f}", f"{r['cpu']:.1f}" if r.get("cpu") else "",
                      f"{fw:.1f}" if "floor_wall" in r or r is floor else "",
                      f"{r['wall'] / fw:.2f}x", f"{r['cpu'] / fc:.2f}x" if r.get("cpu") and fc else "",
                      f"{base['wall'] / r['wall']:.1f}x" if base and r is not floor else "",
                      f"{r['psnr_all']:.2f}" if "psnr_all" in r else "", d("psnr_all"),
                      f"{r['psnr_tex']:.2f}" if "psnr_tex" in r else "", d("psnr_tex"),
                      f"{r['psnr_flat']:.2f}" if "psnr_flat" in r else "", d("psnr_flat"),
                      f"{r['psnr_edge']:.2f}" if "psnr_edge" in r else "", d("psnr_edge"),
                      f"{r['worst_block']:.1f}" if "worst_block" in r else "",
                      f"{r['corner_px']:.2f}" if r.get("corner_px") is not None else "", r.get("fused", ""))
    Console(width=240).print(t)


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
        warps = None
        if sys.argv[4].startswith("--warps="):
            warps = sys.argv.pop(4).split("=", 1)[1]
        baseline(sys.argv[4:], sys.argv[2], int(sys.argv[3]), warps)
        return 0
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="2mp:30", help="comma-separated SIZE:SLICES (sizes: 2mp, 20mp, vga)")
    ap.add_argument("--memory", default="", help="SIZE:SLICES stacks run for peak memory only (scant)")
    ap.add_argument("--no-hugin", action="store_true")
    ap.add_argument("--hugin-timeout", type=float, default=1800.0,
                    help="stop Hugin after this many seconds; its time is then reported as a lower bound")
    ap.add_argument("--stacks", help="keep the rendered stacks in this folder and reuse them in later runs")
    ap.add_argument("--independent", default="2mp:10",
                    help="comma-separated SIZE:SLICES independent stacks (benchmarks/independent_stack.py; "
                         "'' for none; "
                         "20mp:30 takes about half an hour on 2 cores, most of it the baseline and making the stack)")
    ap.add_argument("--compare", help="a folder with another version's scant_core (git archive HEAD scant_core | "
                    "tar -x -C DIR): its `scant stack` runs too, for before/after rows in one run")
    ap.add_argument("--json", help="write the rows here too")
    args = ap.parse_args()
    hugin = not args.no_hugin and ensure_hugin()
    rows = []
    jobs = [(s, False) for s in filter(None, args.sizes.split(","))] + \
        [(s, True) for s in filter(None, args.memory.split(","))]
    for spec, memory_only in jobs:
        name, n = spec.split(":")
        with tempfile.TemporaryDirectory() as tmp:  # one stack on disk at a time (unless --stacks)
            where = Path(args.stacks).resolve() if args.stacks else Path(tmp)
            where.mkdir(parents=True, exist_ok=True)
            rows += bench_size(name, int(n), where, hugin and not memory_only, memory_only=memory_only,
                               hugin_timeout=args.hugin_timeout, reuse=bool(args.stacks), compare=args.compare)
        print_table(rows)  # after every stack: a long run never loses what it measured
        print_detail_table(rows)
        if args.json:
            Path(args.json).write_text(json.dumps([{k: v for k, v in r.items() if k != "out"} for r in rows],
                                                  indent=1, default=float))
    for spec in filter(None, args.independent.split(",")):
        name, n = spec.split(":")
        with tempfile.TemporaryDirectory() as tmp:
            where = Path(args.stacks).resolve() if args.stacks else Path(tmp)
            where.mkdir(parents=True, exist_ok=True)
            rows += bench_independent(name, int(n), where, reuse=bool(args.stacks), compare=args.compare)
        print_detail_table(rows)
        if args.json:
            Path(args.json).write_text(json.dumps([{k: v for k, v in r.items() if k != "out"} for r in rows],
                                                  indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
