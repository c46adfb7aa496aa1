"""Blender conventions (issue 20, item 6), on real bpy: every operator polls and says why it is greyed
out; per-invocation parameters are operator properties; file writers have no undo; the long operations
(Remove Pin, Measure, Render Inspection) run off the main thread, Esc cancels them leaving the scene as it was,
and they complete when left alone. Tiny meshes and 64 x 48 px renders keep it fast."""

import threading
import time
from types import SimpleNamespace

import bpy
import numpy as np
import pytest
import trimesh
from PIL import Image


def _mesh_object(name, vertices, faces):
    me = bpy.data.meshes.new(name)
    me.from_pydata(np.asarray(vertices, float).tolist(), [], np.asarray(faces, int).tolist())
    obj = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    obj.select_set(True)
    return obj


def _pinned_ball():
    """A ball of radius 3 mm with a 0.25 mm pin through it along Z (the scan frame's yaw axis)."""
    ball = trimesh.creation.icosphere(subdivisions=3, radius=3.0)
    pin = trimesh.creation.cylinder(radius=0.25, height=16.0, sections=16)
    pin.apply_translation((0.0, 0.0, 2.0))
    solid = trimesh.boolean.union([ball, pin])
    return _mesh_object("specimen", solid.vertices, solid.faces)


def _co(obj):
    v = np.empty(len(obj.data.vertices) * 3)
    obj.data.vertices.foreach_get("co", v)
    return v.reshape(-1, 3)


def _drive(op_class, job, events="TIMER", timeout_s=120.0):
    """Feed the operator's own modal method timer events (or one Esc) as Blender's event loop would."""
    reports = []
    fake = SimpleNamespace(_job=job.start(), _timer=None, report=lambda kind, text: reports.append(text))
    if events == "ESC":
        return op_class.modal(fake, bpy.context, SimpleNamespace(type="ESC")), reports
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        got = op_class.modal(fake, bpy.context, SimpleNamespace(type="TIMER"))
        if got != {"RUNNING_MODAL"}:
            return got, reports
        time.sleep(0.05)
    raise AssertionError(f"{job.label} still running after {timeout_s} s")


def _scan_camera(view="v1"):
    cam = bpy.data.objects.new(f"cam {view}", bpy.data.cameras.new(f"cam {view}"))
    bpy.context.scene.collection.objects.link(cam)
    cam.location = (0.0, -40.0, 0.0)
    cam.rotation_euler = (np.pi / 2, 0.0, 0.0)  # looking along +Y at the origin
    cam["scant_view"] = view
    scene = bpy.context.scene
    scene.scant.view = view
    scene.render.resolution_x, scene.render.resolution_y = 640, 480
    return cam


def test_every_registered_operator_defines_poll(addon):
    ops = [c for c in addon.CLASSES if c.__name__.startswith("SCANT_OT_")]
    assert len(ops) > 30
    assert [c.__name__ for c in ops if not callable(getattr(c, "poll", None))] == []


def test_poll_greys_out_with_the_reason(addon):
    s = bpy.context.scene.scant
    for op, reason in [(bpy.ops.scant.remove_pin, "select the specimen's mesh"),
                       (bpy.ops.scant.start_scan, "open a scan project first"),
                       (bpy.ops.scant.abort_scan, "no scan is running"),
                       (bpy.ops.scant.render_inspection, "import the scan's cameras first"),
                       (bpy.ops.scant.disconnect, "nothing is connected"),
                       (bpy.ops.scant.straighten, "rig it first")]:
        assert not op.poll()
        with pytest.raises(RuntimeError, match=reason):
            op()
    obj = _mesh_object("ball", *(lambda m: (m.vertices, m.faces))(trimesh.creation.icosphere(2, 2.0)))
    assert bpy.ops.scant.remove_pin.poll() and bpy.ops.scant.smooth.poll()
    bpy.ops.object.mode_set(mode="EDIT")
    with pytest.raises(RuntimeError, match="switch to Object Mode"):
        bpy.ops.scant.remove_pin()
    assert bpy.ops.scant.smooth.poll()  # smoothing the selected vertices works in Edit Mode
    bpy.ops.object.mode_set(mode="OBJECT")
    assert obj.mode == "OBJECT"
    # A running scan has the devices: hardware operators wait, and Abort Scan becomes available.
    from blender_addon import session

    abort = threading.Event()
    s.project_dir = "/tmp"
    session._SESSION = session.ScanSession(None, threading.Thread(target=abort.wait, daemon=True), abort)
    session._SESSION.thread.start()
    for op in (bpy.ops.scant.connect, bpy.ops.scant.move_axis, bpy.ops.scant.start_scan, bpy.ops.scant.open_project):
        with pytest.raises(RuntimeError, match="a scan is running"):
            op()
    assert bpy.ops.scant.abort_scan.poll()
    assert "scan" in session.shutdown(timeout_s=5)
    assert not bpy.ops.scant.abort_scan.poll()


