"""Wing planes: a wing the reconstruction cannot hold (membranes a few µm thick) as a textured plane.

From one view's cut-out, the wing's pixels are cropped into an RGBA image;
a plane is placed either perpendicular to that view's optical axis at the
wing's depth (the nearest reconstructed surface behind those pixels, else the
focus distance) or fitted to that surface, with its vertices on the rays
through the crop's pixel grid, so seen from the source camera the plane
covers exactly the wing's pixels. Its material takes colour and alpha from
the image and renders the membrane's transparency. The geometry (rays,
plane, the vertices behind it) is ``scant_core.postprocess.wing`` on arrays;
this module reads the mesh and the cut-out and makes the Blender objects.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import bmesh
import bpy
import numpy as np

from scant_core.postprocess import wing as geom
from scant_core.project import ProjectPaths

from .mesh import PostprocessError
from .scene import world_arrays


@dataclass
class WingPlane:
    obj: object
    image_path: Path
    crop: tuple[int, int, int, int]  # x0, y0, x1, y1 (pixels, x1/y1 exclusive)
    depth_mm: float
    normal: np.ndarray  # the plane's unit normal (world), towards the source camera
    orient: str  # "view" (faces the source camera) or "fit" (fitted to the wing's surface)
    removed_vertices: int = 0


def _camera(project: Path, view: str):
    from scant_core.poses import load_cameras_json

    cams = load_cameras_json(ProjectPaths(project).cameras_json)
    if view not in cams:
        raise PostprocessError(f"no camera for view {view!r} in {project / 'cameras' / 'cameras.json'}")
    return cams[view]


def _visible_points(cam, region: np.ndarray, crop, mesh_obj, max_rays: int = 6000) -> np.ndarray:
    """The mesh surface seen through the wing's pixels: first hits of rays through them (Embree)."""
    if mesh_obj is None:
        return np.zeros((0, 3))
    return geom.visible_points(cam, region, crop, *world_arrays(mesh_obj), max_rays=max_rays)


