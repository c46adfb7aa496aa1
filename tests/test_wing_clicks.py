"""Wing planes without typing: clicks on the wing refined by the cut-out into the wing's pixels, and
in real bpy the plane made from them riding on the nearest body bone."""

import json

import cv2
import numpy as np
import pytest

from scant_core.postprocess.wing import wing_from_clicks
from scant_core.project import ProjectPaths, read_image


def wing_views(project, n=4):
    """The views that see most wing (either wing: where they overlap, one region): name, truth, mask."""
    names = json.loads((project / "ground_truth" / "specimen.json").read_text())["labels"]
    wings = [names.index("wing_left"), names.index("wing_right")]
    out = []
    for p in sorted((project / "ground_truth" / "labels").glob("*.png")):
        lab = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        out.append((int(np.isin(lab, wings).sum()), p.stem, np.isin(lab, wings), lab, names))
    return sorted(out, reverse=True)[:n]


def clicks_on(region: np.ndarray, n: int, seed: int):
    """``n`` clicks well inside a region (5 px from its edge), as a user would put them."""
    ys, xs = np.nonzero(cv2.erode(region.astype(np.uint8), np.ones((11, 11), np.uint8)) > 0)
    pick = np.random.default_rng(seed).choice(len(xs), n, replace=False)
    return [(float(xs[i]), float(ys[i])) for i in pick]


def test_three_clicks_on_the_wing_find_its_pixels(small_scan):
    paths = ProjectPaths(small_scan)
    ious = []
    for k, (area, view, truth, lab, names) in enumerate(wing_views(small_scan)):
        spec = cv2.imread(str(paths.mask(view)), cv2.IMREAD_GRAYSCALE) > 0
        image = read_image(paths.edof_image(view))
        got = wing_from_clicks(image, spec, clicks_on(truth & spec, 3, k))
        ious.append((got & truth).sum() / (got | truth).sum())
        whole = (spec & truth).sum() / (spec | truth).sum()
        assert ious[-1] > 2 * whole, (view, ious[-1], whole)  # far from "every specimen pixel is wing"
    # Measured on this scan's four wingiest views: 0.80-0.95; the body's colour is the wing's nearly.
    assert np.median(ious) > 0.8 and min(ious) > 0.65, ious


def test_a_click_off_the_specimen_is_named():
    spec = np.zeros((40, 60), bool)
    spec[10:30, 10:50] = True
    img = np.full((40, 60, 3), 128, np.uint8)
    with pytest.raises(ValueError, match=r"click \(5.0, 5.0\) is off the specimen"):
        wing_from_clicks(img, spec, [(5.0, 5.0)])
    with pytest.raises(ValueError, match="at least one click"):
        wing_from_clicks(img, spec, [])


def test_the_plane_from_clicks_rides_on_the_thorax_of_the_rig(small_model):
    import bpy
    from mathutils import Matrix

    import blender_addon
    from blender_addon.postprocess import rig, scene

    bpy.ops.wm.read_factory_settings(use_empty=True)
    blender_addon.register()
    try:
        s = bpy.context.scene.scant
        s.project_dir = str(small_model)
        obj = scene.import_model(small_model)
        arm, _ = rig.rig_specimen(obj, project=small_model, use_ground_truth=True)
        bpy.context.view_layer.objects.active = obj
        _, view, truth, _, _ = wing_views(small_model, 1)[0]
        spec = cv2.imread(str(ProjectPaths(small_model).mask(view)), cv2.IMREAD_GRAYSCALE) > 0
        pts = " ".join(f"{x},{y}" for x, y in clicks_on(truth & spec, 3, 0))
        assert bpy.ops.scant.wing_from_clicks(view=view, wing_points=pts, orient="view") == {"FINISHED"}
        plane = next(o for o in bpy.data.objects if o.get("scant_view") == view and o.type == "MESH" and o != obj)
        assert plane.parent == arm and plane.parent_type == "BONE" and plane.parent_bone == "thorax"
        before = [np.array(plane.matrix_world @ v.co) for v in plane.data.vertices]
        # Posing the thorax carries the plane: a 10 mm lift of the root bone lifts every vertex by it.
        pb = arm.pose.bones["thorax"]
        pb.matrix = Matrix.Translation((0.0, 0.0, 10.0)) @ pb.matrix
        bpy.context.view_layer.update()
        after = [np.array(plane.matrix_world @ v.co) for v in plane.data.vertices]
        assert np.allclose(np.array(after) - np.array(before), [0.0, 0.0, 10.0], atol=1e-3)
        assert "thorax" in s.status
    finally:
        blender_addon.unregister()