def test_parameters_are_operator_properties_starting_from_the_scene(addon):
    s = bpy.context.scene.scant
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=3.0)
    noisy = sphere.vertices + np.random.default_rng(0).normal(0, 0.05, sphere.vertices.shape)
    obj = _mesh_object("ball", noisy, sphere.faces)
    before = _co(obj)
    assert bpy.ops.scant.smooth(method="laplacian", iterations=3, factor=0.2) == {"FINISHED"}
    assert s.status.startswith("laplacian smoothing") and "3 iterations" in s.status
    assert (s.smooth_method, s.smooth_iterations) == ("taubin", 10)  # the scene's settings untouched
    moved = np.linalg.norm(_co(obj) - before, axis=1)
    assert moved.max() > 1e-3
    assert bpy.ops.scant.smooth() == {"FINISHED"}  # no arguments: the panel's (scene's) settings
    assert s.status.startswith("taubin smoothing") and "10 iterations" in s.status
    # Fill Holes' largest hole: a 5-sided hole stays open under a limit of 4 edges, closes without one.
    me = obj.data
    import bmesh

    bm = bmesh.new()
    bm.from_mesh(me)
    bm.verts.ensure_lookup_table()
    bmesh.ops.delete(bm, geom=[bm.verts[0]], context="VERTS")  # an icosahedron corner: a 5-sided hole
    bm.to_mesh(me)
    bm.free()
    assert bpy.ops.scant.fill_holes(max_sides=4) == {"FINISHED"}
    assert "0 hole(s) filled" in s.status and "more sides than the limit 4" in s.status
    assert bpy.ops.scant.fill_holes(mode="centre") == {"FINISHED"}
    assert "1 hole(s) filled; watertight: yes" in s.status


def test_render_inspection_takes_samples_size_and_path(addon, tmp_path):
    _mesh_object("ball", *(lambda m: (m.vertices, m.faces))(trimesh.creation.icosphere(2, 3.0)))
    _scan_camera()
    out = tmp_path / "inspect.png"
    assert bpy.ops.scant.render_inspection(samples=2, percentage=10, filepath=str(out)) == {"FINISHED"}
    with Image.open(out) as im:
        assert im.size == (64, 48)
    assert bpy.context.scene.scant.render_path == "//inspection.png"  # the operator's, not the scene's


def test_file_writers_and_hardware_have_no_undo_and_data_changers_do(addon):
    ops = bpy.types
    for name in ("SCANT_OT_measure", "SCANT_OT_gauge_table", "SCANT_OT_render_inspection",
                 "SCANT_OT_export_landmarks", "SCANT_OT_start_scan", "SCANT_OT_move_axis", "SCANT_OT_open_project"):
        assert "UNDO" not in getattr(ops, name).bl_options, name
    for name in ("SCANT_OT_remove_pin", "SCANT_OT_fill_holes", "SCANT_OT_smooth", "SCANT_OT_auto_rig",
                 "SCANT_OT_import_scan", "SCANT_OT_render_turntable"):
        assert "UNDO" in getattr(ops, name).bl_options, name


