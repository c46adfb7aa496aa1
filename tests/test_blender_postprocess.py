"""Post-processing in real bpy: pin removal, hole filling, smoothing, measurement, rigging, wing planes,
scanner lighting. Each operator is a thin layer over a plain function; both are exercised here."""

import json

import bpy
import cv2
import numpy as np
import pytest
import trimesh

from scant_core.meshio import read_labelled_ply
from scant_core.synthetic.specimen import make_arthropod, make_gauge_blocks


def mesh_object(name, vertices, faces):
    me = bpy.data.meshes.new(name)
    me.from_pydata(np.asarray(vertices).tolist(), [], np.asarray(faces).tolist())
    obj = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    obj.select_set(True)
    return obj


def select_vertices(obj, flags):
    """Select exactly these vertices (and no edge or face), as in edit mode's vertex select."""
    import bmesh

    # Through bmesh: in bpy 5.0, Mesh.edges.foreach_set("select", ...) crashes the process.
    bm = bmesh.new()
    bm.from_mesh(obj.data)
    for el in (*bm.faces, *bm.edges):
        el.select = False
    for v, f in zip(bm.verts, flags):
        v.select = bool(f)
    bm.to_mesh(obj.data)
    bm.free()


@pytest.fixture(scope="module")
def specimen():
    sp = make_arthropod(seed=3)
    return sp, sp.solid(), sp.solid(exclude=("pin",))


def test_pin_removal_and_hole_filling_on_the_specimen_with_its_pin(addon, specimen):
    from blender_addon.postprocess import mesh as pm

    sp, with_pin, body = specimen
    pin_r = 0.25
    obj = mesh_object("specimen", with_pin.vertices, with_pin.faces)
    assert bpy.ops.scant.remove_pin() == {"FINISHED"}
    assert "pin (radius 0.25" in bpy.context.scene.scant.status
    assert pm.is_watertight(obj)
    v, f = pm.mesh_arrays(obj)
    out = trimesh.Trimesh(v, f, process=False)
    assert out.is_watertight and out.body_count == 1
    # The volume is the specimen's (the pin outside the body is gone, the body kept).
    assert abs(out.volume / body.volume - 1) < 0.02
    assert abs(out.volume / body.volume - 1) < 0.2 * abs(with_pin.volume / body.volume - 1)
    # No vertex inside the pin's cylinder lies outside the body (beyond the cut's stub).
    r = np.hypot(v[:, 0], v[:, 1])
    sd = trimesh.proximity.signed_distance(body, v[r < pin_r])  # > 0 inside
    assert sd.min() > -0.05
    # Nothing of the specimen went: the surface of the body is still all there, outside the pin radius.
    pts, face = trimesh.sample.sample_surface(body, 20000, seed=1)
    keep = np.hypot(pts[:, 0], pts[:, 1]) > 1.2 * pin_r
    d = trimesh.proximity.closest_point(out, pts[keep])[1]
    assert d.max() < 0.005  # 5 µm: a re-triangulated sliver at the cut, nothing removed
    # ... and every vertex removed lay on the pin (within its radius, or its head on the axis).
    res_pts = np.array(with_pin.vertices)[trimesh.proximity.closest_point(out, with_pin.vertices)[1] > 1e-4]
    assert len(res_pts) > 50
    assert np.all(np.hypot(res_pts[:, 0], res_pts[:, 1]) < 2.3 * pin_r)


