"""Exports with the texture and the decimated web version, from the core (``scant export``) and the add-on
(File › Export › scant specimen), and File › Import › scant project; every file reloaded with trimesh and
with Blender's own glTF / OBJ importers (real bpy)."""

import json
import struct

import bpy
import numpy as np
import pytest
import trimesh

from scant_core.meshio import base_colour_image

GLTF_TO_Z_UP = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # undoes the GLB's Y-up turn


def _glb_json(path) -> dict:
    """The GLB's JSON chunk, read with the container layout of the glTF 2.0 spec (not through trimesh)."""
    data = path.read_bytes()
    assert data[:4] == b"glTF"
    length = struct.unpack("<I", data[12:16])[0]
    return json.loads(data[20:20 + length])


def _texel_colours(mesh, uv=None) -> np.ndarray:
    """The base-colour texel under each vertex's UV (v up, as glTF and OBJ store them)."""
    img = np.asarray(base_colour_image(mesh).convert("RGB"), float)
    uv = mesh.visual.uv if uv is None else uv
    h, w = img.shape[:2]
    x = np.clip(np.rint(uv[:, 0] * w - 0.5), 0, w - 1).astype(int)
    y = np.clip(np.rint((1 - uv[:, 1]) * h - 0.5), 0, h - 1).astype(int)
    return img[y, x]


def _colour_error(web, model) -> tuple[float, float]:
    """Median colour difference (0-255) between the web version's texture at its vertices and the
    model's texture at the closest point of the model's surface; and the same with the web version's
    UVs shuffled (what broken UVs would give), as the scale to judge it by."""
    pts = (web.vertices * 1000) @ GLTF_TO_Z_UP.T  # metres, Y-up -> the model's mm, Z-up
    closest, _, tri = trimesh.proximity.closest_point(model, pts)
    bary = trimesh.triangles.points_to_barycentric(model.triangles[tri], closest)
    model_uv = np.einsum("ij,ijk->ik", bary, model.visual.uv[model.faces[tri]])
    ref = _texel_colours(model, model_uv)
    err = np.abs(_texel_colours(web) - ref).mean(axis=1)
    shuffled = web.visual.uv[np.random.default_rng(0).permutation(len(web.vertices))]
    return float(np.median(err)), float(np.median(np.abs(_texel_colours(web, shuffled) - ref).mean(axis=1)))


def _blender_import(path, mm: bool = False):
    """Blender's own importer (glTF or OBJ) into a fresh scene: the new mesh objects' world extents in
    scene units, the base-colour images' sizes and whether every mesh has a UV layer."""
    from blender_addon.postprocess.scene import use_millimetres

    bpy.ops.wm.read_factory_settings(use_empty=True)
    if mm:
        use_millimetres(bpy.context.scene)
    if path.suffix == ".glb":
        bpy.ops.import_scene.gltf(filepath=str(path))
    else:
        bpy.ops.wm.obj_import(filepath=str(path), forward_axis="Y", up_axis="Z")
    meshes = [o for o in bpy.data.objects if o.type == "MESH"]
    pts = np.vstack([np.array([tuple(o.matrix_world @ x.co) for x in o.data.vertices]) for o in meshes])
    images = []
    for o in meshes:
        for mat in o.data.materials:
            bsdf = next(n for n in mat.node_tree.nodes if n.type == "BSDF_PRINCIPLED")
            link = bsdf.inputs["Base Color"].links[0]  # the texture feeds the base colour
            images.append(tuple(link.from_node.image.size))
    return np.ptp(pts, axis=0), images, all(len(o.data.uv_layers) > 0 for o in meshes)