def test_remove_pin_modal_esc_leaves_the_mesh_and_otherwise_removes_the_pin(addon):
    from blender_addon.operators.postprocess import SCANT_OT_remove_pin, pin_removal_job
    from blender_addon.postprocess import mesh as pm

    obj = _pinned_ball()
    before = _co(obj)
    assert before[:, 2].max() > 9.0  # the pin stands 7 mm above the ball
    job = pin_removal_job(obj, 0.75, "fill")
    got, reports = _drive(SCANT_OT_remove_pin, job, "ESC")
    assert got == {"CANCELLED"} and "cancelled; nothing was changed" in reports[0]
    job.wait()  # the worker ends on its own; its result is dropped
    assert job.result is not None  # it did find the pin, and the mesh still has it
    assert np.array_equal(_co(obj), before)
    assert bpy.context.window_manager.scant_runtime.job == ""

    got, reports = _drive(SCANT_OT_remove_pin, pin_removal_job(obj, 0.75, "fill"))
    assert got == {"FINISHED"}, reports
    after = _co(obj)
    assert after[:, 2].max() < 3.05 and after[:, 2].min() > -3.05  # no pin left above or below the ball
    assert pm.is_watertight(obj)
    assert "watertight: yes" in bpy.context.scene.scant.status
    assert obj.get("scant_steps") is not None and "remove_pin" in str(obj["scant_steps"])


def test_remove_pin_finds_no_pin_thinner_than_the_radius_it_is_given(addon):
    obj = _pinned_ball()
    before = _co(obj)
    with pytest.raises(RuntimeError, match="no pin found"):
        bpy.ops.scant.remove_pin(max_radius=0.1)  # the pin is 0.25 mm: thicker than allowed
    assert np.array_equal(_co(obj), before)
    assert bpy.ops.scant.remove_pin(max_radius=0.75) == {"FINISHED"}
    assert _co(obj)[:, 2].max() < 3.05


def test_render_inspection_in_a_child_blender_completes_or_cancels(addon, tmp_path):
    from blender_addon import session
    from blender_addon.operators.postprocess import SCANT_OT_render_inspection, inspection_render_job

    obj = _mesh_object("ball", *(lambda m: (m.vertices, m.faces))(trimesh.creation.icosphere(2, 3.0)))
    before = _co(obj)
    _scan_camera()
    out = tmp_path / "child.png"
    got, reports = _drive(SCANT_OT_render_inspection, inspection_render_job("v1", out, 2, 10))
    assert got == {"FINISHED"}, reports
    with Image.open(out) as im:
        assert im.size == (64, 48)
        assert np.asarray(im)[..., :3].max() > 0  # something lit is in view
    assert bpy.data.images.get("child.png") is not None  # loaded to look at

    out.unlink()
    job = inspection_render_job("v1", out, 64, 100)  # 640 x 480 at 64 samples: long enough to cancel
    got, reports = _drive(SCANT_OT_render_inspection, job, "ESC")
    assert got == {"CANCELLED"} and "nothing was written" in reports[0]
    assert job.runner._proc.poll() is not None  # the child is gone
    assert not out.exists() and np.array_equal(_co(obj), before)

    # unregister() (session.shutdown) stops a render that is still running.
    job = inspection_render_job("v1", out, 64, 100).start()
    session.add_runner(job)
    assert "job" in session.shutdown()
    assert job.runner._proc.poll() is not None and not out.exists()


def test_turntable_render_in_a_child_blender_writes_every_frame(addon, tmp_path):
    from blender_addon.operators.turntable import SCANT_OT_render_turntable, turntable_render_job

    obj = _mesh_object("ball", *(lambda m: (m.vertices, m.faces))(trimesh.creation.box((4.0, 2.0, 1.0))))
    world = bpy.data.worlds.new("grey")  # the factory-empty scene has no light: a grey sky lights the box
    world.node_tree.nodes["Background"].inputs["Color"].default_value = (0.5, 0.5, 0.5, 1.0)
    bpy.context.scene.world = world
    assert bpy.ops.scant.render_turntable(frames=3, width=64, height=48, render=False) == {"FINISHED"}
    before = _co(obj)
    gif = tmp_path / "turn.gif"
    got, reports = _drive(SCANT_OT_render_turntable, turntable_render_job("1 object(s) turning", None, gif, 64, 48,
                                                                          1))
    assert got == {"FINISHED"}, reports
    with Image.open(gif) as im:
        assert im.size == (64, 48) and im.n_frames == 3
        frames = []
        for i in range(3):
            im.seek(i)
            frames.append(np.asarray(im.convert("L"), float))
    assert np.abs(frames[1] - frames[0]).mean() > 1.0  # the box turned between frames
    assert np.array_equal(_co(obj), before)