def test_the_membrane_region_is_the_largest_or_the_one_nearest_a_click():
    from scant_core.postprocess.wing import membrane_region

    m = np.zeros((60, 100), np.uint8)
    m[10:40, 5:35] = 255  # the larger wing
    m[10:30, 60:90] = 255  # the smaller one
    m[20:22, 5:35] = 0  # a vein across the larger: joined again, not two regions
    big = membrane_region(m)
    assert big[15, 10] and big[21, 10] and not big[15, 70]
    assert membrane_region(m, near=(80, 50))[15, 70] and not membrane_region(m, near=(80, 50))[15, 10]
    with pytest.raises(ValueError, match="membrane mask is empty"):
        membrane_region(np.zeros((10, 10), np.uint8))


def test_the_plane_from_the_membrane_mask_rides_on_the_thorax_with_its_alpha(small_model, tmp_path):
    """`scant.wing_from_membrane` on a copy of the scan with a membrane mask in masks/ (here the true wing's
    pixels of the wingiest view: masking's own membrane label is scored in test_masking_independent.py):
    a plane parented to the thorax bone, its material's alpha from a texture whose opaque texels are the
    region's, read back from the PNG it wrote."""
    import shutil

    import bpy

    import blender_addon
    from blender_addon.postprocess import rig, scene

    project = tmp_path / "p"
    shutil.copytree(small_model, project, ignore=shutil.ignore_patterns("raw"))
    paths = ProjectPaths(project)
    _, view, truth, _, _ = wing_views(project, 1)[0]
    spec = cv2.imread(str(paths.mask(view)), cv2.IMREAD_GRAYSCALE) > 0
    wing_px = truth & spec
    cv2.imwrite(str(paths.masks_dir / f"{view}.membrane.png"), wing_px.astype(np.uint8) * 255)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    blender_addon.register()
    try:
        s = bpy.context.scene.scant
        assert not bpy.ops.scant.wing_from_membrane.poll()  # no project yet
        s.project_dir = str(project)
        assert bpy.ops.scant.wing_from_membrane.poll()
        obj = scene.import_model(project)
        arm, _ = rig.rig_specimen(obj, project=project, use_ground_truth=True)
        bpy.context.view_layer.objects.active = obj
        assert bpy.ops.scant.wing_from_membrane(view=view, orient="view") == {"FINISHED"}
        plane = next(o for o in bpy.data.objects if o.get("scant_view") == view and o.type == "MESH" and o != obj)
        assert plane.parent == arm and plane.parent_type == "BONE" and plane.parent_bone == "thorax"
        links = plane.active_material.node_tree.links
        tex = next(n for n in plane.active_material.node_tree.nodes if n.type == "TEX_IMAGE")
        assert any(lk.from_node == tex and lk.from_socket.name == "Alpha" and lk.to_socket.name == "Alpha"
                   for lk in links)
        rgba = cv2.imread(bpy.path.abspath(tex.image.filepath), cv2.IMREAD_UNCHANGED)
        assert rgba.shape[2] == 4
        # The texture's opaque texels are the membrane region (the largest of the true wing's pixels).
        from scant_core.postprocess.wing import membrane_region

        region = membrane_region(wing_px.astype(np.uint8) * 255)
        rows, cols = np.nonzero(region)
        y0, x0 = max(rows.min() - 2, 0), max(cols.min() - 2, 0)
        opaque = rgba[:, :, 3] > 0
        crop = region[y0:y0 + opaque.shape[0], x0:x0 + opaque.shape[1]]
        assert opaque.sum() > 100 and (opaque & crop).sum() / (opaque | crop).sum() > 0.95
        assert "thorax" in s.status
        # A view without a membrane mask is named.
        other = next(v.stem for v in paths.masks() if ".membrane" not in v.name and v.stem != view)
        assert bpy.ops.scant.wing_from_membrane.poll()
        with pytest.raises(TypeError):  # not in the list: Blender refuses the enum value itself
            bpy.ops.scant.wing_from_membrane(view=other)
    finally:
        blender_addon.unregister()