def test_pin_removal_on_a_reconstruction(addon, small_model):
    """On a real visual-hull model of the small scan: the pin goes, the body stays, the mesh stays closed."""
    from blender_addon.postprocess import mesh as pm
    from blender_addon.postprocess import scene as sc

    obj = sc.import_model(small_model)
    res = pm.remove_pin(obj)
    assert len(res.pin.cuts) >= 1 and res.removed_vertices > 20
    assert pm.is_watertight(obj)  # the cut is closed as part of the removal
    gv, gf, gl, names = read_labelled_ply(small_model / "ground_truth" / "specimen.ply")
    truth = trimesh.Trimesh(gv, gf, process=False)
    _, _, tri = trimesh.proximity.closest_point(truth, res.removed_points)
    # Removed vertices are the pin's: nearest the true pin, or within the radius the model's pin
    # has at a cut (a reconstruction's pin is fatter where it meets the body).
    near_pin = np.asarray(gl)[tri] == names.index("pin")
    r = np.hypot(res.removed_points[:, 0], res.removed_points[:, 1])
    assert np.all(near_pin | (r < 1.2 * max(c.radius for c in res.pin.cuts)))


def test_no_pin_is_a_clear_error(addon):
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=3.0)
    mesh_object("ball", sphere.vertices, sphere.faces)
    with pytest.raises(RuntimeError, match="no pin found"):
        bpy.ops.scant.remove_pin()
    assert "no pin found" in bpy.context.scene.scant.status


def test_operators_without_a_mesh_are_greyed_out_with_the_reason(addon):
    # poll() fails with its poll_message_set reason, which Blender shows on the greyed-out button.
    with pytest.raises(RuntimeError, match="select the specimen's mesh"):
        bpy.ops.scant.smooth()
    with pytest.raises(RuntimeError, match="select the specimen's mesh"):
        bpy.ops.scant.measure()
    bpy.context.scene.scant.view = "x+000.0_y+000.0"
    with pytest.raises(RuntimeError, match="import the scan's cameras first"):
        bpy.ops.scant.scanner_lighting()


def test_fill_holes_closes_cut_and_smoothing_keeps_volume(addon):
    from blender_addon.postprocess import mesh as pm

    rng = np.random.default_rng(0)
    s = trimesh.creation.icosphere(subdivisions=4, radius=5.0)
    v = s.vertices * (1 + 0.02 * rng.standard_normal((len(s.vertices), 1)))
    keep = ~((s.triangles_center[:, 2] > 4.0) | (s.triangles_center[:, 0] > 4.2))  # two holes
    obj = mesh_object("noisy", v, s.faces[keep])
    assert not pm.is_watertight(obj)
    assert bpy.ops.scant.fill_holes() == {"FINISHED"}
    assert pm.is_watertight(obj)
    # Smoothing: a noisy closed sphere loses its noise, not its volume.
    closed = mesh_object("noisy closed", v, s.faces)
    bpy.context.view_layer.objects.active = closed
    vol0 = trimesh.Trimesh(v, s.faces).volume
    rough0 = np.std(np.linalg.norm(v, axis=1))
    for method in ("taubin", "laplacian"):
        bpy.context.scene.scant.smooth_method = method
        assert bpy.ops.scant.smooth() == {"FINISHED"}
        v1, f1 = pm.mesh_arrays(closed)
        assert abs(trimesh.Trimesh(v1, f1).volume / vol0 - 1) < 0.02  # no shrinkage
        assert np.std(np.linalg.norm(v1, axis=1)) < 0.5 * rough0  # the noise is smoothed


def test_smoothing_a_selection_moves_only_it(addon):
    from blender_addon.postprocess import mesh as pm

    s = trimesh.creation.icosphere(subdivisions=3, radius=5.0)
    rng = np.random.default_rng(1)
    obj = mesh_object("sel", s.vertices + 0.1 * rng.standard_normal(s.vertices.shape), s.faces)
    sel = s.vertices[:, 2] > 2.0
    select_vertices(obj, sel)
    v0, _ = pm.mesh_arrays(obj)
    pm.smooth(obj, "taubin", 5, 0.5, selected_only=True)
    v1, _ = pm.mesh_arrays(obj)
    moved = np.linalg.norm(v1 - v0, axis=1) > 1e-9
    assert moved[sel].mean() > 0.9 and not moved[~sel].any()


