"""Shared test set-up.

bpy is imported first: pymeshlab loaded before bpy breaks bpy (both ship an
Embree library), and cv2/PIL must come before pycolmap (platform-notes).
"""

import os
import sys

import bpy  # noqa: F401  (import order matters, see above)
import cv2  # noqa: F401
import pytest


def pytest_collection_modifyitems(config, items):
    _group_for_workers(items)
    if os.environ.get("SCANT_SLOW") == "1":
        return
    skip = pytest.mark.skip(reason="slow benchmark-sized run; set SCANT_SLOW=1")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


def _group_for_workers(items):
    """pytest-xdist's groups (``make test`` runs ``--dist loadgroup``): each module on one worker, so
    its module fixtures are made once; every module that takes the quick demo on one worker too (a
    whole `make demo`; it is read, not copied). small_scan and small_model are shared another way
    (_built_once)."""
    def uses_demo(item):
        params = getattr(getattr(item, "callspec", None), "params", {})
        return "quick_demo" in item.fixturenames or "quick_demo" in params.values()

    demo_modules = {item.module.__name__ for item in items if uses_demo(item)}
    for item in items:
        name = item.module.__name__
        item.add_marker(pytest.mark.xdist_group("quick_demo" if name in demo_modules else name))


@pytest.fixture(autouse=True)
def _private_state_dirs(tmp_path, monkeypatch):
    """Every test (and every scant process it starts) keeps scanner state and the persistent simulated
    rig in its own folders, never in the user's state directory or another test's."""
    monkeypatch.setenv("SCANT_STATE_DIR", str(tmp_path / "_state"))
    monkeypatch.setenv("SCANT_SIM_STATE", str(tmp_path / "_sim_rig"))


def small_scan_config(views_x=(-30.0, 30.0, 30.0), step_y=45.0, size=(512, 384), slices=5):
    """A small synthetic scan with enough views for a visual hull (3 x 8 views by default)."""
    from scant_core.synthetic.demo import demo_config
    from scant_core.config import ScanConfig

    cfg = demo_config(True, 0, "arthropod")
    cfg.camera.width_px, cfg.camera.height_px = size
    cfg.scan.x = {"min_deg": views_x[0], "max_deg": views_x[1], "step_deg": views_x[2]}
    cfg.scan.y = {"min_deg": 0.0, "max_deg": 360.0, "step_deg": step_y}
    cfg.scan.z = {"min_mm": -58.0, "max_mm": -42.0, "step_mm": 16.0 / max(1, slices - 1)}
    return ScanConfig.model_validate(cfg.model_dump())


@pytest.fixture
def addon():
    """A factory-fresh Blender with the add-on registered, unregistered after the test (the Blender tests'
    common start; test_blender_scanning.py's own also loads a preset)."""
    import blender_addon

    bpy.ops.wm.read_factory_settings(use_empty=True)
    blender_addon.register()
    yield blender_addon
    blender_addon.unregister()


def _built_once(tmp_path_factory, name: str, build):
    """A session fixture's project folder, built once per run. Under pytest-xdist (``make test`` runs two
    workers) the first worker to need it builds it in a folder all workers share, under a lock, and
    every worker then uses its own copy, so tests that write into it never meet another worker's."""
    import fcntl
    import shutil

    worker = os.environ.get("PYTEST_XDIST_WORKER")
    if worker is None:
        out = tmp_path_factory.mktemp(name) / "project"
        build(out)
        return out
    shared = tmp_path_factory.getbasetemp().parent / f"shared-{name}"
    shared.mkdir(exist_ok=True)
    with open(shared / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes (also if this worker dies)
        if not (shared / ".built").exists():
            shutil.rmtree(shared / "project", ignore_errors=True)  # a half-built one from a failed try
            build(shared / "project")
            (shared / ".built").touch()
    out = tmp_path_factory.mktemp(name) / "project"
    shutil.copytree(shared / "project", out, symlinks=True)
    return out


@pytest.fixture(scope="session")
def quick_demo(tmp_path_factory):
    """`make demo DEMO_FLAGS=--quick`, the README's command, once for the session: the project folder
    and the log. The demo tests read all of it; the texture tests bake its ground truth. (Under
    pytest-xdist every module that takes it runs on one worker: see pytest_collection_modifyitems.)"""
    import subprocess
    from pathlib import Path

    out = tmp_path_factory.mktemp("demo") / "project"
    # In the venv running the tests (.venv, or .venv-latest for `make test-latest`); -o: it is set up.
    venv = Path(sys.executable).parent.parent
    run = subprocess.run(["make", "-o", f"{venv}/.scant-installed", "demo", f"VENV={venv}", f"DEMO_OUT={out}",
                          "DEMO_FLAGS=--quick"],
                         cwd=Path(__file__).resolve().parent.parent, capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stdout + run.stderr
    return out, run.stdout + run.stderr


@pytest.fixture(scope="session")
def small_scan(tmp_path_factory):
    """A processed 24-view synthetic scan (stacks, masks) with ground truth, shared by the tests."""
    from scant_core.synthetic.scan import simulate_scan

    return _built_once(tmp_path_factory, "small_scan", lambda out: simulate_scan(small_scan_config(), out, gt_workers=2))


@pytest.fixture(scope="session")
def small_model(small_scan, tmp_path_factory):
    """The small scan with poses and a reconstructed model (``model/``), in the small scan's own folder
    (tests that take ``small_scan`` after it see the model, as they always have), shared by the tests.
    Under pytest-xdist the model is reconstructed once, on a copy of the shared scan, and laid into
    each worker's scan."""
    import shutil

    from scant_core.cli import main as scant

    if os.environ.get("PYTEST_XDIST_WORKER") is None:
        assert scant(["reconstruct", str(small_scan), "--faces", "30000"]) == 0
        return small_scan

    def build(out):
        shutil.copytree(tmp_path_factory.getbasetemp().parent / "shared-small_scan" / "project", out, symlinks=True)
        assert scant(["reconstruct", str(out), "--faces", "30000"]) == 0

    built = _built_once(tmp_path_factory, "small_model", build)
    shutil.copytree(built, small_scan, symlinks=True, dirs_exist_ok=True)
    return small_scan