def create_wing_plane(project: Path, view: str, wing_mask: np.ndarray | None = None,
                      crop: tuple[int, int, int, int] | None = None, mesh_obj=None,
                      remove_vertices: bool = False, name: str = "wing", pad: int = 2,
                      orient: str = "view", grid: int = 12) -> WingPlane:
    """Make a textured, transparent wing plane from ``view``'s cut-out.

    Give either ``wing_mask`` (bool image, the wing's pixels) or ``crop``
    (x0, y0, x1, y1: the cut-out's alpha inside it is the wing).
    ``orient="view"`` places the plane facing the source camera at the wing's
    depth; ``orient="fit"`` fits it to the mesh's surface seen in the wing's
    pixels (the fragmented membrane), so it is right from other views too: a
    ``grid`` x ``grid`` mesh whose vertices are where the rays through the
    crop's pixel grid meet that plane, textured by the same pixel grid (seen
    from the source camera it still covers exactly the wing's pixels). With
    ``remove_vertices``, mesh vertices behind the wing's pixels within a thin
    band around the plane are deleted.
    """
    if orient not in ("view", "fit"):
        raise PostprocessError(f"unknown wing-plane orientation {orient!r} (allowed: view, fit)")
    import cv2

    project = Path(bpy.path.abspath(str(project)))
    cam = _camera(project, view)
    path = ProjectPaths(project).cutout_png(view)
    rgba = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if rgba is None or rgba.ndim != 3 or rgba.shape[2] != 4:
        raise PostprocessError(f"{path}: missing or not an RGBA cut-out; run `scant process {project}` first")
    H, W = rgba.shape[:2]
    if wing_mask is not None:
        wing_mask = np.asarray(wing_mask, bool)
        if wing_mask.shape != (H, W):
            raise PostprocessError(f"wing mask is {wing_mask.shape[::-1]} but {path} is {W}x{H}")
        rows, cols = np.nonzero(wing_mask)
        if not len(rows):
            raise PostprocessError(f"the wing mask for view {view} is empty")
        crop = (max(0, cols.min() - pad), max(0, rows.min() - pad), min(W, cols.max() + 1 + pad), min(H, rows.max() + 1 + pad))
    elif crop is None:
        raise PostprocessError("give the wing's pixels: a mask or a crop rectangle (x0, y0, x1, y1)")
    x0, y0, x1, y1 = (int(c) for c in crop)
    if not (x0 < x1 and y0 < y1):
        raise PostprocessError(f"the wing crop {tuple(crop)} is empty: set x0 < x1 and y0 < y1 around the wing")
    if not (0 <= x0 and x1 <= W and 0 <= y0 and y1 <= H):
        raise PostprocessError(f"crop {crop} lies outside the {W}x{H} image of view {view}")
    tile = rgba[y0:y1, x0:x1].copy()
    region = tile[:, :, 3] > 0 if wing_mask is None else wing_mask[y0:y1, x0:x1] & (tile[:, :, 3] > 0)
    tile[:, :, 3] = np.where(region, tile[:, :, 3], 0)
    image_path = ProjectPaths(project).wing_texture(view, name)
    image_path.parent.mkdir(exist_ok=True)
    tmp = image_path.with_name(f".{image_path.stem}.partial.png")
    if not cv2.imwrite(str(tmp), tile):
        raise PostprocessError(f"{tmp}: could not write the wing image (disk full or read-only?)")
    tmp.replace(image_path)

    seen = _visible_points(cam, region, (x0, y0, x1, y1), mesh_obj)
    if orient == "fit" and len(seen) < 10:
        raise PostprocessError("fitting the wing plane needs the reconstructed wing: select the specimen mesh")
    depth, point, normal = geom.place_plane(cam, seen, orient)
    rays = geom.grid_rays(cam, (x0, y0, x1, y1), grid)
    if orient == "fit" and geom.seen_edge_on(rays, normal):
        raise PostprocessError(f"the wing is seen almost edge-on in view {view}; fit it from a view that sees "
                               "it face-on, or use orient='view'")
    verts = geom.intersect_plane(cam.center, rays, point, normal)
    faces = geom.grid_quads(grid)
    uvs = geom.grid_uvs((x0, y0, x1, y1), grid)

    me = bpy.data.meshes.new(f"{name} {view}")
    me.from_pydata(verts.tolist(), [], faces)
    uv = me.uv_layers.new(name="UVMap")
    for loop in me.loops:
        uv.data[loop.index].uv = uvs[loop.vertex_index]
    obj = bpy.data.objects.new(f"{name} {view}", me)
    bpy.context.scene.collection.objects.link(obj)
    obj.data.materials.append(_wing_material(f"{name} {view}", image_path))
    obj["scant_view"] = view

    removed = 0
    if remove_vertices and mesh_obj is not None:
        removed = _remove_behind(mesh_obj, cam, region, (x0, y0, x1, y1), point, normal)
    return WingPlane(obj, image_path, (x0, y0, x1, y1), depth, normal, orient, removed)


def _wing_material(name: str, image_path: Path):
    mat = bpy.data.materials.new(name)
    if bpy.app.version < (5, 0, 0):  # always on (and deprecated) from 5.0
        mat.use_nodes = True
    nt = mat.node_tree
    bsdf = nt.nodes["Principled BSDF"]
    tex = nt.nodes.new("ShaderNodeTexImage")
    tex.image = bpy.data.images.load(str(image_path), check_existing=False)
    tex.image.alpha_mode = "STRAIGHT"
    tex.interpolation = "Closest"  # one texel per source pixel: the edge stays where the mask put it
    nt.links.new(tex.outputs["Color"], bsdf.inputs["Base Color"])
    nt.links.new(tex.outputs["Alpha"], bsdf.inputs["Alpha"])
    bsdf.inputs["Roughness"].default_value = 0.6
    # EEVEE needs a transparent render method; Cycles uses the Alpha input as it is.
    mat.surface_render_method = "BLENDED"
    mat.use_backface_culling = False
    return mat