def test_area_volume_and_distance_match_trimesh_in_any_unit_scale(addon, specimen, tmp_path):
    from blender_addon.postprocess import measure

    _, _, body = specimen
    obj = mesh_object("body", body.vertices, body.faces)
    s = bpy.context.scene
    s.unit_settings.scale_length = 0.001  # 1 unit = 1 mm
    area, vol = measure.area_and_volume(obj)
    assert area == pytest.approx(body.area, rel=1e-6) and vol == pytest.approx(body.volume, rel=1e-6)
    # The same specimen modelled in centimetres (0.1 units per mm, 1 unit = 1 cm) measures the same.
    obj2 = mesh_object("body_cm", body.vertices / 10.0, body.faces)
    s.unit_settings.scale_length = 0.01
    a2, v2 = measure.area_and_volume(obj2)
    assert a2 == pytest.approx(body.area, rel=1e-6) and v2 == pytest.approx(body.volume, rel=1e-6)
    # An object scale counts too.
    obj2.scale = (2.0, 2.0, 2.0)
    bpy.context.view_layer.update()
    assert measure.area_and_volume(obj2)[1] == pytest.approx(8 * body.volume, rel=1e-6)
    s.unit_settings.scale_length = 0.001
    # Distance between two picked vertices, and the CSV named for the specimen.
    i, j = int(np.argmin(body.vertices[:, 0])), int(np.argmax(body.vertices[:, 0]))
    pick = np.zeros(len(body.vertices), bool)
    pick[[i, j]] = True
    select_vertices(obj, pick)
    assert measure.picked_distance(obj) == pytest.approx(np.linalg.norm(body.vertices[i] - body.vertices[j]))
    s.scant.project_dir, s.scant.project_name = str(tmp_path), "weevil_0042"
    bpy.context.view_layer.objects.active = obj
    assert bpy.ops.scant.measure() == {"FINISHED"}
    import csv

    rows = list(csv.DictReader(open(tmp_path / "measurements.csv")))
    got = {r["quantity"]: float(r["value"]) for r in rows}
    assert {r["specimen"] for r in rows} == {"weevil_0042"}
    assert got["volume"] == pytest.approx(body.volume, rel=1e-4)
    assert got["distance"] == pytest.approx(np.ptp(body.vertices[[i, j]], axis=0)[0], rel=0.2)


def test_gauge_table_reports_the_three_steps(addon, tmp_path):
    """The gauge scene's true surface (as an ideal reconstruction) measures the nominal steps."""
    from blender_addon.postprocess import measure
    from scant_core.meshio import write_labelled_ply

    gb = make_gauge_blocks()
    project = tmp_path / "gb"
    write_labelled_ply(project / "ground_truth" / "specimen.ply", gb.vertices, gb.faces, gb.labels, gb.label_names)
    (project / "ground_truth" / "specimen.json").write_text(json.dumps({"labels": gb.label_names, **gb.info}))
    solid = gb.solid()
    v, f = trimesh.remesh.subdivide_to_size(solid.vertices, solid.faces, 0.12)
    rng = np.random.default_rng(0)
    v = v + rng.normal(0, 0.002, v.shape)  # 2 µm of surface noise
    obj = mesh_object("gauge", v, f)
    from blender_addon.postprocess.scene import use_millimetres

    use_millimetres(bpy.context.scene)  # as importing a scan does; the fresh scene's unit is the metre
    s = bpy.context.scene.scant
    s.project_dir = str(project)
    # Without marked treads and without asking for the ground truth: refused (a real scan has no truth).
    with pytest.raises(RuntimeError, match="mark the tread tops"):
        bpy.ops.scant.gauge_table()
    with pytest.raises(measure.PostprocessError, match="gauge_0"):
        measure.gauge_table(obj, project)
    # The true treads, explicitly: this test uses the ground truth on purpose.
    s.use_ground_truth = True
    assert bpy.ops.scant.gauge_table() == {"FINISHED"}
    rows, table = measure.gauge_table(obj, project, use_ground_truth=True)
    assert [r.nominal_mm for r in rows] == [0.5, 0.1, 0.05]
    for r in rows:
        assert abs(r.error_um) < 1.0 and 0.001 < r.std_mm < 0.004
    assert "nominal mm" in table and len(table.splitlines()) == 4
    assert "scant gauge steps" in bpy.data.texts
    # Vertex groups marked by hand give the same table.
    heights = gb.info["tread_heights_mm"]
    for i, h in enumerate(heights):
        g = obj.vertex_groups.new(name=f"gauge_{i}")
        lo, hi = -1.5 + 2.0 * i + 0.3, -1.5 + 2.0 * (i + 1) - 0.3
        idx = np.flatnonzero((v[:, 0] > lo) & (v[:, 0] < hi) & (np.abs(v[:, 1]) < 1.7) & (np.abs(v[:, 2] - (h - 1.5)) < 0.01))
        g.add(idx.tolist(), 1.0, "REPLACE")
    rows2, _ = measure.gauge_table(obj, None, [0.5, 0.1, 0.05])
    for a, b in zip(rows, rows2):
        assert b.mean_mm == pytest.approx(a.mean_mm, abs=0.002)


