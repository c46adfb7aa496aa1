"""The scanner panels' operators in real bpy, on the simulated scanner (real pyusb code paths)."""

import json
import time

import bpy
import pytest

from scant_core.config import load_config, save_config
from scant_core.project import Manifest, view_name


@pytest.fixture
def addon(tmp_path):
    import blender_addon
    from blender_addon import session

    bpy.ops.wm.read_factory_settings(use_empty=True)
    blender_addon.register()
    cfg = load_config_small(tmp_path / "preset.yaml")
    s = bpy.context.scene.scant
    s.preset_path = str(tmp_path / "preset.yaml")
    assert bpy.ops.scant.load_preset() == {"FINISHED"}
    assert (s.x_min, s.x_max, s.y_step) == (cfg.scan.x.min_deg, cfg.scan.x.max_deg, cfg.scan.y.step_deg)
    yield s
    session.close_devices()
    blender_addon.unregister()


def load_config_small(path):
    """A preset for a quick scan: 2 views x 3 slices at 320 x 240."""
    from scant_core.synthetic.demo import demo_config

    cfg = demo_config(True, 0, "arthropod")
    cfg.camera.width_px, cfg.camera.height_px = 320, 240
    cfg.scan.x = {"min_deg": 0.0, "max_deg": 0.0, "step_deg": 30.0}
    cfg.scan.y = {"min_deg": 0.0, "max_deg": 360.0, "step_deg": 180.0}
    cfg.scan.z = {"min_mm": -52.0, "max_mm": -48.0, "step_mm": 2.0}
    from scant_core.config import ScanConfig

    cfg = ScanConfig.model_validate(cfg.model_dump())
    save_config(cfg, path)
    return cfg


def wait(sess, s, timeout=300):
    t0 = time.monotonic()
    while sess.pump(s):
        assert time.monotonic() - t0 < timeout, "scan did not finish"
        time.sleep(0.05)


def test_scan_from_the_panel_completes_and_writes_the_project(addon, tmp_path):
    from blender_addon import session

    s = addon
    s.project_dir = str(tmp_path / "weevil")
    assert bpy.ops.scant.start_scan() == {"FINISHED"}
    sess = session.current_session()
    assert s.scanning and sess.running  # the scan runs on its own thread; the operator returned
    wait(sess, s)
    assert not s.scanning and s.status.startswith("complete"), s.status
    assert s.progress == pytest.approx(100.0)
    root = tmp_path / "weevil"
    cfg = load_config(root / "scan.yaml")
    assert (cfg.camera.width_px, len(cfg.views()), len(cfg.slices())) == (320, 2, 3)
    records = Manifest(root / "manifest.jsonl").read()
    assert len(records) == 6 and all((root / r["file"]).is_file() for r in records)
    assert sorted(p.stem for p in (root / "edof").glob("*.tif")) == sorted(view_name(x, y) for x, y in cfg.views())
    assert json.loads((root / "scan_state.json").read_text())["state"] == "complete"
    assert "complete" in s.log


def test_abort_keeps_what_was_captured_and_the_scan_resumes(addon, tmp_path):
    from blender_addon import session

    s = addon
    s.project_dir = str(tmp_path / "p")
    s.z_step = 0.5  # 9 slices per view: long enough to abort midway
    s.stack = s.mask = False
    assert bpy.ops.scant.start_scan() == {"FINISHED"}
    sess = session.current_session()
    while not any(e for e in list(sess.events.queue) if e.kind == "capture"):
        time.sleep(0.01)
    assert bpy.ops.scant.abort_scan() == {"FINISHED"}
    wait(sess, s)
    assert s.status.startswith("aborted"), s.status
    n = len(Manifest(tmp_path / "p" / "manifest.jsonl").read())
    assert 0 < n < 18
    assert bpy.ops.scant.start_scan() == {"FINISHED"}
    wait(session.current_session(), s)
    assert s.status.startswith("complete") and f"{n} already on disk" in s.status
    records = Manifest(tmp_path / "p" / "manifest.jsonl").read()
    assert len({(r["view"], r["slice"]) for r in records}) == len(records) == 18


def test_steppers_camera_and_live_view(addon):
    s = addon
    assert bpy.ops.scant.connect() == {"FINISHED"}
    with pytest.raises(RuntimeError, match="not homed"):
        s.target_x = 10.0
        bpy.ops.scant.move_axis(axis="x")
    assert bpy.ops.scant.home() == {"FINISHED"} and s.homed
    from blender_addon import session

    hw = session.devices(s).config.hardware
    for axis, value in (("x", 12.5), ("y", 90.0), ("z", -47.0)):
        setattr(s, f"target_{axis}", value)
        assert bpy.ops.scant.move_axis(axis=axis) == {"FINISHED"}
        cal = getattr(hw, axis)
        want = cal.from_microsteps(cal.to_microsteps(value))  # the nearest microstep
        assert getattr(s, f"pos_{axis}") == pytest.approx(want, abs=1e-4)
        assert abs(want - value) <= 0.5 / cal.microsteps_per_unit + 1e-9
    s.target_x = 500.0
    with pytest.raises(RuntimeError, match="outside the soft limits"):
        bpy.ops.scant.move_axis(axis="x")
    assert "nothing moved" in s.status and s.pos_x == pytest.approx(12.5, abs=0.2)
    assert bpy.ops.scant.zero_y() == {"FINISHED"} and s.pos_y == pytest.approx(0.0, abs=1e-6)
    assert bpy.ops.scant.snapshot() == {"FINISHED"}
    img = bpy.data.images["scant live view"]
    w, h = img.size
    assert w >= 160 and w * 240 == h * 320 and s.focus_score > 0  # a preview frame, the sensor's aspect
    assert "scant histogram" in bpy.data.images
    s.exposure_us = 200000.0  # far too long: auto exposure brings it back under clipping
    assert bpy.ops.scant.apply_camera() == {"FINISHED"}
    bpy.ops.scant.snapshot()
    over = s.overexposed_fraction
    assert bpy.ops.scant.auto_exposure() == {"FINISHED"}
    assert s.exposure_us < 200000.0
    bpy.ops.scant.snapshot()
    assert s.overexposed_fraction < over


def test_every_class_registers_and_unregisters():
    import blender_addon

    bpy.ops.wm.read_factory_settings(use_empty=True)
    blender_addon.register()
    names = [c.__name__ for c in blender_addon.CLASSES if "_PG_" not in c.__name__]  # groups: not in bpy.types
    assert len(names) > 25 and all(hasattr(bpy.types, n) for n in names)
    assert bpy.context.scene.scant.bl_rna.identifier == "SCANT_PG_settings"  # the one PointerProperty on the scene
    # ... and the runtime state on the window manager, which is not saved (test_blender_addon.py).
    assert bpy.context.window_manager.scant_runtime.bl_rna.identifier == "SCANT_PG_runtime"
    assert all(n.startswith(("SCANT_", "VIEW3D_PT_scant_")) for n in names)
    blender_addon.unregister()
    assert not any(hasattr(bpy.types, n) for n in names)