def test_scant_export_textured_glb_obj_and_web_version(small_model, tmp_path, capsys):
    import re

    from scant_core.cli import main as scant

    model = trimesh.load(small_model / "model" / "specimen.obj", process=False, force="mesh")
    tex_size = base_colour_image(model).size
    assert scant(["export", str(small_model), "--format", "glb,obj", "--web", "--web-faces", "5000",
                  "--web-texture", "512", "--out", str(tmp_path)]) == 0
    glb = trimesh.load(tmp_path / "specimen.glb", force="mesh")
    assert base_colour_image(glb).size == tex_size and glb.visual.uv.shape == (len(glb.vertices), 2)
    np.testing.assert_allclose(np.sort(glb.extents) * 1000, np.sort(model.extents), rtol=1e-5)
    obj = trimesh.load(tmp_path / "specimen.obj", process=False, force="mesh")  # finds its .mtl and .png
    assert base_colour_image(obj).size == tex_size

    web_path = tmp_path / "specimen_web.glb"
    printed = re.search(r"specimen_web\.glb \(m, (\d+\.\d\d) MB\)", capsys.readouterr().err)  # its size
    assert printed and float(printed[1]) == pytest.approx(web_path.stat().st_size / 1e6, abs=0.005)
    web = trimesh.load(web_path, force="mesh")
    assert 2500 <= len(web.faces) <= 5000  # within the budget, and not far below it
    assert max(base_colour_image(web).size) == 512
    assert [im["mimeType"] for im in _glb_json(web_path)["images"]] == ["image/jpeg"]
    assert web_path.stat().st_size < 0.3 * (tmp_path / "specimen.glb").stat().st_size
    # Decimation moves the surface by a fraction of an edge: the extents stay within 2 %.
    np.testing.assert_allclose(np.sort(web.extents) * 1000, np.sort(model.extents), rtol=0.02)
    err, broken = _colour_error(web, model)
    assert err < 15 and err < 0.5 * broken, (err, broken)  # the UVs still point at the right texels
    side = json.loads((tmp_path / "specimen.json").read_text())
    entry = next(f for f in side["scant:files"] if f["file"] == "specimen_web.glb")
    assert entry["scant:faces"] == len(web.faces) and entry["scant:texture_px"] == [512, 512]

    # Blender's glTF importer (a metre scene): metres, the texture at its size, UVs.
    extents, images, has_uv = _blender_import(web_path)
    np.testing.assert_allclose(np.sort(extents) * 1000, np.sort(model.extents), rtol=0.02)
    assert images == [(512, 512)] and has_uv
    extents, images, has_uv = _blender_import(tmp_path / "specimen.glb")
    assert 0.015 < extents.max() < 0.05 and images == [tex_size] and has_uv
    assert scant(["export", str(small_model), "--web", "--web-faces", "2"]) == 2  # a clear refusal


@pytest.fixture
def imported(addon, small_model):
    """The small model brought in through File › Import › scant project (its scan.yaml)."""
    assert bpy.ops.scant.import_project(filepath=str(small_model / "scan.yaml"), cameras=False) == {"FINISHED"}
    return bpy.context.active_object


def test_import_project_brings_the_textured_model_in_mm_with_the_project(imported, small_model):
    ply = trimesh.load(small_model / "model" / "specimen.ply", process=False, force="mesh")
    model = trimesh.load(small_model / "model" / "specimen.obj", process=False, force="mesh")
    obj = imported
    s = bpy.context.scene.scant
    assert obj.type == "MESH" and obj["scant_project"] == str(small_model)
    assert s.project_dir == str(small_model) and s.project_name == obj["scant_specimen"] and s.views > 0
    assert bpy.context.scene.unit_settings.scale_length == pytest.approx(0.001)  # 1 unit = 1 mm
    pts = np.array([tuple(obj.matrix_world @ v.co) for v in obj.data.vertices])
    np.testing.assert_allclose(np.ptp(pts, axis=0), ply.extents, rtol=1e-4)
    from blender_addon.operators.export import base_colour_texture

    tex = base_colour_texture(obj)
    assert tex == small_model / "model" / "specimen.png" and len(obj.data.uv_layers) == 1
    img = next(n.image for n in obj.data.materials[0].node_tree.nodes if n.type == "TEX_IMAGE")
    assert tuple(img.size) == base_colour_image(model).size
    img.pack()  # held inside the .blend: the export reads Blender's pixels, which are the file's
    np.testing.assert_array_equal(base_colour_texture(obj), np.asarray(base_colour_image(model).convert("RGB")))
    # A folder works as well; something else is refused in one line.
    assert bpy.ops.scant.import_project(filepath=str(small_model), cameras=True) == {"FINISHED"}
    views = json.loads((small_model / "cameras" / "cameras.json").read_text())["views"]
    assert len([o for o in bpy.data.objects if "scant_view" in o]) == len(views) > 0
    with pytest.raises(RuntimeError, match="not a scan project"):
        bpy.ops.scant.import_project(filepath=str(small_model / "model"))