def test_rig_moves_each_segment_rigidly(addon, specimen, tmp_path):
    from blender_addon.postprocess import rig
    from scant_core.meshio import write_labelled_ply

    sp, _, body = specimen
    project = tmp_path / "p"
    write_labelled_ply(project / "ground_truth" / "specimen.ply", sp.vertices, sp.faces, sp.labels, sp.label_names)
    (project / "ground_truth" / "specimen.json").write_text(json.dumps({"labels": sp.label_names, **sp.info}))
    obj = mesh_object("body", body.vertices, body.faces)
    bpy.context.scene.scant.project_dir = str(project)
    bpy.context.scene.scant.use_ground_truth = True  # the synthetic joints on purpose (a test of the rig)
    assert bpy.ops.scant.rig_specimen() == {"FINISHED"}
    arm = obj.parent
    assert arm is not None and arm.type == "ARMATURE" and len(arm.data.bones) == 3 + 18 + 4
    groups = {g.index: g.name for g in obj.vertex_groups}
    owner = np.array([groups[max(v.groups, key=lambda e: e.weight).group] if len(v.groups) else "" for v in obj.data.vertices])
    assert all(len(v.groups) == 1 for v in obj.data.vertices)  # rigid: one bone each, weight 1
    rest = rig.posed_vertices(obj)
    # Bend the left hind knee by 40°: tibia and tarsus turn rigidly about it, the rest stays still.
    pb = arm.pose.bones["leg_hind_left_tibia"]
    pb.rotation_mode = "XYZ"
    pb.rotation_euler = (np.radians(40), 0, 0)
    bpy.context.view_layer.update()
    posed = rig.posed_vertices(obj)
    moved = np.linalg.norm(posed - rest, axis=1) > 1e-4
    for seg in ("leg_hind_left_tibia", "leg_hind_left_tarsus"):
        sel = owner == seg
        assert sel.sum() > 10 and moved[sel].all()
        a, b = rest[sel], posed[sel]
        da = np.linalg.norm(a[:, None] - a[None], axis=-1)
        db = np.linalg.norm(b[:, None] - b[None], axis=-1)
        assert np.abs(da - db).max() < 1e-4  # distances within the segment preserved
    still = ~np.isin(owner, ["leg_hind_left_tibia", "leg_hind_left_tarsus"])
    assert not moved[still].any()
    pb.rotation_euler = (0, 0, 0)
    # Straighten the abdomen: it was bent down a little; afterwards it lies along the body axis.
    bpy.context.scene.scant.bone = "abdomen"
    bpy.context.view_layer.objects.active = arm
    assert bpy.ops.scant.straighten() == {"FINISHED"}
    bpy.context.view_layer.update()
    pm = arm.pose.bones["abdomen"].matrix
    head, tail = np.array(pm.translation), np.array(arm.pose.bones["abdomen"].tail)
    thorax = arm.data.bones["thorax"]
    axis = np.array(thorax.tail_local - thorax.head_local)
    direction = (tail - head) / np.linalg.norm(tail - head)
    assert direction @ (-axis / np.linalg.norm(axis)) > 0.9999
    moved = np.linalg.norm(rig.posed_vertices(obj) - rest, axis=1) > 1e-4
    assert moved[owner == "abdomen"].mean() > 0.99 and not moved[owner == "head"].any()