def _remove_behind(mesh_obj, cam, region: np.ndarray, crop, point: np.ndarray, normal: np.ndarray,
                   band_fraction: float = 0.04) -> int:
    """Delete vertices that project into the wing's pixels within a thin band around its plane."""
    world, _ = world_arrays(mesh_obj)
    doomed = geom.vertices_behind(world, cam, region, crop, point, normal, band_fraction)
    if not len(doomed):
        return 0
    bm = bmesh.new()
    bm.from_mesh(mesh_obj.data)
    bm.verts.ensure_lookup_table()
    bmesh.ops.delete(bm, geom=[bm.verts[i] for i in doomed], context="VERTS")
    bm.to_mesh(mesh_obj.data)
    bm.free()
    mesh_obj.data.update()
    return len(doomed)


BODY_BONES = ("thorax", "head", "abdomen")


def parent_to_nearest_bone(plane_obj, armature_obj, bones=BODY_BONES) -> str | None:
    """Parent a wing plane to the bone that carries it, keeping it where it is, so posing the rig carries the
    wing: the thorax where the rig has one (a wing articulates on it, however far back over the abdomen it
    lies), else the body bone nearest the plane's centre. Returns the bone's name (None: no bones)."""
    from scant_core.postprocess.rig import _segment_distance

    names = [b for b in bones if b in armature_obj.pose.bones] or [b.name for b in armature_obj.pose.bones]
    if not names:
        return None
    if "thorax" in names:
        names = ["thorax"]
    M = armature_obj.matrix_world
    centre = np.mean([np.array(plane_obj.matrix_world @ v.co) for v in plane_obj.data.vertices], axis=0)
    d = [float(_segment_distance(centre[None], np.array(M @ armature_obj.pose.bones[n].head),
                                 np.array(M @ armature_obj.pose.bones[n].tail))[0]) for n in names]
    bone = names[int(np.argmin(d))]
    world = plane_obj.matrix_world.copy()
    plane_obj.parent = armature_obj
    plane_obj.parent_type = "BONE"
    plane_obj.parent_bone = bone
    bpy.context.view_layer.update()
    plane_obj.matrix_world = world
    bpy.context.view_layer.update()
    return bone


def wing_from_clicks(project: Path, view: str, wing_points, body_points=(), lasso=None) -> np.ndarray:
    """The wing's pixels in ``view`` from clicks on it (and optionally on what is not wing), refined by
    the cut-out (``scant_core.postprocess.wing.wing_from_clicks``)."""
    import cv2

    from scant_core.project import read_image

    paths = ProjectPaths(Path(bpy.path.abspath(str(project))))
    rgba = cv2.imread(str(paths.cutout_png(view)), cv2.IMREAD_UNCHANGED)
    if rgba is None or rgba.ndim != 3 or rgba.shape[2] != 4:
        raise PostprocessError(f"{paths.cutout_png(view)}: missing or not an RGBA cut-out; run `scant process "
                               f"{paths.root}` first")
    image = read_image(paths.edof_image(view)) if paths.edof_image(view).exists() else rgba[:, :, 2::-1]
    try:
        return geom.wing_from_clicks(image, rgba[:, :, 3] > 0, wing_points, body_points, lasso)
    except ValueError as exc:
        raise PostprocessError(f"view {view}: {exc}") from None


def membrane_mask_path(project: Path, view: str) -> Path:
    """Masking's membrane label for a view (written only where it found a transparent membrane)."""
    return ProjectPaths(Path(bpy.path.abspath(str(project)))).masks_dir / f"{view}.membrane.png"


def wing_from_membrane(project: Path, view: str, near=None) -> np.ndarray:
    """The wing's pixels in ``view`` proposed by masking's membrane label: its largest region, or the one
    nearest ``near`` (x, y) (``scant_core.postprocess.wing.membrane_region``)."""
    import cv2

    path = membrane_mask_path(project, view)
    membrane = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if membrane is None:
        raise PostprocessError(f"{path}: no membrane mask for view {view} (masking writes one only where it "
                               "finds a transparent wing); mark the wing by clicks instead")
    try:
        return geom.membrane_region(membrane, near)
    except ValueError as exc:
        raise PostprocessError(f"{path}: {exc}") from None