def test_pin_cut_on_arrays_matches_the_bmesh_cut_and_keeps_uvs_materials_groups_and_flags(addon):
    """Remove Pin cuts the mesh's arrays on its worker and swaps the result in; the bmesh cut it
    replaced (mesh.cut_pin) is the reference. UVs and a vertex group's weights linear in the position
    must come back exactly as interpolation gives them, materials and edge flags where they were."""
    from blender_addon.postprocess import mesh as pm
    from scant_core.postprocess.pin import find_pin
    from scant_core.postprocess.pin_cut import cut_pin_arrays

    def decorated():
        obj = _pinned_ball()
        me = obj.data
        loops = np.empty(len(me.loops), np.int64)
        me.loops.foreach_get("vertex_index", loops)
        co = _co(obj)
        me.uv_layers.new(name="other")
        uv = me.uv_layers.new(name="UVMap")
        me.uv_layers.active = uv
        uv.data.foreach_set("uv", (0.5 + co[loops, :2] / 10).ravel())
        for name in ("left", "right"):
            me.materials.append(bpy.data.materials.new(name))
        obj["materials"] = [m.name for m in me.materials]
        centre_x = np.array([p.center.x for p in me.polygons])
        me.polygons.foreach_set("material_index", (centre_x > 0).astype(np.int32))
        ends = np.empty(len(me.edges) * 2, np.int64)
        me.edges.foreach_get("vertices", ends)
        sharp = (co[ends.reshape(-1, 2), 0] > 0.5).all(axis=1)
        me.attributes.new("sharp_edge", "BOOLEAN", "EDGE").data.foreach_set("value", sharp)
        g = obj.vertex_groups.new(name="gauge_1")
        for i, y in enumerate(co[:, 1]):
            g.add([i], float(0.5 + y / 10), "REPLACE")
        return obj

    reference, obj = decorated(), decorated()
    pin = find_pin(*pm.mesh_arrays(reference))
    want = pm.cut_pin(reference, pin, "fill")
    got = pm.cut_pin_result(obj, cut_pin_arrays(pm.read_mesh_arrays(obj), pin), pin)
    assert want.watertight and got.watertight and pm.is_watertight(obj)
    assert (got.holes_filled, got.removed_fragments) == (want.holes_filled, want.removed_fragments)
    v, f = pm.mesh_arrays(obj)
    rv, rf = pm.mesh_arrays(reference)
    from scipy.spatial import cKDTree

    assert cKDTree(v).query(rv)[0].max() < 1e-4  # every vertex of the bmesh cut is there
    assert cKDTree(rv).query(v)[0].max() < 0.05  # the few more lie on the cut (triangles, not quads)
    vol = trimesh.Trimesh(v, f, process=False).volume
    assert abs(vol / trimesh.Trimesh(rv, rf, process=False).volume - 1) < 1e-5
    assert v[:, 2].max() < 3.05 and v[:, 2].min() > -3.05

    me = obj.data
    assert me.uv_layers.keys() == ["other", "UVMap"] and me.uv_layers.active.name == "UVMap"
    loops = np.empty(len(me.loops), np.int64)
    me.loops.foreach_get("vertex_index", loops)
    uv = np.empty(len(me.loops) * 2)
    me.uv_layers["UVMap"].data.foreach_get("uv", uv)
    assert np.abs(uv.reshape(-1, 2) - (0.5 + v[loops, :2] / 10)).max() < 1e-5
    assert [m.name for m in me.materials] == list(obj["materials"])
    mat = np.empty(len(me.polygons), np.int32)
    me.polygons.foreach_get("material_index", mat)
    tri = np.array([p.vertices[:] for p in me.polygons])
    xs = v[tri, 0]
    assert (mat[(xs > 1e-3).all(axis=1)] == 1).all() and (mat[(xs < -1e-3).all(axis=1)] == 0).all()
    assert set(np.unique(mat)) == {0, 1}
    ends = np.array([e.vertices[:] for e in me.edges])
    sharp = np.array([e.use_edge_sharp for e in me.edges])
    far = (np.hypot(v[ends, 0], v[ends, 1]) > 1.5).all(axis=1)
    assert sharp[far & (v[ends, 0] > 0.5).all(axis=1)].all() and sharp.any()
    assert not sharp[(v[ends, 0] < 0.5).any(axis=1)].any()
    assert [g.name for g in obj.vertex_groups] == ["gauge_1"]
    weights = np.array([vert.groups[0].weight if len(vert.groups) else np.nan for vert in me.vertices])
    assert np.abs(weights - (0.5 + v[:, 1] / 10)).max() < 1e-5