def best_wing_view(project):
    """The view that sees most of the left wing: its name, the wing's pixels, the wing's label index."""
    names = json.loads((project / "ground_truth" / "specimen.json").read_text())["labels"]
    wl = names.index("wing_left")
    best = max((project / "ground_truth" / "labels").glob("*.png"),
               key=lambda p: (cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) == wl).sum())
    return best.stem, cv2.imread(str(best), cv2.IMREAD_GRAYSCALE) == wl, wl


def _gt_object(project):
    v, f, _, _ = read_labelled_ply(project / "ground_truth" / "specimen.ply")
    return mesh_object("truth", v, f)


def test_wing_plane_is_transparent_off_the_wing_and_covers_it_in_its_view(addon, small_model, tmp_path):
    from blender_addon.postprocess import lighting, scene as sc, wing

    project = small_model
    view, wing_mask, _ = best_wing_view(project)
    assert wing_mask.sum() > 200
    cams = {c["scant_view"]: c for c in sc.import_cameras(project, link_images=False)}
    res = wing.create_wing_plane(project, view, wing_mask=wing_mask)
    # The plane's vertices lie on the rays through the crop's pixel grid (it covers the crop exactly).
    from scant_core.poses import load_cameras_json

    cam = load_cameras_json(project / "cameras" / "cameras.json")[view]
    verts = np.array([tuple(v.co) for v in res.obj.data.vertices])
    uv, z = cam.project(verts)
    x0, y0, x1, y1 = res.crop
    grid = np.array([(u, v) for v in np.linspace(y0, y1, 13) for u in np.linspace(x0, x1, 13)])
    assert np.abs(uv - grid).max() < 1e-3 and np.allclose(z, res.depth_mm)  # float32 vertices
    mat = res.obj.data.materials[0]
    links = {(l.from_socket.name, l.to_socket.name) for l in mat.node_tree.links}
    assert ("Alpha", "Alpha") in links and mat.surface_render_method == "BLENDED"
    # Rendered alone from its source camera, the plane is opaque exactly on the wing.
    out = lighting.render_inspection(cams[view], tmp_path / "wing.png", samples=4, matte=True)
    alpha = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)[:, :, 3] > 127
    cut = cv2.imread(str(project / "cutouts" / f"{view}.png"), cv2.IMREAD_UNCHANGED)[:, :, 3] > 0
    want = wing_mask & cut
    iou = (alpha & want).sum() / (alpha | want).sum()
    assert iou > 0.95, iou
    assert not alpha[y0:y1, x0:x1][~want[y0:y1, x0:x1]].mean() > 0.01  # transparent off the wing


