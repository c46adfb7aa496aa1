"""The add-on registers in real bpy and its operator reads a project through scant_core."""

import bpy
import pytest

from scant_core.config import ScanConfig, save_config
from scant_core.project import Manifest, ProjectPaths


@pytest.fixture
def addon():
    import blender_addon

    blender_addon.register()
    yield blender_addon
    blender_addon.unregister()


def test_register_and_unregister(addon):
    assert hasattr(bpy.types, "SCANT_OT_open_project")
    assert hasattr(bpy.types, "VIEW3D_PT_scant_project")
    assert hasattr(bpy.context.scene, "scant")
    addon.unregister()
    assert not hasattr(bpy.types, "SCANT_OT_open_project")
    assert not hasattr(bpy.types.Scene, "scant")
    addon.register()  # the fixture unregisters again


def test_open_project_reports_plan_and_captures(addon, tmp_path):
    cfg = ScanConfig(project_name="weevil")
    paths = ProjectPaths(tmp_path)
    save_config(cfg, paths.config)
    m = Manifest(paths.manifest)
    for i in range(5):
        m.append({"view": "x+000.0_y+000.0", "slice": f"z{i}"})
    assert bpy.ops.scant.open_project(directory=str(tmp_path)) == {"FINISHED"}
    s = bpy.context.scene.scant
    assert (s.project_name, s.views, s.slices, s.captures) == ("weevil", len(cfg.views()), len(cfg.slices()), 5)


def test_open_project_error_names_the_file(addon, tmp_path):
    (tmp_path / "scan.yaml").write_text("camera: {gain_db: 99}\n")
    with pytest.raises(RuntimeError):
        bpy.ops.scant.open_project(directory=str(tmp_path))
    status = bpy.context.scene.scant.status
    assert "scan.yaml: camera.gain_db" in status


def test_extension_manifest_validates():
    """Blender's own extension tool accepts the add-on's manifest."""
    import subprocess
    import sys
    from pathlib import Path

    tool = Path(bpy.utils.system_resource("SCRIPTS")) / "addons_core/bl_pkg/cli/blender_ext.py"
    addon_dir = Path(__file__).resolve().parents[1] / "blender_addon"
    run = subprocess.run([sys.executable, str(tool), "validate", str(addon_dir)], capture_output=True, text=True)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "Success" in run.stdout
