"""File › Export › scant specimen: the active specimen as other tools open it (GLB in metres, STL / PLY /
OBJ in millimetres, the GLB and OBJ with the texture, the PLY with the texture baked to vertex colours,
an optional decimated web GLB, a JSON sidecar), through the core's ``scant_core.meshio.export_specimen``."""

import os
from pathlib import Path

import bpy
import numpy as np

from ..postprocess import measure, mesh
from .base import ScantOperator, poll_mesh


def corner_uvs(obj) -> np.ndarray | None:
    """UVs (active layer) per corner of the evaluated mesh's triangles, F x 3 x 2, in the order of
    ``measure.evaluated_arrays``' triangles; None without a UV layer."""
    ev = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
    me = ev.to_mesh()
    try:
        if me.uv_layers.active is None:
            return None
        me.calc_loop_triangles()
        loops = np.empty(len(me.loop_triangles) * 3, np.int64)
        me.loop_triangles.foreach_get("loops", loops)
        uv = np.empty(len(me.loops) * 2)
        me.uv_layers.active.data.foreach_get("uv", uv)
    finally:
        ev.to_mesh_clear()
    return uv.reshape(-1, 2)[loops].reshape(-1, 3, 2)


def base_colour_texture(obj):
    """The image feeding the material's base colour (the texture Import Scan brings in): the file
    itself where Blender holds it unchanged, else its pixels as an H x W x 3 uint8 array; None
    without one."""
    image = None
    for slot in obj.material_slots:
        tree = slot.material.node_tree if slot.material else None
        if tree is None:
            continue
        for node in tree.nodes:
            if node.type == "BSDF_PRINCIPLED" and node.inputs["Base Color"].is_linked:
                src = node.inputs["Base Color"].links[0].from_node
                if src.type == "TEX_IMAGE" and src.image is not None:
                    image = src.image
                    break
        if image is None:
            image = next((n.image for n in tree.nodes if n.type == "TEX_IMAGE" and n.image is not None), None)
        if image is not None:
            break
    if image is None:
        return None
    path = Path(bpy.path.abspath(image.filepath)) if image.filepath else None
    if path is not None and path.is_file() and not image.is_dirty and image.packed_file is None:
        return path
    w, h = image.size
    if not w or not h:
        return None
    px = np.empty(w * h * image.channels, np.float32)
    image.pixels.foreach_get(px)
    # Blender's rows run bottom-up; a byte image's pixels are its stored values / 255, a float
    # image's are linear and get the sRGB curve the texture file would have.
    px = px.reshape(h, w, image.channels)[::-1]
    px = np.repeat(px[..., :1], 3, axis=2) if image.channels < 3 else px[..., :3]
    if image.is_float:
        px = np.where(px <= 0.0031308, 12.92 * px, 1.055 * np.power(np.clip(px, 0, None), 1 / 2.4) - 0.055)
    return np.clip(np.rint(px * 255), 0, 255).astype(np.uint8)


def decimated_copy_arrays(obj, face_budget: int):
    """The evaluated mesh through Blender's Decimate (collapse, which carries the UVs) to at most about
    ``face_budget`` triangles, on a temporary copy (the user's object is not touched): world vertices
    (mm), triangles and corner UVs; None where the mesh is within the budget already."""
    ev = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
    data = bpy.data.meshes.new_from_object(ev)
    data.calc_loop_triangles()
    triangles = len(data.loop_triangles)
    if triangles <= face_budget:
        bpy.data.meshes.remove(data)
        return None
    tmp = bpy.data.objects.new("scant web decimation", data)
    try:
        bpy.context.scene.collection.objects.link(tmp)
        tmp.matrix_world = obj.matrix_world
        mod = tmp.modifiers.new("decimate", "DECIMATE")
        mod.decimate_type, mod.use_collapse_triangulate = "COLLAPSE", True
        mod.ratio = 0.995 * face_budget / triangles  # the collapse lands within a few faces of the ratio
        bpy.context.view_layer.update()
        v, f = measure.evaluated_arrays(tmp)
        return v, f, corner_uvs(tmp)
    finally:
        bpy.data.objects.remove(tmp)
        bpy.data.meshes.remove(data)