def test_measure_runs_as_a_job_esc_writes_nothing_and_done_writes_the_rows(addon, tmp_path):
    import csv

    from blender_addon.operators.postprocess import SCANT_OT_measure, measure_job
    from blender_addon.postprocess.scene import use_millimetres
    from scant_core.project import ProjectPaths

    use_millimetres(bpy.context.scene)  # as Import Scan does: a unit is a millimetre
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=3.0)
    _mesh_object("ball", sphere.vertices, sphere.faces)
    s = bpy.context.scene.scant
    s.project_dir, s.project_name = str(tmp_path), "ball"
    table = ProjectPaths(tmp_path).measurements_csv
    got, reports = _drive(SCANT_OT_measure, measure_job(bpy.context, "distance"), "ESC")
    assert got == {"CANCELLED"} and "cancelled" in reports[0]
    assert not table.exists()  # the rows are written when the job is applied, never by a dropped one

    got, reports = _drive(SCANT_OT_measure, measure_job(bpy.context, "distance"))
    assert got == {"FINISHED"}, reports
    assert abs(s.area_mm2 / sphere.area - 1) < 1e-4 and abs(s.volume_mm3 / sphere.volume - 1) < 1e-4
    with open(table, newline="") as fh:
        rows = {r["quantity"]: float(r["value"]) for r in csv.DictReader(fh)}
    assert abs(rows["volume"] / sphere.volume - 1) < 1e-4, rows


def test_gauge_steps_run_as_a_job_esc_writes_nothing_and_done_measures_the_steps(addon, tmp_path):
    from blender_addon.operators.postprocess import SCANT_OT_gauge_table, gauge_job
    from blender_addon.postprocess.scene import use_millimetres
    from scant_core.project import ProjectPaths

    use_millimetres(bpy.context.scene)
    heights = [1.0, 1.5, 1.6]  # three treads side by side: steps of 0.5 and 0.1 mm
    boxes = []
    for i, h in enumerate(heights):
        b = trimesh.creation.box((2.0, 3.0, h))
        b.apply_translation((2.0 * i, 0.0, h / 2))
        boxes.append(b)
    solid = trimesh.boolean.union(boxes)
    v, f = trimesh.remesh.subdivide_to_size(solid.vertices, solid.faces, 0.2)
    obj = _mesh_object("gauge", v, f)
    for i, h in enumerate(heights):
        top = (np.abs(v[:, 0] - 2.0 * i) < 0.7) & (np.abs(v[:, 1]) < 1.2) & (np.abs(v[:, 2] - h) < 1e-6)
        obj.vertex_groups.new(name=f"gauge_{i}").add(np.flatnonzero(top).tolist(), 1.0, "REPLACE")
    s = bpy.context.scene.scant
    s.project_dir, s.project_name = str(tmp_path), "gauge"
    table = ProjectPaths(tmp_path).measurements_csv
    got, reports = _drive(SCANT_OT_gauge_table, gauge_job(bpy.context, "0.5, 0.1", False), "ESC")
    assert got == {"CANCELLED"} and not table.exists() and "scant gauge steps" not in bpy.data.texts

    got, reports = _drive(SCANT_OT_gauge_table, gauge_job(bpy.context, "0.5, 0.1", False))
    assert got == {"FINISHED"}, reports
    assert "2 steps measured" in s.status and table.exists()
    text = bpy.data.texts["scant gauge steps"].as_string()
    assert "nominal mm" in text and len(text.strip().splitlines()) == 3
    worst = float(s.status.split("worst error ")[1].split(" ")[0])
    assert worst < 0.5  # µm: flat treads, exact heights


