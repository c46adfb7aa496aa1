"""The scan runner on the simulated scanner: plan order, nothing lost, resume after every kind of failure."""

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from scant_core.config import ScanConfig, load_config, save_config
from scant_core.hardware.sim_firmware import SimClock
from scant_core.hardware.simulated import SimulatedScannerRig
from scant_core.project import Manifest
from scant_core.scanning import ScanError, ScanRunner, ViewProcessor, plan_scan, verify_project

ROOT = Path(__file__).resolve().parents[1]


def small_config(**scan) -> ScanConfig:
    cfg = ScanConfig(project_name="beetle")
    cfg.camera.width_px, cfg.camera.height_px, cfg.camera.sensor_height_mm = 320, 240, 9.825
    cfg.scan.x = {"min_deg": -20.0, "max_deg": 20.0, "step_deg": 40.0}
    cfg.scan.y = {"min_deg": 0.0, "max_deg": 360.0, "step_deg": 180.0}
    cfg.scan.z = {"min_mm": -58.0, "max_mm": -42.0, "step_mm": 8.0}
    for k, v in scan.items():
        setattr(cfg.scan, k, v)
    return ScanConfig.model_validate(cfg.model_dump())


def new_rig(cfg) -> SimulatedScannerRig:
    """A rig whose Tics age with the wall clock, as real ones do: the runner records each Tic's
    uptime against the wall time and calls a Tic whose uptime fell behind reset. With time passing
    only in the driver's waits, a resume seconds later (a loaded machine) would look like a reset."""
    return SimulatedScannerRig(cfg.hardware, clock=SimClock(realtime=True))


def run(cfg, root, rig=None, **kw):
    rig = rig or new_rig(cfg)
    return ScanRunner(cfg, root, rig.scanner(), rig.camera(cfg), **kw).run(), rig


def assert_complete(root, cfg):
    report = verify_project(root, cfg)
    assert report["listed"] == report["planned"] == len(cfg.views()) * len(cfg.slices())
    assert report["missing"] == [] and report["duplicated"] == [] and report["unreadable"] == []
    assert report["unplanned_files"] == []
    assert not list(Path(root).glob("raw/*/.*"))  # no temporary files left


def test_plan_is_x_outer_y_middle_z_inner_and_y_turns_forward():
    cfg = small_config(y={"min_deg": 0.0, "max_deg": 360.0, "step_deg": 90.0})
    plan = plan_scan(cfg)
    assert [(c.x_deg, c.y_deg) for c in plan[::3]] == [(-20, 0), (-20, 90), (-20, 180), (-20, 270),
                                                        (20, 0), (20, 90), (20, 180), (20, 270)]
    # The yaw axis never unwinds: the second X level continues past 360.
    assert [c.y_target_deg for c in plan[::3]] == [0, 90, 180, 270, 360, 450, 540, 630]
    assert [c.z_mm for c in plan[:3]] == [-58, -50, -42]
    assert plan[4].file == "raw/x-020.0_y+090.0/z-050.000.tif"


def test_a_complete_scan_lists_every_capture_with_its_positions(tmp_path):
    cfg = small_config()
    events = []
    res, rig = run(cfg, tmp_path, events=events.append)
    assert res.state == "complete" and res.captured_now == 12
    assert_complete(tmp_path, cfg)
    recs = Manifest(tmp_path / "manifest.jsonl").read()
    for r in recs:
        assert r["x_actual_deg"] == pytest.approx(r["x_deg"], abs=0.12)  # within a microstep
        assert r["z_actual_mm"] == pytest.approx(r["z_mm"], abs=0.003)
        assert r["exposure_us"] == cfg.camera.exposure_us
    assert recs[-1]["y_actual_deg"] == pytest.approx(360 + 180)  # forward, not unwound
    kinds = [e.kind for e in events]
    assert kinds[0] == "start" and kinds[-1] == "done" and kinds.count("view_done") == 4
    caps = [e for e in events if e.kind == "capture"]
    assert [e.done for e in caps] == list(range(1, 13)) and caps[-1].remaining_s == 0
    assert all(not rig.firmware(a).energized for a in "xyz")
    assert load_config(tmp_path / "scan.yaml") == cfg