def texture_pixels(texture) -> np.ndarray:
    """A ``base_colour_texture`` (an image file or an H x W x 3 uint8 array) as an H x W x 3 uint8 array."""
    if isinstance(texture, np.ndarray):
        return texture[..., :3]
    from PIL import Image

    with Image.open(texture) as im:
        return np.asarray(im.convert("RGB"))


def sample_bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """The colour of ``image`` (H x W x 3, row 0 at the top) at each UV (N x 2, v up), bilinear between
    texel centres and clamped at the border, as float RGB 0-255."""
    h, w = image.shape[:2]
    x = np.clip(uv[:, 0] * w - 0.5, 0, w - 1)
    y = np.clip((1.0 - uv[:, 1]) * h - 0.5, 0, h - 1)
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    img = image.astype(np.float64)
    top = img[y0, x0] * (1 - fx) + img[y0, x1] * fx
    bottom = img[y1, x0] * (1 - fx) + img[y1, x1] * fx
    return top * (1 - fy) + bottom * fy


def baked_vertex_colours(obj, texture) -> np.ndarray | None:
    """The texture baked to vertex colours of the evaluated mesh (the vertices ``measure.evaluated_arrays``
    returns, in its order): each vertex the mean of the texture at its corners' UVs (a vertex on a UV
    seam gets both islands' texels, which show the same surface), N x 3 uint8 sRGB as the texture
    stores it; None without a UV layer. A vertex no face uses gets the mean of the others."""
    ev = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
    me = ev.to_mesh()  # an evaluated copy: the user's mesh gets no colour attribute
    try:
        if me.uv_layers.active is None:
            return None
        n_vertices = len(me.vertices)
        corner_vertex = np.empty(len(me.loops), np.int64)
        me.loops.foreach_get("vertex_index", corner_vertex)
        uv = np.empty(len(me.loops) * 2)
        me.uv_layers.active.data.foreach_get("uv", uv)
    finally:
        ev.to_mesh_clear()
    samples = sample_bilinear(texture_pixels(texture), uv.reshape(-1, 2))
    sums = np.zeros((n_vertices, 3))
    np.add.at(sums, corner_vertex, samples)
    counts = np.bincount(corner_vertex, minlength=n_vertices)
    used = counts > 0
    colours = np.empty((n_vertices, 3))
    colours[used] = sums[used] / counts[used, None]
    colours[~used] = colours[used].mean(axis=0) if used.any() else 128.0
    return np.clip(np.rint(colours), 0, 255).astype(np.uint8)


def write_coloured_ply(path: Path, vertices: np.ndarray, faces: np.ndarray, colours: np.ndarray) -> Path:
    """``path`` as a binary PLY (mm) with an RGB(A) colour per vertex (red, green, blue, alpha uchar, as
    MeshLab, CloudCompare and Blender read them), welded as the core's uncoloured PLY export welds it,
    so the sidecar's face count still holds; written beside and moved into place."""
    import trimesh

    rgba = np.column_stack([colours, np.full(len(colours), 255, np.uint8)])
    coloured = trimesh.Trimesh(np.asarray(vertices, float), np.asarray(faces), vertex_colors=rgba, process=True)
    tmp = path.with_name(f".{path.name}.partial")
    tmp.write_bytes(coloured.export(file_type="ply"))
    os.replace(tmp, path)
    return path


# Properties as module constants: pyflakes reads the strings inside annotations as names.
DIRECTORY = bpy.props.StringProperty(name="Folder", subtype="DIR_PATH")
FORMATS = bpy.props.EnumProperty(
    name="Formats", options={"ENUM_FLAG"}, default={"glb", "stl", "ply", "obj"},
    items=[("glb", "GLB", "glTF binary, metres (glTF's unit), Y-up, texture embedded"),
           ("stl", "STL", "millimetres"), ("ply", "PLY", "millimetres"),
           ("obj", "OBJ", "millimetres, with its .mtl and texture image")])
NAME = bpy.props.StringProperty(name="File name", default="", description="Stem of the files (default: the object's)")
WEB = bpy.props.BoolProperty(
    name="Web version", default=False,
    description="Also <name>_web.glb: decimated, texture downsized to JPEG, for Sketchfab, model-viewer, three.js")