LEGS = [f"leg_{p}_{s}" for p in ("front", "middle", "hind") for s in ("left", "right")]


@pytest.fixture
def real_scan(small_model, tmp_path):
    """The small model's project as a real scan has it: the model and scan.yaml, no ground_truth/, no rig."""
    import shutil

    root = tmp_path / "real scan"
    shutil.copytree(small_model / "model", root / "model",
                    ignore=shutil.ignore_patterns("rig.json", "specimen.blend", "evaluation.json"))
    shutil.copy(small_model / "scan.yaml", root / "scan.yaml")
    assert not (root / "ground_truth").exists()
    return root


def test_rig_specimen_without_ground_truth_rigs_from_the_shape_as_a_job(addon, real_scan):
    """Rig Specimen's default is the automatic rig (a worker thread; Esc leaves the mesh unrigged); the
    ground-truth option is refused on a real scan, in poll and in the job, saying what to do; with an
    armature selected it binds to that one."""
    from blender_addon.operators.postprocess import SCANT_OT_rig_specimen, rig_specimen_job
    from blender_addon.postprocess import mesh as pm
    from blender_addon.postprocess import scene

    s = bpy.context.scene.scant
    s.project_dir = str(real_scan)
    obj = scene.import_model(real_scan)
    bpy.context.view_layer.objects.active = obj
    obj.select_set(True)
    s.use_ground_truth = True
    assert not bpy.ops.scant.rig_specimen.poll()
    with pytest.raises(RuntimeError, match="no ground truth .*untick 'Synthetic ground truth'"):
        bpy.ops.scant.rig_specimen()
    with pytest.raises(pm.PostprocessError, match=r"no ground truth \(a real scan.*untick 'Synthetic ground truth'"):
        rig_specimen_job(bpy.context, use_ground_truth=True)  # an operator property set by a script
    s.use_ground_truth = False
    assert bpy.ops.scant.rig_specimen.poll()

    before = _co(obj)
    job = rig_specimen_job(bpy.context, pitch_mm=0.3)  # coarse voxels: the cancelled worker ends sooner
    got, reports = _drive(SCANT_OT_rig_specimen, job, "ESC")
    assert got == {"CANCELLED"} and "nothing was changed" in reports[0]
    job.wait()
    assert obj.parent is None and not [o for o in bpy.data.objects if o.type == "ARMATURE"]
    assert np.array_equal(_co(obj), before) and not obj.vertex_groups

    got, reports = _drive(SCANT_OT_rig_specimen, rig_specimen_job(bpy.context), timeout_s=300)
    assert got == {"FINISHED"}, reports
    assert "6 of 6 legs, 2 of 2 antennae" in reports[-1]
    arm = obj.parent
    assert arm is not None and arm.type == "ARMATURE"
    names = {b.name for b in arm.data.bones}
    assert {f"{leg}_{seg}" for leg in LEGS for seg in ("femur", "tibia", "tarsus")} <= names
    assert {"head", "thorax", "abdomen", "antenna_left_scape", "antenna_right_flagellum"} <= names
    assert all(len(v.groups) == 1 and v.groups[0].weight == 1.0 for v in obj.data.vertices)  # rigid

    # An armature selected with the mesh (the user's, here the automatic one): bound to it, each vertex
    # to its nearest bone (checked on a sample by the point-segment distance), no new armature made.
    arm.select_set(True)
    bpy.context.view_layer.objects.active = obj
    assert bpy.ops.scant.rig_specimen() == {"FINISHED"}  # a script's call: the same job, waited for
    assert f"bound to {arm.name}" in s.status and obj.parent == arm
    assert [o.name for o in bpy.data.objects if o.type == "ARMATURE"] == [arm.name]
    heads = np.array([tuple(b.head_local) for b in arm.data.bones])
    axes = np.array([tuple(b.tail_local) for b in arm.data.bones]) - heads
    sample = np.random.default_rng(0).choice(len(obj.data.vertices), 400, replace=False)
    pts = _co(obj)[sample]
    t = np.clip(np.einsum("pbk,bk->pb", pts[:, None] - heads, axes) / (axes ** 2).sum(1), 0, 1)
    nearest = np.linalg.norm(pts[:, None] - (heads + t[..., None] * axes), axis=2).argmin(axis=1)
    groups = {g.index: g.name for g in obj.vertex_groups}
    bound = [groups[obj.data.vertices[int(i)].groups[0].group] for i in sample]
    bone_names = [b.name for b in arm.data.bones]
    assert np.mean([bound[k] == bone_names[nearest[k]] for k in range(len(sample))]) > 0.98


