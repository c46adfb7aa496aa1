"""glTF's unit is the metre: the core's model/specimen.glb and every exported GLB are in metres, the
STL / PLY / OBJ in millimetres; reloaded with trimesh and with Blender's own importers."""

import json

import bpy
import numpy as np
import trimesh


def _blender_extents(before) -> np.ndarray:
    pts = []
    for o in bpy.data.objects:
        if o not in before and o.type == "MESH":
            M = np.array(o.matrix_world)
            v = np.array([M[:3, :3] @ np.array(x.co) + M[:3, 3] for x in o.data.vertices])
            pts.append(v)
    v = np.vstack(pts)
    return np.ptp(v, axis=0)


def test_the_core_glb_is_in_metres_for_trimesh_and_blender(small_model):
    ply = trimesh.load(small_model / "model" / "specimen.ply", process=False, force="mesh")  # mm
    glb = trimesh.load(small_model / "model" / "specimen.glb", force="mesh")
    # A ~20 mm insect with its legs: a few centimetres, in metres (not 27 "metres").
    assert 0.015 < glb.extents.max() < 0.05
    np.testing.assert_allclose(np.sort(glb.extents) * 1000, np.sort(ply.extents), rtol=1e-5)
    bpy.ops.wm.read_factory_settings(use_empty=True)  # metres, as glTF
    before = set(bpy.data.objects)
    bpy.ops.import_scene.gltf(filepath=str(small_model / "model" / "specimen.glb"))
    # Blender's importer turns glTF's Y-up back into the scan's Z-up: x, y, z extents as the PLY's.
    np.testing.assert_allclose(_blender_extents(before), ply.extents / 1000, rtol=1e-4)


def test_scant_export_writes_glb_in_metres_and_stl_ply_obj_in_mm(small_model, tmp_path):
    from scant_core.cli import main as scant

    ply = trimesh.load(small_model / "model" / "specimen.ply", process=False, force="mesh")
    assert scant(["export", str(small_model), "--format", "glb,stl,ply,obj", "--out", str(tmp_path)]) == 0
    glb = trimesh.load(tmp_path / "specimen.glb", force="mesh")
    assert isinstance(glb.visual, trimesh.visual.TextureVisuals)  # textured, as the model
    np.testing.assert_allclose(np.sort(glb.extents) * 1000, np.sort(ply.extents), rtol=1e-5)
    for ext in ("stl", "ply", "obj"):
        m = trimesh.load(tmp_path / f"specimen.{ext}", force="mesh")
        np.testing.assert_allclose(m.extents, ply.extents, rtol=1e-5, err_msg=ext)
    assert trimesh.load(tmp_path / "specimen.stl").is_watertight
    side = json.loads((tmp_path / "specimen.json").read_text())
    units = {f["file"]: f["scant:units"] for f in side["scant:files"]}
    assert units == {"specimen.glb": "m", "specimen.stl": "mm", "specimen.ply": "mm", "specimen.obj": "mm"}
    assert side["dwc:catalogNumber"] and "scant reconstruct" in side["ac:resourceCreationTechnique"]
    # Blender's STL importer in a mm scene (1 unit = 1 mm) reads millimetres as they are.
    from blender_addon.postprocess.scene import use_millimetres

    bpy.ops.wm.read_factory_settings(use_empty=True)
    use_millimetres(bpy.context.scene)
    before = set(bpy.data.objects)
    bpy.ops.wm.stl_import(filepath=str(tmp_path / "specimen.stl"))
    np.testing.assert_allclose(_blender_extents(before), ply.extents, rtol=1e-4)
    assert scant(["export", str(small_model), "--format", "fbx"]) == 2  # a clear refusal, not a crash


def test_the_addon_exports_the_cleaned_specimen_in_metres_and_millimetres(small_model, tmp_path):
    import blender_addon
    from blender_addon.postprocess import scene as sc

    bpy.ops.wm.read_factory_settings(use_empty=True)
    blender_addon.register()
    try:
        assert hasattr(bpy.types, "SCANT_OT_export_specimen")
        obj = sc.import_model(small_model)
        bpy.context.view_layer.objects.active = obj
        assert bpy.ops.scant.remove_pin() == {"FINISHED"}
        assert bpy.ops.scant.export_specimen(directory=str(tmp_path), formats={"glb", "stl"}) == {"FINISHED"}
        stl = trimesh.load(tmp_path / "specimen.stl")
        glb = trimesh.load(tmp_path / "specimen.glb", force="mesh")
        assert stl.is_watertight and 15 < stl.extents.max() < 50  # mm, the pin gone
        np.testing.assert_allclose(np.sort(glb.extents) * 1000, np.sort(stl.extents), rtol=1e-5)
        side = json.loads((tmp_path / "specimen.json").read_text())
        assert "Blender: remove_pin" in side["ac:resourceCreationTechnique"]
    finally:
        blender_addon.unregister()
    assert not hasattr(bpy.types, "SCANT_OT_export_specimen")