def test_processing_while_scanning_gets_every_view_including_the_last(tmp_path):
    cfg = small_config()
    seen = []

    def slow_stage(view, files):
        time.sleep(0.15)  # slower than capturing: the bounded queue pushes back
        assert len(files) == 3 and all(f.is_file() for f in files)
        seen.append(view)

    proc = ViewProcessor([slow_stage], workers=1, max_pending=1)
    res, _ = run(cfg, tmp_path, processor=proc)
    proc.close()
    assert seen == [v for v in dict.fromkeys(c.view for c in plan_scan(cfg))]
    assert res.processed_views == seen  # the scan waited for the queue before reporting


def test_abort_stops_cleanly_and_resume_finishes(tmp_path):
    cfg = small_config()
    stop = threading.Event()

    def events(e):
        if e.kind == "capture" and e.done == 5:
            stop.set()

    res, rig = run(cfg, tmp_path, events=events, abort=stop)
    assert res.state == "aborted" and res.captured_now == 5
    assert all(not rig.firmware(a).energized for a in "xyz")
    # Another machine's Tics (no record of this one's yaw): refused, nothing captured.
    with pytest.raises(ScanError, match=r"axis Y .*no record of its angle.*'scant home --y-is 180'"):
        run(cfg, tmp_path)
    res2, _ = run(cfg, tmp_path, rig=rig)
    assert (res2.captured_now, res2.already_done) == (7, 5)
    assert_complete(tmp_path, cfg)


def test_camera_failures_are_retried_then_reported(tmp_path):
    cfg = small_config()
    rig = new_rig(cfg)
    cam = rig.camera(cfg, fail_captures=2)
    retries = []
    res = ScanRunner(cfg, tmp_path, rig.scanner(), cam, retries=2,
                     events=lambda e: e.kind == "retry" and retries.append(e)).run()
    assert res.state == "complete" and len(retries) == 2
    other = tmp_path / "second"
    rig = new_rig(cfg)
    cam = rig.camera(cfg)
    runner = ScanRunner(cfg, other, rig.scanner(), cam, retries=1)
    orig = cam.capture
    calls = {"n": 0}

    def flaky():
        calls["n"] += 1
        if calls["n"] == 4:
            cam.fail_captures = 2  # this capture fails twice: more than one retry allows
        return orig()

    cam.capture = flaky
    with pytest.raises(ScanError, match=r"capture .* failed after 2 attempts.*3 of 12 captures are safe.*--resume"):
        runner.run()
    assert all(not rig.firmware(a).energized for a in "xyz")
    run(cfg, other, rig=rig)
    assert_complete(other, cfg)


def test_unplugged_tic_mid_scan_then_resume(tmp_path):
    cfg = small_config()
    rig = new_rig(cfg)
    rig.devices["y"].unplug_after_transfers = 400
    with pytest.raises(ScanError, match=r"Tic T500 #00100002: device unplugged"):
        run(cfg, tmp_path, rig=rig)
    records = Manifest(tmp_path / "manifest.jsonl").read()
    assert 0 < len(records) < 12
    # Plugged back in: the Tic lost power with the cable, so its counter (Y's angle) is gone and the
    # resume refuses, naming the axis and the angle to set by hand.
    dev = rig.devices["y"]
    dev.plugged = True
    dev.firmware.power_cycle()
    last = records[-1]["y_actual_deg"]
    with pytest.raises(ScanError, match=rf"axis Y .*reset or power-cycled.*'scant home --y-is {last:g}'"):
        run(cfg, tmp_path, rig=rig)
    # The user turns Y back to that angle and says so; the scan then finishes where it was.
    y = rig.hardware.y
    dev.firmware.axis.physical = (last - y.home_position) * y.microsteps_per_unit
    with rig.scanner() as sc:
        sc.set_y(last)
    run(cfg, tmp_path, rig=rig)
    assert_complete(tmp_path, cfg)


