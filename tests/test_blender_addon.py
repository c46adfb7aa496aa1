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


INSTALL_SCRIPT = r"""
import json, sys
import bpy, addon_utils
zip_path = sys.argv[-1]
out = {}
out["install"] = sorted(bpy.ops.extensions.package_install_files(
    filepath=zip_path, repo="user_default", enable_on_install=True))
mod = "bl_ext.user_default.scant"
out["enabled"] = mod in bpy.context.preferences.addons
import scant_core
out["core"] = scant_core.__file__
pkg = sys.modules[mod]
names = [c.__name__ for c in pkg.CLASSES]
out["classes"] = len(names)
out["registered"] = all(hasattr(bpy.types, n) for n in names if "_PG_" not in n)  # groups: not in bpy.types
out["pointer"] = hasattr(bpy.context.scene, "scant")
try:
    bpy.ops.scant.remove_pin()
except RuntimeError as exc:
    out["error"] = str(exc).strip().splitlines()[-1]
addon_utils.disable(mod, default_set=True)
out["unregistered"] = not any(hasattr(bpy.types, n) for n in names)
print("RESULT " + json.dumps(out))
"""


def test_extension_zip_installs_enables_and_unregisters_through_blender(tmp_path):
    """`make addon`'s zip, installed by Blender's extension system in a clean user folder."""
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    build = subprocess.run([sys.executable, str(root / "tools" / "build_addon.py"), "--no-deps", "--platforms",
                            "linux-x64", "--out", str(tmp_path / "dist")], capture_output=True, text=True, timeout=300)
    assert build.returncode == 0, build.stdout + build.stderr
    zip_path = next((tmp_path / "dist").glob("scant-*-linux_x64.zip"))
    import zipfile

    names = zipfile.ZipFile(zip_path).namelist()
    assert "blender_manifest.toml" in names and any(n.startswith("wheels/scant-") for n in names)
    assert not any("numpy" in n for n in names)  # Blender's own numpy
    script = tmp_path / "install.py"
    script.write_text(INSTALL_SCRIPT)
    env = {**os.environ, "HOME": str(tmp_path / "home")}
    run = subprocess.run([sys.executable, str(script), str(zip_path)], capture_output=True, text=True,
                         timeout=300, env=env, cwd=tmp_path)
    line = next((ln for ln in run.stdout.splitlines() if ln.startswith("RESULT ")), None)
    assert line, run.stdout[-2000:] + run.stderr[-2000:]
    out = json.loads(line[7:])
    assert out["install"] == ["FINISHED"] and out["enabled"] and out["pointer"]
    # scant_core came from the extension's own wheel, installed by Blender, not from this checkout.
    assert str(tmp_path / "home") in out["core"]
    assert out["classes"] > 25 and out["registered"] and out["unregistered"]
    assert "no pin found" in out["error"]  # the startup cube: a clear one-line error, not a traceback


def test_runtime_state_lives_on_the_window_manager_and_is_not_saved(addon, tmp_path):
    """Scanning, progress, the log and the status line are runtime state: on the window manager, which a
    saved .blend does not keep (reopening a file saved mid-scan does not say "scanning"), while the
    user's settings are saved with the scene."""
    s = bpy.context.scene.scant
    wm = bpy.context.window_manager
    s.scanning, s.progress, s.status, s.log = True, 42.0, "scanning into x", "start\ncapture"
    s.project_dir, s.x_step = "/some/project", 15.0
    assert (wm.scant_runtime.scanning, wm.scant_runtime.progress, wm.scant_runtime.status) == (True, 42.0,
                                                                                               "scanning into x")
    assert "scanning" not in s.bl_rna.properties and "project_dir" in s.bl_rna.properties
    path = tmp_path / "mid-scan.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.open_mainfile(filepath=str(path))
    s = bpy.context.scene.scant
    assert not s.scanning and s.progress == 0.0 and s.status == "" and s.log == ""
    assert s.project_dir == "/some/project" and s.x_step == 15.0
