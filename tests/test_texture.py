"""Texture baking against the synthetic scanner's ground truth.

The quick demo (8 views at 640 x 480, the session's `make demo --quick`) is rendered once; its
ground-truth mesh, cameras, all-in-focus images and masks are baked into a
1024 atlas: ground-truth inputs on purpose, so that these tests score the baking alone. (The
texture of the model a project's own stages make, from its own EDOFs and masks, is what
`scant evaluate` scores: tests/test_reconstruct.py.) Reference numbers measured on that project
(seed 0):

* colour error of the texture against the views, on surface points a view
  sees head-on (cos > 0.5, >= 3 px inside the mask): mean 3.0 / 255, median
  1.6. The renderer's shading depends on the viewing angle (0.35 + 0.65 cos
  + specular), so even a perfect bake cannot reach 0;
* the same texture with its texels shuffled: 29; baked with every camera
  turned 30 degrees about the pin: 21.6;
* coverage 0.83: the lower pin leaves every image, about 5 % of the surface is
  buried where legs, wings and pin enter the body, and tarsi thinner than two
  pixels never lie a pixel inside a mask.
"""

from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest
import trimesh

from scant_core.geometry import PinholeCamera, rot_z
from scant_core.meshio import read_labelled_ply
from scant_core.project import ProjectPaths, read_image
from scant_core.reconstruct.texture import (
    Z_UP_TO_GLTF, TexturedMesh, TextureOptions, TextureView, bake_texture, rasterize_atlas, sample_texture, unwrap,
    write_model,
)

SIZE = 1024


@pytest.fixture(scope="module")
def scene(quick_demo):
    # Read from ground_truth/ explicitly (this test's inputs are the truth, see above); its ground truth
    # is what `simulate_scan` writes for the quick demo's plan.
    out = quick_demo[0]
    paths = ProjectPaths(out)
    v, f, labels, names = read_labelled_ply(paths.gt_mesh)
    views = []
    for entry in json.loads(paths.gt_cameras.read_text())["views"]:
        c = entry["camera"]
        cam = PinholeCamera(K=np.array(c["K"]), R=np.array(c["R"]), t=np.array(c["t"]),
                            width=c["width"], height=c["height"])
        views.append(TextureView(cam, read_image(paths.gt_edof(entry["view"])),
                                 read_image(paths.gt_silhouette(entry["view"])) > 127, entry["view"]))
    return {"root": out, "vertices": v, "faces": f, "labels": labels, "names": names, "views": views}


@pytest.fixture(scope="module")
def baked(scene) -> TexturedMesh:
    return bake_texture(scene["vertices"], scene["faces"], scene["views"], TextureOptions(size=SIZE))


def _surface_samples(v, f, n, seed=1):
    mesh = trimesh.Trimesh(v, f, process=False)
    rng = np.random.default_rng(seed)
    fi = rng.choice(len(f), n, p=mesh.area_faces / mesh.area)
    bary = rng.dirichlet([1.0, 1.0, 1.0], n)
    points = np.einsum("nk,nkj->nj", bary, v[f[fi]])
    return mesh, fi, bary, points, mesh.face_normals[fi]


def _colour_error(tm: TexturedMesh, scene, n=12000) -> tuple[float, float, int]:
    """Texture colour (through the UVs) against each view's pixel, where the view clearly sees the point."""
    mesh, fi, bary, P, N = _surface_samples(scene["vertices"], scene["faces"], n)
    # bake_texture keeps the input's face order, so face i of tm is face i of the input.
    col = sample_texture(tm.texture, np.einsum("nk,nkj->nj", bary, tm.uv[tm.faces[fi]]))
    errs = []
    for view in scene["views"]:
        cam = view.camera
        d = cam.center - P
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        uv, z = cam.project(P)
        ok = (np.einsum("ij,ij->i", N, d) > 0.5) & (z > 0)
        ok &= (uv[:, 0] > 2) & (uv[:, 1] > 2) & (uv[:, 0] < cam.width - 2) & (uv[:, 1] < cam.height - 2)
        inner = cv2.distanceTransform(view.mask.astype(np.uint8), cv2.DIST_L2, 3)
        ii = np.flatnonzero(ok)
        ii = ii[inner[uv[ii, 1].astype(int), uv[ii, 0].astype(int)] >= 3]
        ii = ii[~mesh.ray.intersects_any(P[ii] + 1e-3 * N[ii], d[ii])]
        ref = cv2.remap(view.image.astype(np.float32), (uv[ii, 0] - 0.5).astype(np.float32)[:, None],
                        (uv[ii, 1] - 0.5).astype(np.float32)[:, None], cv2.INTER_LINEAR)[:, 0]
        errs.append(np.abs(col[ii] - ref).mean(axis=1))
    e = np.concatenate(errs)
    return float(e.mean()), float(np.median(e)), len(e)


