"""``scant selftest`` end to end on the simulated rig, and the faults it exists to find."""

import json
import struct
import subprocess
import sys
from pathlib import Path


from scant_core.config import ScanConfig
from scant_core.hardware.selftest import SelftestOptions, run_selftest
from scant_core.hardware.simulated import SimulatedScannerRig
from scant_core.hardware.tic import Setting

SCANT = Path(sys.executable).with_name("scant")


def small_config():
    cfg = ScanConfig()
    cfg.camera.width_px, cfg.camera.height_px = 256, 192
    return ScanConfig.model_validate(cfg.model_dump())


def by_name(report):
    return {c.name: c for c in report.checks}


def test_selftest_cli_passes_on_the_simulated_scanner_and_writes_its_report(tmp_path):
    from scant_core.config import save_config

    cfg = save_config(small_config(), tmp_path / "scan.yaml")
    done = subprocess.run([str(SCANT), "selftest", "--simulate", "--config", str(cfg), "--out", str(tmp_path),
                           "--json"], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    doc = json.loads(done.stdout)
    saved = json.loads((tmp_path / "selftest.json").read_text())
    assert doc["passed"] and saved["passed"]
    names = [c["name"] for c in saved["checks"]]
    for expected in ("x: Tic", "y: Tic", "z: Tic", "x: limit switch and homing", "x: homing repeatability",
                     "z: lost steps", "camera: settings round trip", "z: backlash (focus from both sides)",
                     "disk space"):
        assert expected in names
    assert done.stderr.count("pass ") == len(names)


def test_a_tic_with_other_stored_settings_is_configured_and_read_back(tmp_path):
    rig = SimulatedScannerRig(small_config().hardware)
    for a in "xyz":  # EEPROM: full steps, a low current, other speeds
        fw = rig.firmware(a)
        fw.eeprom[Setting.STEP_MODE] = 0
        fw.eeprom[Setting.CURRENT_LIMIT] = 1
        struct.pack_into("<I", fw.eeprom, Setting.MAX_SPEED, 123_000)
        fw.settings[:] = fw.eeprom
        fw._load_motion_settings()
    report = run_selftest(rig.scanner(), None, small_config(), tmp_path)
    checks = by_name(report)
    assert report.passed, [c.detail for c in report.checks if not c.passed]
    assert checks["x: Tic"].values["step_mode_read"] == 8 and checks["z: Tic"].values["current_ma_read"] == 343
    assert checks["z: backlash (focus from both sides)"].skipped


def test_lost_steps_fail_the_selftest_with_a_non_zero_exit_worth_of_detail(tmp_path):
    rig = SimulatedScannerRig(small_config().hardware)
    rig.firmware("x").axis.slip, rig.firmware("x").axis.slip_direction = 0.1, 1  # stalls moving away from home
    report = run_selftest(rig.scanner(), None, small_config(), tmp_path)
    checks = by_name(report)
    assert not report.passed
    assert not checks["x: lost steps"].passed and "misses steps" in checks["x: lost steps"].detail
    assert checks["x: lost steps"].values["shift_steps"] > 8
    assert checks["z: lost steps"].passed
    assert json.loads((tmp_path / "selftest.json").read_text())["passed"] is False


def test_a_bouncing_switch_fails_repeatability(tmp_path):
    rig = SimulatedScannerRig(small_config().hardware)
    rig.firmware("z").axis.bounce = 400.0  # microsteps of chatter before the switch
    report = run_selftest(rig.scanner(), None, small_config(), tmp_path, SelftestOptions(repeats=4))
    checks = by_name(report)
    assert not checks["z: homing repeatability"].passed
    assert checks["z: homing repeatability"].values["spread_steps"] > 4
    assert checks["x: homing repeatability"].passed


def test_backlash_is_measured_with_the_camera(tmp_path):
    cfg = small_config()
    rig = SimulatedScannerRig(cfg.hardware)
    report = run_selftest(rig.scanner(), rig.camera(cfg), cfg, tmp_path, SelftestOptions(backlash_points=7))
    check = by_name(report)["z: backlash (focus from both sides)"]
    assert check.passed and abs(check.values["backlash_mm"]) < 0.05
    sweep = check.values["sweep_mm"]
    # A peak strictly inside the fine sweep, not at its ends: the sharpest plane was found.
    assert all(sweep[0] < p < sweep[-1] for p in check.values["peaks_mm"].values())


def test_z_backlash_is_found_by_the_focus_sweeps(tmp_path):
    cfg = small_config()
    cfg.camera.width_px, cfg.camera.height_px = 512, 384  # at 256 x 192 the focus curve is too flat to place
    rig = SimulatedScannerRig(cfg.hardware)
    z = cfg.hardware.z
    rig.firmware("z").axis.backlash = 1.2 * z.microsteps_per_unit  # 1.2 mm of play in the focus rail
    report = run_selftest(rig.scanner(), rig.camera(cfg), cfg, tmp_path)
    check = by_name(report)["z: backlash (focus from both sides)"]
    assert not check.passed
    assert abs(abs(check.values["backlash_mm"]) - 1.2) < 0.3, check.values