def test_a_scan_without_ground_truth_is_rigged_and_animated(real_scan, tmp_path, capsys):
    """`scant animate`'s Blender side (helpers/animate_render.py, in this process) asked for the ground
    truth's rig on a real scan: it says it has none, rigs the model from its shape, walks it and writes
    the glTF; with `scant rig`'s model/rig.json there, that rig is used instead."""
    import importlib.util
    import json
    from pathlib import Path

    path = Path(__file__).resolve().parent.parent / "blender_addon" / "helpers" / "animate_render.py"
    spec = importlib.util.spec_from_file_location("animate_render_under_test", path)
    animate_render = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(animate_render)
    job = {"project": str(real_scan), "rig": "ground-truth", "gltf": str(tmp_path / "walk.glb"),
           "motion": {"gait": "tripod", "fps": 12.0, "frames": 6, "frequency": 2.0}}
    (tmp_path / "job.json").write_text(json.dumps(job))
    assert animate_render.main(str(tmp_path / "job.json")) == 0
    out, err = capsys.readouterr()
    assert "no ground truth (a real scan" in err and "rigging the model from its shape" in err
    assert "6 of 6 legs" in err
    result = json.loads(out.strip().splitlines()[-1])
    assert result["frames"] == 6 and result["written"] == [str(tmp_path / "walk.glb")]
    glb = (tmp_path / "walk.glb").read_bytes()
    doc = json.loads(glb[20:20 + int.from_bytes(glb[12:16], "little")])
    assert doc["animations"] and {f"{leg}_femur" for leg in LEGS} <= {n.get("name") for n in doc["nodes"]}
    # The walk moves the mesh: a tarsus's vertices are elsewhere at another frame.
    from blender_addon.postprocess.rig import posed_vertices

    arm = next(o for o in bpy.data.objects if o.type == "ARMATURE")
    mesh = next(o for o in arm.children if o.type == "MESH")  # the specimen (the studio look adds a floor)
    group = mesh.vertex_groups["leg_front_left_tarsus"].index
    tarsus = np.array([any(e.group == group for e in v.groups) for v in mesh.data.vertices])
    sc = bpy.context.scene
    sc.frame_set(1)
    first = posed_vertices(mesh)[tarsus]
    sc.frame_set(4)
    assert tarsus.sum() > 10 and np.linalg.norm(posed_vertices(mesh)[tarsus] - first, axis=1).max() > 0.05  # mm

    # `scant rig`'s rig.json (here this rig's bones) is the project's automatic rig: used, and said so.
    bones = [{"name": b.name, "head": list(b.head_local), "tail": list(b.tail_local),
              "parent": b.parent.name if b.parent else None} for b in arm.data.bones]
    (real_scan / "model" / "rig.json").write_text(json.dumps({"bones": bones}))
    bpy.ops.wm.read_factory_settings(use_empty=True)
    obj, arm2 = animate_render.load_rigged_specimen(real_scan, "ground-truth", drop_pin=False)
    assert "using its automatic rig instead" in capsys.readouterr().err
    assert {b.name for b in arm2.data.bones} == {b["name"] for b in bones} and obj.parent == arm2