def test_a_fitted_wing_plane_lies_in_the_wing(addon, small_model, tmp_path):
    """Fitted to the membrane it covers, the plane is right from other views too, not only its own."""
    from blender_addon.postprocess import lighting, scene as sc, wing

    project = small_model
    view, wing_mask, wl = best_wing_view(project)
    truth = _gt_object(project)
    gv, gf, gl, _ = read_labelled_ply(project / "ground_truth" / "specimen.ply")
    tri = gv[gf[np.asarray(gl) == wl]]
    wing_normal = np.linalg.svd(tri.reshape(-1, 3) - tri.reshape(-1, 3).mean(0))[2][-1]
    cams = {c["scant_view"]: c for c in sc.import_cameras(project, link_images=False)}
    view_plane = wing.create_wing_plane(project, view, wing_mask=wing_mask, mesh_obj=truth, name="v")
    fitted = wing.create_wing_plane(project, view, wing_mask=wing_mask, mesh_obj=truth, orient="fit", name="f")
    angle = lambda a: np.degrees(np.arccos(min(1.0, abs(a @ wing_normal))))  # noqa: E731
    assert angle(fitted.normal) < 5.0 < angle(view_plane.normal)
    # Still exact in its own view: rendered alone, it is opaque on the wing's pixels.
    truth.hide_render = True
    view_plane.obj.hide_render = True
    out = lighting.render_inspection(cams[view], tmp_path / "fit.png", samples=4, matte=True)
    alpha = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)[:, :, 3] > 127
    cut = cv2.imread(str(project / "cutouts" / f"{view}.png"), cv2.IMREAD_UNCHANGED)[:, :, 3] > 0
    want = wing_mask & cut
    assert (alpha & want).sum() / (alpha | want).sum() > 0.95


def test_scanner_lighting_render_matches_the_view(addon, small_model, tmp_path):
    from blender_addon.postprocess import lighting, scene as sc

    project = small_model
    _gt_object(project)
    cams = sc.import_cameras(project, link_images=False)
    cam = cams[len(cams) // 2]
    view = cam["scant_view"]
    bpy.context.scene.scant.view = view
    assert bpy.ops.scant.scanner_lighting() == {"FINISHED"}
    domes = [o for o in bpy.data.objects if o.name.startswith("dome ")]
    rings = [o for o in bpy.data.objects if o.name.startswith(("LED ring", "diffuser"))]
    assert len(domes) == 2 and len(rings) == 4
    record = next(v for v in json.loads((project / "cameras" / "cameras.json").read_text())["views"] if v["view"] == view)
    sensor = json.loads((project / "cameras" / "cameras.json").read_text())["sensor"]["width_mm"]
    assert cam.data.lens == pytest.approx(record["K"][0][0] * sensor / record["width"], rel=1e-6)
    assert (bpy.context.scene.render.resolution_x, bpy.context.scene.render.resolution_y) == (record["width"], record["height"])
    out = lighting.render_inspection(cam, tmp_path / "matte.png", samples=8, matte=True)
    alpha = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)[:, :, 3]
    gt = cv2.imread(str(project / "ground_truth" / "masks" / f"{view}.png"), cv2.IMREAD_GRAYSCALE) > 127
    a = alpha > 64  # the truth marks pixels covered in any part
    assert a.shape == gt.shape
    assert (a & gt).sum() / (a | gt).sum() >= 0.95
    # The lit render: the dome shows behind the specimen, grey and neither black nor blown out.
    lit = lighting.render_inspection(cam, tmp_path / "lit.png", samples=4, resolution_percentage=25, denoise=False)
    img = cv2.imread(str(lit), cv2.IMREAD_UNCHANGED)
    corner = img[:5, :5, :3].astype(float).mean()
    assert 60 < corner < 250
    # A turntable turns the specimen once, steadily.
    empty = lighting.setup_turntable([bpy.data.objects["truth"]], frames=40)
    s = bpy.context.scene
    s.frame_set(21)
    assert empty.rotation_euler[2] == pytest.approx(np.pi, rel=1e-3)
    s.frame_set(1)