def test_texture_matches_the_views(scene, baked):
    mean, median, n = _colour_error(baked, scene)
    assert n > 5000  # enough visible samples for the numbers to mean something
    assert mean < 6.0 and median < 3.5, (mean, median)
    # A texture that is right in its colours but wrong in where they are: much worse.
    rng = np.random.default_rng(0)
    flat = baked.texture.reshape(-1, 3)
    shuffled = dataclasses.replace(baked, texture=flat[rng.permutation(len(flat))].reshape(baked.texture.shape))
    assert _colour_error(shuffled, scene)[0] > 4 * mean
    # Baked with every camera turned 30 degrees about the pin: colours land on the wrong surface.
    wrong = [dataclasses.replace(vw, camera=dataclasses.replace(vw.camera, R=vw.camera.R @ rot_z(30.0)))
             for vw in scene["views"]]
    bad = bake_texture(scene["vertices"], scene["faces"], wrong, TextureOptions(size=SIZE))
    assert _colour_error(bad, scene)[0] > 3 * mean


def test_no_black_texels_and_honest_coverage(scene, baked):
    used, seen, tex = baked.used, baked.seen, baked.texture
    assert tex.shape == (SIZE, SIZE, 3) and tex.dtype == np.uint8
    # The renders have no black specimen pixels (dome light is never below 0.35 of albedo) ...
    for view in scene["views"]:
        assert view.image[view.mask].max(axis=1).min() > 0
    # ... so a black texel anywhere in the used area or its gutter would be a texel nobody filled.
    gutter = cv2.dilate(used.astype(np.uint8), np.ones((3, 3), np.uint8), iterations=4).astype(bool)
    assert used.sum() > 0.3 * SIZE * SIZE  # measured 0.36 (xatlas padding and packing slack)
    assert (tex[gutter].max(axis=1) > 0).all()
    assert (tex.max(axis=2) > 0).all()  # push-pull filled the rest of the atlas as well
    # Unseen texels (diffused) are not an accident of colour: they look like their surroundings.
    assert tex[used & ~seen].mean() == pytest.approx(tex[seen].mean(), abs=40)

    # Coverage is what was seen, nothing else.
    assert baked.coverage == pytest.approx(seen.sum() / used.sum())
    assert 0.78 < baked.coverage < 0.92
    # Texels whose surface point projects outside every image cannot have been seen.
    new_faces = baked.faces
    uv_px = np.stack([baked.uv[:, 0] * SIZE, (1 - baked.uv[:, 1]) * SIZE], axis=1)
    lin, face, bary = rasterize_atlas(uv_px, new_faces, SIZE)
    P = np.einsum("nk,nkj->nj", bary.astype(np.float64), baked.vertices[new_faces[face]])
    outside = np.ones(len(lin), bool)
    for view in scene["views"]:
        uv, z = view.camera.project(P)
        outside &= ~((z > 0) & (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] < view.camera.width)
                     & (uv[:, 1] < view.camera.height))
    assert outside.sum() > 1000  # the bottom of the pin
    assert not seen.ravel()[lin[outside]].any()
    # The big, open parts of the body are seen almost everywhere.
    names = scene["names"]
    body = np.isin(scene["labels"][face], [names.index("head"), names.index("abdomen")])
    assert seen.ravel()[lin[body]].mean() > 0.9


