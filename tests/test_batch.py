"""Batch processing on Dask distributed: same outputs as `scant process`, resumable, failures contained."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from scant_core.cli import main as scant
from scant_core.project import ProjectPaths, read_image


def tiny_config(seed):
    from scant_core.synthetic.demo import demo_config
    from scant_core.config import ScanConfig

    cfg = demo_config(True, seed, "arthropod")
    cfg.project_name = f"specimen_{seed}"
    cfg.camera.width_px, cfg.camera.height_px = 256, 192
    cfg.scan.x = {"min_deg": 0.0, "max_deg": 0.0, "step_deg": 30.0}
    cfg.scan.y = {"min_deg": 0.0, "max_deg": 360.0, "step_deg": 90.0}
    cfg.scan.z = {"min_mm": -54.0, "max_mm": -46.0, "step_mm": 4.0}
    return ScanConfig.model_validate(cfg.model_dump())


@pytest.fixture(scope="module")
def raw_projects(tmp_path_factory):
    """Three unprocessed synthetic projects (4 views x 3 slices each)."""
    from scant_core.synthetic.scan import render_synthetic_scan

    base = tmp_path_factory.mktemp("raw")
    out = []
    for seed in (1, 2, 3):
        p = base / f"p{seed}"
        render_synthetic_scan(tiny_config(seed), p, workers=1)
        out.append(p)
    return out


def copies(raw_projects, where: Path) -> list[Path]:
    out = []
    for p in raw_projects:
        dst = where / p.name
        shutil.copytree(p, dst)
        out.append(dst)
    return out


def finished(project: Path) -> dict:
    counts = {}
    log = project / "batch" / "log.jsonl"
    for line in log.read_text().splitlines() if log.exists() else []:
        e = json.loads(line)
        if e["event"] == "finish":
            counts[e["task"]] = counts.get(e["task"], 0) + 1
    return counts


def test_batch_matches_process_and_a_second_run_does_nothing(raw_projects, tmp_path, capsys):
    batch = copies(raw_projects, tmp_path / "batch")
    single = copies(raw_projects, tmp_path / "single")
    for p in single:
        assert scant(["process", str(p), "--no-report"]) == 0
    capsys.readouterr()
    args = ["batch", *map(str, batch), "--workers", "2", "--stages", "stack,mask,metadata", "--json", "--no-report"]
    assert scant(args) == 0
    first = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert first["workers"] == 2 and first["done"] == 3 * 4 * 3 and first["failed"] == 0
    for b, s in zip(map(ProjectPaths, batch), map(ProjectPaths, single)):
        for view in sorted(p.stem for p in s.edof_images()):
            assert np.array_equal(read_image(b.mask(view)), read_image(s.mask(view)))
            # The stack record names its slices relative to the project (the folder can be moved).
            slices = json.loads(b.edof_record(view).read_text())["slices"]
            assert slices and all(not Path(x["source"]).is_absolute() and (b.root / x["source"]).is_file()
                                  for x in slices)
            # The same pixels and the same camera metadata: the very same bytes.
            for f in (ProjectPaths.edof_image, ProjectPaths.cutout_png, ProjectPaths.cutout_jpg):
                assert f(b, view).read_bytes() == f(s, view).read_bytes(), f(b, view)
    assert scant(args) == 0
    second = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert second["done"] == 0 and second["skipped"] == 36
    # A changed option redoes exactly what depends on it: the masks (and the tags of their cut-outs), not the
    # stacks.
    from scant_core.config import load_config, save_config

    cfg = load_config(batch[0] / "scan.yaml")
    cfg.masking.jpeg_quality = 80
    save_config(cfg, batch[0] / "scan.yaml")
    assert scant(args) == 0
    third = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert third["done"] == 4 + 4 and third["skipped"] == 28
    # The mask's silhouette (what the hull and poses read) is one of the mask task's outputs: deleted,
    # that view's mask is redone and written again, the same pixels.
    b0 = ProjectPaths(batch[0])
    view = sorted(p.stem for p in b0.edof_images())[0]
    grown = b0.mask_silhouette(view)
    before = read_image(grown)
    grown.unlink()
    assert scant(args) == 0
    fourth = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    # The mask task and the tags of the cut-out it rewrote; nothing else.
    assert fourth["done"] == 2 and fourth["skipped"] == 34 and np.array_equal(read_image(grown), before)


def test_killed_batch_resumes_and_does_every_view_once(raw_projects, tmp_path):
    projects = copies(raw_projects, tmp_path)
    cmd = [sys.executable, "-m", "scant_core.cli", "batch", *map(str, projects), "--workers", "1",
           "--stages", "stack,mask,metadata", "--no-report"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    t0 = time.monotonic()
    while sum(sum(finished(p).values()) for p in projects) < 5:
        assert proc.poll() is None, "the batch ended before it could be killed"
        assert time.monotonic() - t0 < 300
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGKILL)  # the driver, the scheduler and the workers, mid-task
    proc.wait()
    done_before = sum(sum(finished(p).values()) for p in projects)
    assert done_before < 36
    assert scant(["batch", *map(str, projects), "--workers", "2", "--stages", "stack,mask,metadata",
                  "--no-report"]) == 0
    for p in projects:
        counts = finished(p)
        views = {json.loads(line)["view"] for line in (p / "manifest.jsonl").read_text().splitlines()}
        assert set(counts) == {f"{s}:{v}" for v in views for s in ("stack", "mask", "metadata")}
        assert set(counts.values()) == {1}  # every view stacked, masked and tagged exactly once, over both runs
        assert all(ProjectPaths(p).mask(v).exists() for v in views)


def test_a_failing_view_is_reported_and_the_others_go_on(raw_projects, tmp_path, capsys):
    projects = copies(raw_projects[:2], tmp_path)
    bad = sorted((projects[0] / "raw").iterdir())[1]
    victim = sorted(bad.glob("*.tif"))[1]
    victim.write_bytes(victim.read_bytes()[:2000])  # a truncated capture
    code = scant(["batch", *map(str, projects), "--workers", "2", "--stages", "stack,mask,poses", "--json",
                  "--no-report"])
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert code == 4
    fails = {(Path(f["project"]).name, f["task"]): f["error"] for f in out["failures"]}
    assert set(fails) == {(projects[0].name, f"stack:{bad.name}"), (projects[0].name, f"mask:{bad.name}"),
                          (projects[0].name, "poses")}
    assert victim.name in fails[(projects[0].name, f"stack:{bad.name}")]
    assert "needs stack" in fails[(projects[0].name, f"mask:{bad.name}")]
    assert out["done"] == (3 + 3) + (4 + 4 + 1)  # every other view, and the healthy project's poses
    assert ProjectPaths(projects[1]).cameras_json.exists()


def test_bad_input_is_exit_code_2(tmp_path, capsys):
    assert scant(["batch", str(tmp_path / "nowhere"), "--no-report"]) == 2
    cap = capsys.readouterr()
    assert "not a scan project" in cap.out + cap.err