def test_disk_preflight_and_full_disk_mid_scan(tmp_path, monkeypatch):
    cfg = small_config()
    import shutil as sh

    real_usage = sh.disk_usage
    monkeypatch.setattr(sh, "disk_usage", lambda p: real_usage(p)._replace(free=100_000))
    with pytest.raises(ScanError, match=r"needs 2.8 MB for 12 captures but only 100.0 kB is free"):
        run(cfg, tmp_path)
    monkeypatch.setattr(sh, "disk_usage", real_usage)
    assert not (tmp_path / "manifest.jsonl").exists()  # refused before anything moved

    writes = {"n": 0}
    real_imwrite = cv2.imwrite

    def filling_disk(path, img, params=()):
        writes["n"] += 1
        if writes["n"] > 6:
            Path(path).write_bytes(b"")  # ENOSPC: nothing usable written
            return False
        return real_imwrite(path, img, params)

    monkeypatch.setattr(cv2, "imwrite", filling_disk)
    with pytest.raises(ScanError, match=r"could not write image.*6 of 12 captures are safe"):
        _, rig = run(cfg, tmp_path, rig=(rig := new_rig(cfg)))
    state = (tmp_path / "scan_state.json").read_text()
    assert '"failed"' in state
    monkeypatch.setattr(cv2, "imwrite", real_imwrite)
    res, _ = run(cfg, tmp_path, rig=rig)
    assert res.already_done == 6
    assert_complete(tmp_path, cfg)


def test_resume_with_a_changed_plan_is_refused(tmp_path):
    cfg = small_config()
    stop = threading.Event()
    stop.set()
    run(cfg, tmp_path, abort=stop)
    changed = small_config(z={"min_mm": -60.0, "max_mm": -40.0, "step_mm": 5.0})
    with pytest.raises(ScanError, match="different plan"):
        run(changed, tmp_path)