def test_write_model_round_trips(scene, baked, tmp_path):
    out = write_model(baked, tmp_path / "model")
    assert set(out) == {"glb", "obj", "mtl", "png", "ply"}
    for path in out.values():
        assert path.is_file() and path.stat().st_size > 0 and path.stem == "specimen"
    assert not [p for p in (tmp_path / "model").iterdir() if p.name.startswith(".")]  # no temp files left

    v = scene["vertices"]
    glb = trimesh.load(out["glb"])
    geoms = list(glb.geometry.values()) if isinstance(glb, trimesh.Scene) else [glb]
    assert len(geoms) == 1
    g = geoms[0]
    assert len(g.faces) == len(scene["faces"])
    # Metres, glTF's unit (the scene is in mm), and glTF's Y-up: (x, y, z) of the scan frame is (x, z, -y) there.
    yup = v @ Z_UP_TO_GLTF[:3, :3].T * 0.001
    np.testing.assert_allclose(g.bounds, [yup.min(axis=0), yup.max(axis=0)], atol=1e-7)
    image = np.asarray(g.visual.material.baseColorTexture.convert("RGB"))
    assert image.shape == (SIZE, SIZE, 3)
    np.testing.assert_array_equal(image, baked.texture)
    # The reloaded UVs look up the same colours (v-flip conventions agree end to end).
    ours = sample_texture(baked.texture, baked.uv[baked.faces].mean(axis=1))
    theirs = sample_texture(image, g.visual.uv[g.faces].mean(axis=1))
    assert np.abs(ours - theirs).mean() < 0.5
    # ... and trimesh's own lookup (OpenGL: v up) reads our texture where we do.
    tri = trimesh.visual.color.uv_to_color(g.visual.uv[g.faces].mean(axis=1), g.visual.material.baseColorTexture)
    assert np.abs(tri[:, :3].astype(float) - ours).mean() < 4.0

    obj = trimesh.load(out["obj"], process=False)
    assert len(obj.faces) == len(scene["faces"])
    assert obj.visual.kind == "texture" and obj.visual.material.image.size == (SIZE, SIZE)
    assert f"map_Kd {out['png'].name}" in out["mtl"].read_text()
    np.testing.assert_array_equal(read_image(out["png"]), baked.texture)

    ply = trimesh.load(out["ply"], process=False)
    assert len(ply.faces) == len(scene["faces"]) and len(ply.vertices) == len(np.unique(baked.source_vertex))
    assert ply.is_watertight  # the seam split is merged back for the PLY
    assert ply.visual.kind == "vertex" and ply.visual.vertex_colors[:, :3].std() > 5
    np.testing.assert_allclose(ply.bounds, [v.min(axis=0), v.max(axis=0)], atol=1e-4)

    again = write_model(baked, tmp_path / "model")  # overwriting is fine
    assert again == out


def _look_at(eye, target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0), size=(320, 240), f=600.0) -> PinholeCamera:
    eye, target, up = (np.asarray(a, float) for a in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    K = np.array([[f, 0, size[0] / 2], [0, f, size[1] / 2], [0, 0, 1.0]])
    return PinholeCamera(K=K, R=R, t=-R @ eye, width=size[0], height=size[1])


def _red_and_blue_views() -> list[TextureView]:
    """Two flat-coloured views of the origin: red from +x, blue from +y."""
    red = np.zeros((240, 320, 3), np.uint8)
    red[..., 0] = 200
    blue = np.zeros((240, 320, 3), np.uint8)
    blue[..., 2] = 200
    return [TextureView(_look_at((60, 0, 0)), red, None, "red"), TextureView(_look_at((0, 60, 0)), blue, None, "blue")]


def test_views_blend_smoothly_across_their_overlap():
    """Two flat-coloured views of a sphere: one colour where one sees it, a gradual mix where both do."""
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=5.0)
    views = _red_and_blue_views()
    tm = bake_texture(sphere.vertices, sphere.faces, views, TextureOptions(size=256, views_per_texel=2))
    assert tm.coverage > 0.6  # each view sees a little under half the sphere; together ~0.7
    uv_px = np.stack([tm.uv[:, 0] * 256, (1 - tm.uv[:, 1]) * 256], axis=1)
    lin, face, bary = rasterize_atlas(uv_px, tm.faces, 256)
    P = np.einsum("nk,nkj->nj", bary.astype(np.float64), tm.vertices[tm.faces[face]])
    col = tm.texture.reshape(-1, 3)[lin].astype(float)
    seen = tm.seen.ravel()[lin]
    az = np.degrees(np.arctan2(P[:, 1], P[:, 0]))  # 0 deg faces red, 90 deg faces blue
    equator = (np.abs(P[:, 2]) < 1.0) & seen
    only_red = equator & (az > -60) & (az < -10)
    only_blue = equator & (az > 100) & (az < 150)
    assert col[only_red, 0].min() > 190 and col[only_red, 2].max() < 10
    assert col[only_blue, 2].min() > 190 and col[only_blue, 0].max() < 10
    # Across the overlap the mix follows the angle: monotonic and without a jump.
    band = equator & (az > 10) & (az < 80)
    frac = col[band, 2] / (col[band, 0] + col[band, 2])
    order = np.argsort(az[band])
    bins = np.array_split(frac[order], 14)
    means = np.array([b.mean() for b in bins])
    assert means[0] < 0.2 and means[-1] > 0.8
    assert np.all(np.diff(means) > -0.02) and np.max(np.diff(means)) < 0.25
    assert abs(frac[np.abs(az[band] - 45) < 3].mean() - 0.5) < 0.1  # symmetric views: an even mix at 45 deg