def test_the_addon_exports_the_texture_and_a_web_version(imported, small_model, tmp_path):
    model = trimesh.load(small_model / "model" / "specimen.obj", process=False, force="mesh")
    tex_size = base_colour_image(model).size
    assert bpy.ops.scant.export_specimen(directory=str(tmp_path), formats={"glb", "obj"}, web=True, web_faces=5000,
                                         web_texture_px=512) == {"FINISHED"}
    assert "specimen_web.glb" in bpy.context.scene.scant.status and "MB" in bpy.context.scene.scant.status
    glb = trimesh.load(tmp_path / "specimen.glb", force="mesh")
    assert base_colour_image(glb).size == tex_size
    np.testing.assert_allclose(np.sort(glb.extents) * 1000, np.sort(model.extents), rtol=1e-4)
    err, broken = _colour_error(glb, model)
    assert err < 2 and broken > 10  # the same texels as the model's
    obj = trimesh.load(tmp_path / "specimen.obj", process=False, force="mesh")
    assert base_colour_image(obj).size == tex_size
    np.testing.assert_allclose(np.sort(obj.extents), np.sort(model.extents), rtol=1e-4)  # mm

    web = trimesh.load(tmp_path / "specimen_web.glb", force="mesh")  # Blender's Decimate
    assert 2500 <= len(web.faces) <= 5000 and max(base_colour_image(web).size) == 512
    assert [im["mimeType"] for im in _glb_json(tmp_path / "specimen_web.glb")["images"]] == ["image/jpeg"]
    np.testing.assert_allclose(np.sort(web.extents) * 1000, np.sort(model.extents), rtol=0.02)
    err, broken = _colour_error(web, model)
    assert err < 15 and err < 0.5 * broken, (err, broken)

    # Blender's own importers: the glTF in metres, the OBJ (mm scene) in mm, each with its texture.
    extents, images, has_uv = _blender_import(tmp_path / "specimen.glb")
    np.testing.assert_allclose(np.sort(extents) * 1000, np.sort(model.extents), rtol=1e-4)
    assert images == [tex_size] and has_uv
    extents, images, has_uv = _blender_import(tmp_path / "specimen.obj", mm=True)
    np.testing.assert_allclose(extents, model.extents, rtol=1e-4)
    assert images == [tex_size] and has_uv


def test_export_operators_poll_and_leave_undo_alone(addon):
    from blender_addon.operators.export import SCANT_OT_export_specimen
    from blender_addon.operators.import_project import SCANT_OT_import_project

    assert not bpy.ops.scant.export_specimen.poll()  # nothing selected
    assert bpy.ops.scant.import_project.poll()
    assert "UNDO" not in SCANT_OT_export_specimen.bl_options  # only writes files
    assert "UNDO" in SCANT_OT_import_project.bl_options  # adds objects
    props = bpy.ops.scant.export_specimen.get_rna_type().properties
    assert props["web_faces"].default == 100_000 and props["web_texture_px"].default == 2048


def test_the_addon_ply_carries_the_texture_as_vertex_colours(imported, small_model, tmp_path):
    model = trimesh.load(small_model / "model" / "specimen.obj", process=False, force="mesh")
    assert bpy.ops.scant.export_specimen(directory=str(tmp_path), formats={"ply"}) == {"FINISHED"}
    assert "vertex colours" in bpy.context.scene.scant.status
    assert not imported.data.color_attributes  # baked on an evaluated copy: the user's mesh is untouched
    ply = trimesh.load(tmp_path / "specimen.ply", process=False)
    assert ply.visual.kind == "vertex"
    np.testing.assert_allclose(np.sort(ply.extents), np.sort(model.extents), rtol=1e-4)  # mm
    rgb = ply.visual.vertex_colors[:, :3].astype(float)
    # Against the model's texture (trimesh's OBJ reader, nearest texel) at the closest point of its surface.
    closest, _, tri = trimesh.proximity.closest_point(model, ply.vertices)
    bary = trimesh.triangles.points_to_barycentric(model.triangles[tri], closest)
    ref = _texel_colours(model, np.einsum("ij,ijk->ik", bary, model.visual.uv[model.faces[tri]]))
    err = np.median(np.abs(rgb - ref).mean(axis=1))
    shuffled = np.median(np.abs(rgb[np.random.default_rng(0).permutation(len(rgb))] - ref).mean(axis=1))
    assert err < 8 and err < 0.3 * shuffled, (err, shuffled)
    np.testing.assert_allclose(np.median(rgb, axis=0), np.median(_texel_colours(model), axis=0), atol=8)
    assert np.ptp(rgb, axis=0).max() > 30  # a texture, not one flat colour
    # The core's model/specimen.ply (its own colours) agrees at the same vertices.
    core = trimesh.load(small_model / "model" / "specimen.ply", process=False)
    _, nearest = trimesh.proximity.ProximityQuery(core).vertex(ply.vertices)
    assert np.median(np.abs(rgb - core.visual.vertex_colors[nearest, :3]).mean(axis=1)) < 4
    side = json.loads((tmp_path / "specimen.json").read_text())
    assert next(e for e in side["scant:files"] if e["file"] == "specimen.ply")["scant:faces"] == len(ply.faces)
    # Blender's own PLY importer finds the colours too.
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.ply_import(filepath=str(tmp_path / "specimen.ply"))
    back = next(o for o in bpy.data.objects if o.type == "MESH")
    assert len(back.data.vertices) == len(ply.vertices) and len(back.data.color_attributes) == 1