def test_kill_9_mid_scan_then_cli_resume(tmp_path):
    cfg = small_config()
    cfg_path = save_config(cfg, tmp_path / "plan.yaml")
    root = tmp_path / "scan"
    scant = [sys.executable, "-m", "scant_core.cli"]
    proc = subprocess.Popen(scant + ["scan", str(cfg_path), "--simulate", "--out", str(root)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT)
    deadline = time.time() + 120
    manifest = root / "manifest.jsonl"
    while time.time() < deadline:
        if manifest.exists() and len(manifest.read_text().splitlines()) >= 4:
            break
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    n_before = len(Manifest(manifest).read())
    assert 4 <= n_before < 12, "the scan should have been killed mid-way"
    done = subprocess.run(scant + ["scan", "--resume", str(root), "--simulate"], capture_output=True, text=True,
                          cwd=ROOT, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "complete" in done.stderr
    assert_complete(root, cfg)


def test_a_cameras_own_file_is_kept_byte_for_byte(tmp_path):
    cfg = small_config()
    rig = new_rig(cfg)
    cam = rig.camera(cfg)
    plain = cam.capture

    def with_jpeg():
        frame = plain()
        frame.encoded = cv2.imencode(".jpg", frame.image[:, :, ::-1])[1].tobytes()
        frame.encoded_suffix = ".jpg"
        return frame

    cam.capture = with_jpeg
    ScanRunner(cfg, tmp_path, rig.scanner(), cam).run()
    recs = Manifest(tmp_path / "manifest.jsonl").read()
    assert all(r["original"].endswith(".jpg") and (tmp_path / r["original"]).is_file() for r in recs)
    jpg = (tmp_path / recs[0]["original"]).read_bytes()
    assert jpg[:2] == b"\xff\xd8"
    assert_complete(tmp_path, cfg)


def test_a_limit_switch_hit_mid_scan_stops_it_with_a_clear_error(tmp_path):
    cfg = small_config()
    rig = new_rig(cfg)
    x = cfg.hardware.x
    # A forward end-stop where the calibration says there is none: at +10 deg.
    rig.firmware("x").axis.forward_switch = (10.0 - x.home_position) * x.microsteps_per_unit
    with pytest.raises(ScanError, match=r"forward limit switch active.*6 of 12 captures are safe"):
        run(cfg, tmp_path, rig=rig)  # the second X level (+20 deg) runs into it
    assert all(not rig.firmware(a).energized for a in "xyz")
    assert len(Manifest(tmp_path / "manifest.jsonl").read()) == 6


def test_a_scan_killed_after_y_turned_resumes_in_a_new_process_at_the_true_yaw(tmp_path):
    """The simulated rig persists between processes (SCANT_SIM_STATE), as a real scanner does; the
    resumed captures are where the journal says, and the images equal an uninterrupted scan's."""
    cfg = small_config(y={"min_deg": 0.0, "max_deg": 360.0, "step_deg": 90.0})
    cfg_path = save_config(cfg, tmp_path / "plan.yaml")
    root = tmp_path / "scan"
    scant = [sys.executable, "-m", "scant_core.cli"]
    proc = subprocess.Popen(scant + ["scan", str(cfg_path), "--simulate", "--out", str(root)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT)
    manifest = root / "manifest.jsonl"
    per_view = len(cfg.slices())
    deadline = time.time() + 120
    while time.time() < deadline:  # killed once the second view (Y at 90 deg) has begun
        if manifest.exists() and len(manifest.read_text().splitlines()) >= per_view + 1:
            break
        time.sleep(0.01)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    before = Manifest(manifest).read()
    assert per_view < len(before) < len(cfg.views()) * per_view
    assert any(r["y_deg"] != 0.0 for r in before)
    done = subprocess.run(scant + ["scan", "--resume", str(root), "--simulate"], capture_output=True, text=True,
                          cwd=ROOT, timeout=300)
    assert done.returncode == 0, done.stderr
    records = Manifest(manifest).read()
    assert_complete(root, cfg)
    hw = cfg.hardware
    for r in records:  # recorded and true agree to within a microstep (where the home switch tripped)
        true = r["simulated_true_pose"]
        for axis, rec, key in (("y", "y_actual_deg", "y_deg"), ("x", "x_actual_deg", "x_deg"),
                               ("z", "z_actual_mm", "z_mm")):
            assert abs(r[rec] - true[key]) <= 1.0 / getattr(hw, axis).microsteps_per_unit, (axis, r)
    # The same plan, uninterrupted, on a throw-away rig: every image agrees.
    ref_root = tmp_path / "ref"
    run(cfg, ref_root)
    from scant_core.project import read_image

    def smooth(path):  # 8 x 8 blocks: the sensor noise differs (it is drawn from the true pose, and where
        img = read_image(path).astype(np.float32)  # the home switch tripped varies within a microstep)
        return cv2.resize(img, (img.shape[1] // 8, img.shape[0] // 8), interpolation=cv2.INTER_AREA)

    diffs = {r["file"]: float(np.abs(smooth(root / r["file"]) - smooth(ref_root / r["file"])).max())
             for r in records}
    # What a yaw off by a degree looks like, for scale (a resume that re-zeroed Y is off by 90).
    off = small_config(y={"min_deg": 1.0, "max_deg": 360.0, "step_deg": 90.0})
    run(off, tmp_path / "off")
    first = plan_scan(cfg)[0].file
    one_step = float(np.abs(smooth(tmp_path / "off" / plan_scan(off)[0].file) - smooth(ref_root / first)).max())
    assert max(diffs.values()) < one_step / 3, (max(diffs.values()), one_step)
