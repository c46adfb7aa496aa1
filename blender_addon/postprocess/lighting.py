"""The scanner's illumination recreated around a scan camera, for inspection renders and turntables.

The dome is built in the camera's frame, as on the scanner, where the camera
and dome are fixed and the gimbal turns the specimen; placed with a view's
camera it lights the model as that view's capture was lit. Two grey matte
half-domes (upper and lower, meeting at the camera's horizon) centred on the rotation
centre, a port in the dome where the camera looks in, and in each half an
LED ring (emissive) inside a translucent diffuser ring.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import bmesh
import bpy
import numpy as np
from mathutils import Matrix, Vector

from .mesh import PostprocessError

COLLECTION = "scanner lighting"
WORLD = "scant dark"
MATERIALS = ("scant dome grey", "scant LED", "scant diffuser")
# The scene's world before scanner lighting replaced it: an ID pointer (it keeps the world alive, a
# name would not), or "" for a scene that had none.
SAVED_WORLD = "scant_world_before_lighting"


@dataclass
class DomeOptions:
    radius_fraction: float = 0.6  # dome radius over the camera distance (the camera sits outside the dome)
    gap_fraction: float = 0.0  # gap between the half-domes, over the dome radius (a dark seam when > 0)
    port_deg: float = 9.0  # half-angle of the camera port, seen from the dome centre
    grey: float = 0.6  # the domes' matte albedo
    ring_latitude_deg: float = 35.0
    led_strength: float = 5.0  # emission strength of the diffusers


def _material(name: str, kind: str, value) -> bpy.types.Material:
    mat = bpy.data.materials.get(name) or bpy.data.materials.new(name)
    if bpy.app.version < (5, 0, 0):  # always on (and deprecated) from 5.0
        mat.use_nodes = True
    nt = mat.node_tree
    for n in list(nt.nodes):
        nt.nodes.remove(n)
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    if kind == "matte":
        sh = nt.nodes.new("ShaderNodeBsdfDiffuse")
        sh.inputs["Color"].default_value = (value, value, value, 1.0)
    elif kind == "diffuser":
        # What leaves a diffuser is what lights the specimen, so the diffuser carries the emission
        # (Cycles samples emissive meshes directly; LEDs hidden inside a translucent shell would be
        # found only by chance and render as noise). ``value`` is the emission strength.
        sh = nt.nodes.new("ShaderNodeMixShader")
        sh.inputs["Fac"].default_value = 0.8
        tr = nt.nodes.new("ShaderNodeBsdfTranslucent")
        tr.inputs["Color"].default_value = (0.9, 0.9, 0.9, 1.0)
        em = nt.nodes.new("ShaderNodeEmission")
        em.inputs["Color"].default_value = (1.0, 0.97, 0.92, 1.0)  # neutral-warm white LEDs
        em.inputs["Strength"].default_value = value
        nt.links.new(tr.outputs[0], sh.inputs[1])
        nt.links.new(em.outputs[0], sh.inputs[2])
    else:  # the LED strip inside the diffuser: white, faintly lit
        sh = nt.nodes.new("ShaderNodeEmission")
        sh.inputs["Strength"].default_value = value
    nt.links.new(sh.outputs[0], out.inputs["Surface"])
    return mat


def _half_dome(name: str, radius: float, upper: bool, gap: float, port_deg: float, camera_dir: np.ndarray):
    bm = bmesh.new()
    bmesh.ops.create_uvsphere(bm, u_segments=64, v_segments=32, radius=radius)
    # Poles on the split axis (camera up): the cut then follows the equator ring, and the thin
    # pole triangles are not left straddling the view axis behind the specimen.
    bmesh.ops.rotate(bm, verts=bm.verts, cent=(0.0, 0.0, 0.0), matrix=Matrix.Rotation(math.pi / 2, 3, "X"))
    port = math.cos(math.radians(port_deg))
    doomed = []
    for f in bm.faces:
        c = np.array(f.calc_center_median())
        if (c[1] < 0) if upper else (c[1] > 0):  # camera frame: +Y is up
            doomed.append(f)
        elif c @ camera_dir / radius > port:
            doomed.append(f)
    bmesh.ops.delete(bm, geom=doomed, context="FACES")
    # The halves stand ``gap`` apart, as the scanner's two shells do where they meet.
    bmesh.ops.translate(bm, verts=bm.verts, vec=(0.0, (gap if upper else -gap) / 2, 0.0))
    me = bpy.data.meshes.new(name)
    bm.to_mesh(me)
    bm.free()
    return bpy.data.objects.new(name, me)


def _torus(name: str, major: float, minor: float, y: float, segments: int = 96, sides: int = 12):
    u = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    w = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    U, Wg = np.meshgrid(u, w, indexing="ij")
    r = major + minor * np.cos(Wg)
    verts = np.stack([r * np.cos(U), y + minor * np.sin(Wg), r * np.sin(U)], axis=-1).reshape(-1, 3)
    faces = []
    for i in range(segments):
        for j in range(sides):
            a, b = i * sides + j, ((i + 1) % segments) * sides + j
            c, d = ((i + 1) % segments) * sides + (j + 1) % sides, i * sides + (j + 1) % sides
            faces.append((a, b, c, d))
    me = bpy.data.meshes.new(name)
    me.from_pydata(verts.tolist(), [], faces)
    return bpy.data.objects.new(name, me)


def build_scanner_lighting(camera_obj, options: DomeOptions | None = None, centre=None) -> list:
    """Dome, LED rings and diffusers around the rotation centre, fixed to ``camera_obj``'s frame.

    Everything goes in the ``scanner lighting`` collection and the scene gets the dark world
    ``scant dark``; the user's world is kept (``remove_scanner_lighting`` puts it back). Building
    again replaces the set, meshes included: no orphan data is left behind.
    """
    if camera_obj is None or camera_obj.type != "CAMERA":
        raise PostprocessError("no scan camera: import the scan's cameras and pick a view first")
    o = options or DomeOptions()
    scene = bpy.context.scene
    _clear_lighting_objects()  # a rebuild replaces the set; the saved world stays the user's
    coll = bpy.data.collections.get(COLLECTION) or bpy.data.collections.new(COLLECTION)
    if coll.name not in scene.collection.children:
        scene.collection.children.link(coll)
    cam_m = camera_obj.matrix_world.copy()
    # The rotation centre: the specimen frame's origin, unless the caller centres it elsewhere.
    centre_world = Vector((0.0, 0.0, 0.0)) if centre is None else Vector(centre)
    dist = (cam_m.translation - centre_world).length
    R = o.radius_fraction * dist
    # The rig's frame: the camera's axes, origin at the rotation centre; camera direction is +Z there.
    rig = Matrix.Translation(centre_world) @ cam_m.to_3x3().to_4x4()
    to_camera = np.array([0.0, 0.0, 1.0])  # camera local -Z looks at the centre, so the camera is at +Z
    grey = _material("scant dome grey", "matte", o.grey)
    led = _material("scant LED", "led", 1.0)
    diffuser = _material("scant diffuser", "diffuser", o.led_strength)
    made = []
    for upper in (True, False):
        tag = "upper" if upper else "lower"
        dome = _half_dome(f"dome {tag}", R, upper, o.gap_fraction * R, o.port_deg, to_camera)
        dome.data.materials.append(grey)
        made.append(dome)
        lat = math.radians(o.ring_latitude_deg)
        y = (1 if upper else -1) * 0.93 * R * math.sin(lat)
        major = 0.93 * R * math.cos(lat)
        ring = _torus(f"LED ring {tag}", major, 0.006 * R, y)
        ring.data.materials.append(led)
        shell = _torus(f"diffuser {tag}", major, 0.02 * R, y)
        shell.data.materials.append(diffuser)
        made += [ring, shell]
    for ob in made:
        ob.matrix_world = rig
        coll.objects.link(ob)
        ob["scant_lighting"] = True
    world = bpy.data.worlds.get(WORLD) or bpy.data.worlds.new(WORLD)
    if bpy.app.version < (5, 0, 0):
        world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Color"].default_value = (0.0, 0.0, 0.0, 1.0)
    if SAVED_WORLD not in scene and scene.world is not world:
        scene[SAVED_WORLD] = scene.world if scene.world is not None else ""
    scene.world = world
    return made


def _clear_lighting_objects() -> int:
    """Delete the lighting objects with their meshes; returns how many objects went."""
    coll = bpy.data.collections.get(COLLECTION)
    obs = list(coll.objects) if coll is not None else []
    obs += [ob for ob in bpy.data.objects if ob.get("scant_lighting") and ob not in obs]
    for ob in obs:
        data = ob.data
        bpy.data.objects.remove(ob)
        if isinstance(data, bpy.types.Mesh) and data.users == 0:
            bpy.data.meshes.remove(data)
    return len(obs)


def remove_scanner_lighting() -> int:
    """Remove the scanner lighting: objects, meshes, its materials and world, the collection; the
    scene's world before it is put back. Returns the number of objects removed (0: there was none)."""
    scene = bpy.context.scene
    n = _clear_lighting_objects()
    coll = bpy.data.collections.get(COLLECTION)
    if coll is not None:
        bpy.data.collections.remove(coll)
    for name in MATERIALS:
        mat = bpy.data.materials.get(name)
        if mat is not None and mat.users == 0:
            bpy.data.materials.remove(mat)
    if SAVED_WORLD in scene:
        saved = scene[SAVED_WORLD]
        scene.world = saved if isinstance(saved, bpy.types.World) else None
        del scene[SAVED_WORLD]
    world = bpy.data.worlds.get(WORLD)
    if world is not None and world.users == 0:
        bpy.data.worlds.remove(world)
    return n