WEB_FACES = bpy.props.IntProperty(name="Web faces", default=100_000, min=4,
                                  description="Face budget of the web version (Blender's Decimate)")
WEB_TEXTURE_PX = bpy.props.IntProperty(name="Web texture", default=2048, min=16, max=16384, subtype="PIXEL",
                                       description="Longest side of the web version's texture")


class SCANT_OT_export_specimen(ScantOperator, bpy.types.Operator):
    """Export the active specimen as posed and cleaned: GLB (metres, textured), STL, PLY, OBJ (mm, the OBJ
    textured), an optional decimated web GLB and a JSON sidecar"""

    bl_idname = "scant.export_specimen"
    bl_label = "Export scant specimen"
    bl_options = {"REGISTER"}  # writes files, changes no data: nothing to undo

    directory: DIRECTORY
    formats: FORMATS
    name: NAME
    web: WEB
    web_faces: WEB_FACES
    web_texture_px: WEB_TEXTURE_PX

    @classmethod
    def poll(cls, context):
        return poll_mesh(cls, context)

    def invoke(self, context, event):
        if not self.directory:
            s = context.scene.scant
            root = Path(bpy.path.abspath(s.project_dir)) if s.project_dir else Path(bpy.path.abspath("//"))
            self.directory = str(root / "export")
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def draw(self, context):
        col = self.layout.column()
        col.prop(self, "formats")
        col.prop(self, "name")
        col.prop(self, "web")
        sub = col.column()
        sub.enabled = self.web
        sub.prop(self, "web_faces")
        sub.prop(self, "web_texture_px")

    def run(self, context, s):
        from scant_core.meshio import EXPORT_UNITS, export_specimen

        obj = mesh.require_mesh(context.active_object)
        project = obj.get("scant_project") or (bpy.path.abspath(s.project_dir) if s.project_dir else "")
        if not project:
            raise mesh.PostprocessError("no scan project for this object: set the project folder (Scanner setup) "
                                        "or import it with Import Scan")
        if not self.directory:
            raise mesh.PostprocessError("choose a folder to export to")
        if not self.formats and not self.web:
            raise mesh.PostprocessError("choose at least one format (or the web version)")
        v, f = measure.evaluated_arrays(obj)  # as the user sees it, in mm
        uv = corner_uvs(obj)
        texture = base_colour_texture(obj) if uv is not None else None
        if self.web and texture is None:
            raise mesh.PostprocessError(f"{obj.name} has no texture (UVs and a base-colour image) for the web "
                                        "version: import the model with Import Scan, or untick Web version")
        web_mesh = decimated_copy_arrays(obj, self.web_faces) if self.web else None
        steps = [x for x in measure.steps(obj).split(";") if x]
        files = export_specimen(Path(project), sorted(self.formats), Path(bpy.path.abspath(self.directory)),
                                name=self.name or bpy.path.clean_name(obj.name), vertices=v, faces=f,
                                steps=[f"Blender: {x}" for x in steps],
                                corner_uv=uv if texture is not None else None, texture=texture,
                                web=self.web, web_faces=self.web_faces, web_texture_px=self.web_texture_px,
                                web_mesh=web_mesh)
        note = ""
        if "ply" in files:
            # The core writes the PLY without colours for a given mesh; the model's own PLY has them,
            # so this one gets the texture baked to its vertices.
            colours = baked_vertex_colours(obj, texture) if texture is not None else None
            if colours is not None and len(colours) == len(v):
                write_coloured_ply(files["ply"], v, f, colours)
                note = "; the PLY with the texture as vertex colours"
            else:
                note = f"; the PLY without colours ({obj.name} has no UVs and base-colour texture)"
        return "exported " + ", ".join(f"{p.name} ({EXPORT_UNITS.get(k, 'sidecar')}, {p.stat().st_size / 1e6:.2f} MB)"
                                       for k, p in files.items()) + note


def _menu(self, context):
    self.layout.operator(SCANT_OT_export_specimen.bl_idname, text="scant specimen (.glb, .stl, .ply, .obj)")


def menu_register():
    bpy.types.TOPBAR_MT_file_export.append(_menu)


def menu_unregister():
    bpy.types.TOPBAR_MT_file_export.remove(_menu)


CLASSES = [SCANT_OT_export_specimen]