def test_import_brings_the_model_in_mm_with_texture_and_matching_cameras(addon, small_model):
    from blender_addon.postprocess import mesh as pm

    s = bpy.context.scene
    s.scant.project_dir = str(small_model)
    assert bpy.ops.scant.import_scan() == {"FINISHED"}
    obj = bpy.data.objects["specimen"]
    # Millimetres, the scan's frame: the vertices are the PLY's, unchanged, and the mesh is closed.
    ply = trimesh.load(small_model / "model" / "specimen.ply", process=False)
    v, f = pm.mesh_arrays(obj)
    assert s.unit_settings.scale_length == pytest.approx(0.001) and s.unit_settings.length_unit == "MILLIMETERS"
    assert np.allclose(v.min(0), ply.bounds[0], atol=1e-4) and np.allclose(v.max(0), ply.bounds[1], atol=1e-4)
    assert pm.is_watertight(obj)
    tex = [n for m in obj.data.materials for n in m.node_tree.nodes if n.type == "TEX_IMAGE"]
    assert tex and tex[0].image.size[0] > 0 and obj.data.uv_layers
    # Cameras: one per view, same focal length, sensor, resolution and pose; EDOF linked.
    from scant_core.poses import load_cameras_json

    cams = load_cameras_json(small_model / "cameras" / "cameras.json")
    objs = [o for o in bpy.data.objects if o.type == "CAMERA"]
    assert len(objs) == len(cams)
    pts = np.asarray(ply.vertices)[::50]
    for o in objs:
        c = cams[o["scant_view"]]
        assert o.data.sensor_width == pytest.approx(13.1, rel=1e-6)
        assert o.data.lens == pytest.approx(c.K[0, 0] * o.data.sensor_width / c.width, rel=1e-6)
        assert o.data.background_images[0].image.filepath.endswith(f"{o['scant_view']}.tif")
        # A point projects to the same pixel through Blender's camera as through the scan's.
        from bpy_extras.object_utils import world_to_camera_view
        from mathutils import Vector

        uv, _ = c.project(pts)
        for p, want in zip(pts[:20], uv[:20]):
            ndc = world_to_camera_view(s, o, Vector(p))
            got = (ndc.x * c.width, (1 - ndc.y) * c.height)
            assert np.allclose(got, want, atol=1e-3)
    assert (s.render.resolution_x, s.render.resolution_y) == (c.width, c.height)
    # The GLB is Y-up as glTF wants; Blender's glTF importer brings it back into the scan's frame
    # (upright; the file is in metres, glTF's unit, and the importer converts to the scene's unit: mm here).
    before = set(bpy.data.objects)
    bpy.ops.import_scene.gltf(filepath=str(small_model / "model" / "specimen.glb"))
    glb = next(o for o in bpy.data.objects if o not in before and o.type == "MESH")
    gv, _ = pm.mesh_arrays(glb)
    M = np.array(glb.matrix_world)
    gv = gv @ M[:3, :3].T + M[:3, 3]
    assert np.allclose(gv.min(0), ply.bounds[0], atol=1e-3) and np.allclose(gv.max(0), ply.bounds[1], atol=1e-3)


def test_wing_fragments_can_be_removed(addon, small_model):
    from blender_addon.postprocess import wing

    project = small_model
    view, mask, wl = best_wing_view(project)
    obj = _gt_object(project)
    n0 = len(obj.data.vertices)
    gv, gf, gl, _ = read_labelled_ply(project / "ground_truth" / "specimen.ply")
    wing_verts = np.unique(gf[np.asarray(gl) == wl])
    res = wing.create_wing_plane(project, view, wing_mask=mask, mesh_obj=obj, remove_vertices=True)
    assert res.removed_vertices > 0 and len(obj.data.vertices) == n0 - res.removed_vertices
    # Only the wing went: what is left of the wing's vertices is what the view does not see of it.
    from blender_addon.postprocess.mesh import mesh_arrays

    left = trimesh.Trimesh(*mesh_arrays(obj), process=False)
    d = trimesh.proximity.closest_point(left, gv[np.setdiff1d(np.arange(len(gv)), wing_verts)][::7])[1]
    assert np.mean(d < 1e-6) > 0.97