def render_inspection(camera_obj, path: Path, samples: int = 32, matte: bool = False,
                      resolution_percentage: int = 100, threads: int = 0, denoise: bool = True) -> Path:
    """Render the scene through ``camera_obj`` with Cycles on the CPU into ``path`` (PNG, RGBA).

    ``matte``: the dome is hidden from camera rays (it still lights) and the
    film is transparent, so alpha is the specimen's silhouette.
    """
    scene = bpy.context.scene
    scene.camera = camera_obj
    r = scene.render
    r.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = samples
    scene.cycles.use_denoising = denoise and not matte  # a matte is measured, not looked at
    if threads:
        r.threads_mode, r.threads = "FIXED", threads
    r.resolution_percentage = resolution_percentage
    r.film_transparent = matte
    for ob in bpy.data.objects:
        if ob.get("scant_lighting"):
            ob.visible_camera = not matte
    r.image_settings.file_format = "PNG"
    r.image_settings.color_mode = "RGBA"
    scene.view_settings.view_transform = "Standard"
    path = Path(bpy.path.abspath(str(path)))
    path.parent.mkdir(parents=True, exist_ok=True)
    r.filepath = str(path)
    bpy.ops.render.render(write_still=True)
    for ob in bpy.data.objects:
        if ob.get("scant_lighting"):
            ob.visible_camera = True
    if not path.exists():
        raise PostprocessError(f"{path}: the render was not written (disk full or read-only?)")
    return path


def setup_turntable(objects, frames: int = 120, name: str = "turntable") -> bpy.types.Object:
    """Turn ``objects`` once about a vertical axis through their centre (``scene.setup_turntable``)."""
    from .scene import setup_turntable as turntable

    return turntable(objects, frames=frames, name=name)
