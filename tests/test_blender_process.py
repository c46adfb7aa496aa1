"""The whole chain inside Blender (the Process panel) and a clean unregister: the stages a project lacks run
as scant commands in a child process that Esc (cancel) stops at once, and ``unregister()`` leaves no scan
thread, timer, job or device behind."""

import shutil
import threading
import time

import bpy
import pytest

from scant_core.project import ProjectPaths


@pytest.fixture
def unprocessed(small_scan, tmp_path):
    """The small scan as it is after stacking and masking: no cameras, no model."""
    dst = tmp_path / "p"
    shutil.copytree(small_scan, dst, ignore=shutil.ignore_patterns("cameras", "model", "report", "batch"))
    return dst


def test_missing_stages_are_what_the_project_lacks(unprocessed, tmp_path):
    from blender_addon.postprocess.process import missing_stages

    assert [c[0] for c in missing_stages(unprocessed)] == ["poses", "reconstruct"]
    assert missing_stages(unprocessed, "self-calibrate")[0][-1] == "--self-calibrate"
    assert missing_stages(unprocessed, "self-calibrate-distance")[0][2:] == ["--self-calibrate", "--refine"]
    ProjectPaths(unprocessed).mask(next(iter(sorted(p.stem for p in ProjectPaths(unprocessed).edof_images())))).unlink()
    assert [c[0] for c in missing_stages(unprocessed)] == ["process", "poses", "reconstruct"]
    with pytest.raises(ValueError, match="not a scan project"):
        missing_stages(tmp_path)


def test_the_runner_runs_the_stages_in_a_child_process_and_cancel_stops_it_keeping_what_was_done(unprocessed):
    from blender_addon.postprocess.process import ProcessRunner

    paths = ProjectPaths(unprocessed)
    r = ProcessRunner([["poses", str(unprocessed)], ["reconstruct", str(unprocessed)]]).start()
    t0 = time.monotonic()
    while r.stage == "poses" and r.poll():
        assert time.monotonic() - t0 < 120
        time.sleep(0.1)
    assert r.running and r.stage == "reconstruct" and paths.cameras_json.is_file()  # the first stage's output
    time.sleep(1.0)
    t1 = time.monotonic()
    r.cancel()
    assert time.monotonic() - t1 < 10 and not r.running and r.cancelled
    assert r._proc.poll() is not None  # the child is gone
    assert not paths.model_file("obj").exists()  # reconstruction stopped before it wrote a model
    assert paths.cameras_json.is_file() and "resume" in r.log[-1]


def test_the_runner_reports_a_failing_stage():
    from blender_addon.postprocess.process import ProcessRunner

    r = ProcessRunner([["poses", "/nonexistent/project"]]).start()
    while r.poll():
        time.sleep(0.05)
    assert r.returncode == 2 and "poses failed" in r.log[-1]
    assert any("nonexistent" in line for line in r.log)  # the command's own one-line error


def test_process_and_import_with_nothing_left_to_do_imports_the_model(small_model):
    import blender_addon

    bpy.ops.wm.read_factory_settings(use_empty=True)
    blender_addon.register()
    try:
        s = bpy.context.scene.scant
        assert not bpy.ops.scant.process_project.poll()  # no project folder yet
        s.project_dir = str(small_model)
        assert bpy.ops.scant.process_project() == {"FINISHED"}
        assert "nothing to do" in s.status and any(o.type == "MESH" for o in bpy.data.objects)
    finally:
        blender_addon.unregister()


def test_unregister_during_a_scan_and_a_job_leaves_nothing_running(tmp_path, unprocessed):
    import blender_addon
    from blender_addon import session
    from blender_addon.postprocess.process import ProcessRunner
    from test_blender_scanning import load_config_small

    bpy.ops.wm.read_factory_settings(use_empty=True)
    blender_addon.register()
    s = bpy.context.scene.scant
    load_config_small(tmp_path / "preset.yaml")
    s.preset_path = str(tmp_path / "preset.yaml")
    assert bpy.ops.scant.load_preset() == {"FINISHED"}
    s.project_dir = str(tmp_path / "scan")
    s.z_step = 0.5  # 9 slices a view: still scanning when unregister comes
    assert bpy.ops.scant.start_scan() == {"FINISHED"}
    job = ProcessRunner([["reconstruct", str(unprocessed)]]).start()
    session.add_runner(job)
    sess = session.current_session()
    while not any(e for e in list(sess.events.queue) if e.kind == "capture"):
        time.sleep(0.01)
    assert sess.running and bpy.app.timers.is_registered(session._TIMERS[0])
    timers = list(session._TIMERS)
    blender_addon.unregister()
    assert not sess.running and not any(t.name == "scant scan" and t.is_alive() for t in threading.enumerate())
    assert not any(bpy.app.timers.is_registered(t) for t in timers) and not session._TIMERS
    assert not job.running and job._proc.poll() is not None
    assert session._DEVICES is None and session.current_session() is None
    # What the scan captured before it stopped is on disk and listed, to resume from.
    from scant_core.project import Manifest

    records = Manifest(tmp_path / "scan" / "manifest.jsonl").read()
    assert records and all((tmp_path / "scan" / r["file"]).is_file() for r in records)