def test_a_mesh_xatlas_cannot_pack_still_gets_its_texture():
    """A sphere bristling with slivers (3 mm long, 5 um wide: the fins a broken reconstruction has)
    does not fit xatlas's atlas; the grid fallback gives every face its own texels and the right colours."""
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=5.0)
    rng = np.random.default_rng(0)
    n = 300
    a = rng.normal(size=(n, 3))
    a *= 5.0 / np.linalg.norm(a, axis=1, keepdims=True)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    e = np.cross(d, a)
    e /= np.linalg.norm(e, axis=1, keepdims=True)
    k = len(sphere.vertices) + np.arange(n)
    v = np.concatenate([sphere.vertices, a, a + 2.0 * d, a + 0.005 * e])
    f = np.concatenate([sphere.faces, np.stack([k, k + n, k + 2 * n], axis=1)])
    views = _red_and_blue_views()
    tm = bake_texture(v, f, views, TextureOptions(size=256, views_per_texel=2, fit_tries=2))
    assert tm.stats["atlas"] == "grid" and tm.stats["atlas_fallback"].startswith("xatlas")
    np.testing.assert_allclose(tm.vertices[tm.faces], v[f])  # same triangles, same order
    uv_px = np.stack([tm.uv[:, 0] * 256, (1 - tm.uv[:, 1]) * 256], axis=1)
    _, face, _ = rasterize_atlas(uv_px, tm.faces, 256)
    assert np.bincount(face, minlength=len(f)).min() >= 3  # every face owns texels: no cell overlaps another
    centre = sphere.triangles_center
    col = sample_texture(tm.texture, tm.uv[tm.faces[:len(sphere.faces)]].mean(axis=1))
    az = np.degrees(np.arctan2(centre[:, 1], centre[:, 0]))
    equator = np.abs(centre[:, 2]) < 2.0
    only_red = equator & (az > -60) & (az < -10)
    only_blue = equator & (az > 100) & (az < 150)
    assert only_red.sum() > 20 and only_blue.sum() > 20
    assert col[only_red, 0].min() > 190 and col[only_red, 2].max() < 10
    assert col[only_blue, 2].min() > 190 and col[only_blue, 0].max() < 10
    # Too many faces for even one cell of 4 texels each: a clear error naming the way out.
    with pytest.raises(ValueError, match="raise TextureOptions.size or decimate"):
        bake_texture(v, f, views, TextureOptions(size=64, fit_tries=1))


def test_unwrap_splits_vertices_and_keeps_faces():
    box = trimesh.creation.box(extents=(4.0, 2.0, 1.0))
    v, f, uv = unwrap(box.vertices, box.faces, TextureOptions(size=128))
    assert f.shape == box.faces.shape and len(v) >= len(box.vertices)  # split at seams
    assert uv.shape == (len(v), 2) and (uv >= 0).all() and (uv <= 1).all()
    np.testing.assert_allclose(v[f], box.vertices[box.faces])  # same triangles, same order
    # Charts do not overlap: total UV area is the sum of the charts' texels.
    tri = uv[f]
    area = 0.5 * np.abs(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]))
    uv_px = np.stack([uv[:, 0] * 128, (1 - uv[:, 1]) * 128], axis=1)
    lin, _, _ = rasterize_atlas(uv_px, f, 128)
    assert len(lin) == pytest.approx(area.sum() * 128 * 128, rel=0.1)


def test_clear_errors(scene):
    v, f, views = scene["vertices"], scene["faces"], scene["views"]
    with pytest.raises(ValueError, match="no views"):
        bake_texture(v, f, [])
    small = dataclasses.replace(views[0], image=cv2.resize(views[0].image, (320, 240)))
    with pytest.raises(ValueError, match=r"image is 320 x 240 px but its camera is 640 x 480"):
        bake_texture(v, f, [small])
    bad_mask = dataclasses.replace(views[0], mask=views[0].mask[:100])
    with pytest.raises(ValueError, match="mask"):
        bake_texture(v, f, [bad_mask])
    grey = dataclasses.replace(views[0], image=views[0].image[..., 0])
    with pytest.raises(ValueError, match="H x W x 3"):
        bake_texture(v, f, [grey])
    with pytest.raises(ValueError, match="faces index vertices"):
        bake_texture(v, f + len(v), views[:1])
    with pytest.raises(ValueError, match="views_per_texel"):
        bake_texture(v, f, views[:1], TextureOptions(views_per_texel=0))
    with pytest.raises(ValueError, match="visibility"):
        bake_texture(v, f, views[:1], TextureOptions(visibility="zbuffer"))
    with pytest.raises(ValueError, match="plain file stem"):
        write_model(TexturedMesh(v, f, np.zeros((len(v), 2)), np.zeros((16, 16, 3), np.uint8), 0.0), scene["root"],
                    name="../x")
