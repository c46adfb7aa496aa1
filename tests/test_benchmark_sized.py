"""Benchmark-sized runs, as tests: the full demo, stacking at 2 MP x 30 and masking on 16 views at 2 MP.

Each asserts what docs/benchmarks.md records for its size, against the plain baseline measured in
the same run where there is one. They take minutes each, so they are marked slow: `make test`
skips them and `make test-all` (SCANT_SLOW=1) runs them.
"""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))

pytestmark = pytest.mark.slow


def test_the_full_demo_ends_with_an_evaluated_watertight_model_and_a_report(tmp_path):
    """`make demo` as a user runs it: 24 views x 11 slices at 1024 x 768 on the realistic scanner,
    self-calibrated, every stage, scored (F-score 0.80 at 0.1 mm, volume +2.9 %, centres 0.09 % on
    2026-12-18)."""
    out = tmp_path / "demo"
    r = subprocess.run([sys.executable, "-m", "scant_core.cli", "demo", "--out", str(out), "--overwrite"],
                       capture_output=True, text=True, timeout=1800)
    assert r.returncode == 0, r.stderr[-2000:]
    from scant_core.project import ProjectPaths

    paths = ProjectPaths(out)
    views = [p.stem for p in paths.edof_images()]
    assert len(views) == 24
    assert all(paths.mask(v).is_file() and paths.cutout_png(v).is_file() for v in views)
    ev = json.loads(paths.evaluation_json.read_text())
    assert json.loads(paths.gt_scanner.read_text())["scanner"] == "realistic"
    assert json.loads(paths.selfcal_json.read_text())["accepted"]
    assert ev["cameras"]["centre_error_pct_max"] < 0.3, ev["cameras"]
    assert ev["mesh"]["watertight"]
    assert ev["mesh"]["f_score"] > 0.78, ev["mesh"]
    assert (out / "report" / "index.html").is_file()


def test_stacking_at_2mp_x30_beats_the_plain_baseline(tmp_path):
    """benchmarks/stacking.py's 2 MP x 30 row without Hugin: scant, generic and with the scan
    geometry, above the plain baseline's PSNR against the ground truth (+2.1 dB recorded)."""
    import stacking as bench

    rows = {r["tool"]: r for r in bench.bench_size("2mp", 30, tmp_path, hugin=False)}
    base = rows["plain baseline (ECC + argmax + pyramid)"]
    generic = rows["scant stack (generic)"]
    geo = rows["scant with scan geometry (scant process)"]
    assert generic["psnr"] > base["psnr"] + 1.0, (generic["psnr"], base["psnr"])
    assert geo["psnr"] > base["psnr"] + 1.0, (geo["psnr"], base["psnr"])
    assert min(generic["ssim"], geo["ssim"]) > base["ssim"]
    # Halos live at depth edges: no worse there than the baseline either.
    assert min(generic["edge_psnr"], geo["edge_psnr"]) > base["edge_psnr"]


def test_masking_on_sixteen_unseen_views_at_2mp_meets_its_targets():
    """benchmarks/masking.py's scored set: IoU >= 0.97 and thin-part recall >= 0.9 (the masking
    issue's targets), far above the Otsu baseline on the same images."""
    import masking as bench

    rng = np.random.default_rng(bench.BENCH_SEED)
    views = [bench.random_view(rng, i, bench.BENCH_SEED, (1632, 1224)) for i in range(16)]
    methods = {k: v for k, v in bench.METHODS.items() if "GrabCut" not in k}
    rows = bench.run(views, methods)
    ours = rows["scant (dome distance)"]
    otsu = next(v for k, v in rows.items() if k.startswith("Otsu"))
    assert ours["iou"] >= 0.97 and ours["thin_recall"] >= 0.9, ours
    assert ours["min_iou"] > otsu["min_iou"] + 0.3
