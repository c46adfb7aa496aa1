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
    if os.environ.get("SCANT_SLOW") == "1":
        return
    skip = pytest.mark.skip(reason="slow benchmark-sized run; set SCANT_SLOW=1")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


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


@pytest.fixture(scope="session")
def quick_demo(tmp_path_factory):
    """`make demo DEMO_FLAGS=--quick`, the README's command, once for the session: the project folder
    and the log. The demo tests read all of it; the texture tests bake its ground truth."""
    import subprocess
    from pathlib import Path

    out = tmp_path_factory.mktemp("demo") / "project"
    # In the venv running the tests (.venv, or .venv-latest for `make test-latest`); -o: it is set up.
    venv = Path(sys.executable).parent.parent
    run = subprocess.run(["make", "-o", f"{venv}/.scant-installed", "demo", f"VENV={venv}", f"DEMO_OUT={out}",
                          "DEMO_FLAGS=--quick"],
                         cwd=Path(__file__).resolve().parent.parent, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stdout + run.stderr
    return out, run.stdout + run.stderr


@pytest.fixture(scope="session")
def small_scan(tmp_path_factory):
    """A processed 24-view synthetic scan (stacks, masks) with ground truth, shared by the tests."""
    from scant_core.synthetic.scan import simulate_scan

    out = tmp_path_factory.mktemp("small_scan") / "project"
    simulate_scan(small_scan_config(), out, gt_workers=2)
    return out


@pytest.fixture(scope="session")
def small_model(small_scan):
    """The small scan with poses and a reconstructed model (``model/``), shared by the tests."""
    from scant_core.cli import main as scant

    assert scant(["reconstruct", str(small_scan), "--faces", "30000"]) == 0
    return small_scan
