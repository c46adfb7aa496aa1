"""Animation of a rigged specimen: keyframes from a motion, a camera and a look, video and glTF out.

A :class:`scant_core.kinematics.Motion` (joint angles from a recording, an IK
fit to keypoints, or a procedural gait) becomes one keyframe per scene frame
on each pose bone's Euler XYZ rotation and on the root's location; the
kinematics module uses Blender's bone conventions, so the angles go on
unchanged. Frames are rendered with Cycles on the CPU (or EEVEE) to PNGs, which
Blender's sequencer encodes to MP4 (FFmpeg) and Pillow to a GIF.
"""

from __future__ import annotations

import math
import shutil
import tempfile
from pathlib import Path

import bpy
import numpy as np
from mathutils import Vector

from .mesh import PostprocessError

TARGET = "scant camera target"
CAMERA = "scant animation camera"
STUDIO = "scant studio"


def skeleton_from_armature(armature_obj):
    """The armature as a :class:`Skeleton`, rest frames read from its bones (roll included)."""
    from scant_core.kinematics import Skeleton

    if armature_obj is None or armature_obj.type != "ARMATURE":
        raise PostprocessError("select the specimen's armature (rig it first)")
    bones = list(armature_obj.data.bones)
    if not bones:
        raise PostprocessError(f"armature {armature_obj.name!r} has no bones")
    order, seen = [], set()

    def visit(b):
        if b.name in seen:
            return
        if b.parent:
            visit(b.parent)
        seen.add(b.name)
        order.append(b)

    for b in bones:
        visit(b)
    idx = {b.name: i for i, b in enumerate(order)}
    return Skeleton([b.name for b in order], [idx[b.parent.name] if b.parent else -1 for b in order],
                    [tuple(b.head_local) for b in order], [tuple(b.tail_local) for b in order],
                    np.array([np.array(b.matrix_local.to_3x3()) for b in order]))


def set_frame_rate(scene, fps: float) -> None:
    """Scene rate = ``fps`` (Blender keeps an integer rate and a divisor: 29.97 is 30 / 1.001)."""
    whole = max(1, int(round(fps)))
    scene.render.fps, scene.render.fps_base = whole, whole / float(fps)


def keyframe_motion(armature_obj, motion, frame_start: int = 1) -> int:
    """One keyframe per frame on every moved bone's rotation (Euler XYZ) and the root's location.

    Sets the scene's rate to the motion's and its frame range to the motion; returns the number of
    frames keyed. Bones the motion does not name keep their pose.
    """
    if armature_obj is None or armature_obj.type != "ARMATURE":
        raise PostprocessError("select the specimen's armature (rig it first)")
    missing = [n for n in motion.names if n not in armature_obj.pose.bones]
    if missing:
        raise PostprocessError(f"armature {armature_obj.name!r} has no bone {missing[0]!r} for the motion")
    scene = bpy.context.scene
    set_frame_rate(scene, motion.fps)
    root = next(b.name for b in armature_obj.data.bones if b.parent is None)
    moved = range(len(motion.names))
    if armature_obj.animation_data and armature_obj.animation_data.action:
        armature_obj.animation_data.action = None  # a new motion replaces the old, not mixed with it
    prefs = bpy.context.preferences.edit
    old = prefs.keyframe_new_interpolation_type
    prefs.keyframe_new_interpolation_type = "LINEAR"  # sampled at every frame: no easing between samples
    try:
        for pb in armature_obj.pose.bones:
            pb.rotation_mode = "XYZ"
        for f in range(motion.frames):
            frame = frame_start + f
            for j in moved:
                pb = armature_obj.pose.bones[motion.names[j]]
                pb.rotation_euler = motion.angles[f, j].tolist()
                pb.keyframe_insert("rotation_euler", frame=frame, group=pb.name)
            pr = armature_obj.pose.bones[root]
            pr.location = motion.location[f].tolist()
            pr.keyframe_insert("location", frame=frame, group=root)
    finally:
        prefs.keyframe_new_interpolation_type = old
    scene.frame_start, scene.frame_end = frame_start, frame_start + motion.frames - 1
    scene.frame_set(frame_start)
    return motion.frames


def action_fcurves(obj) -> list:
    """The F-curves animating ``obj`` (Blender 4.4+ layered actions, or a legacy action)."""
    ad = obj.animation_data
    if ad is None or ad.action is None:
        return []
    act = ad.action
    if getattr(act, "is_action_layered", False):
        from bpy_extras.anim_utils import action_get_channelbag_for_slot

        bag = action_get_channelbag_for_slot(act, ad.action_slot)
        return list(bag.fcurves) if bag else []
    return list(act.fcurves)


def pose_angles(armature_obj) -> dict[str, np.ndarray]:
    """Each pose bone's Euler XYZ rotation (radians) at the current frame."""
    return {pb.name: np.array(pb.rotation_euler) for pb in armature_obj.pose.bones}


def body_path(skeleton, motion) -> np.ndarray:
    """World positions of the root's head over the motion's frames."""
    _, H, _ = skeleton.pose(motion.on(skeleton).angles, motion.location)
    return H[:, skeleton.root]


def setup_camera(path: np.ndarray, extent: float, mode: str = "follow", frame_start: int = 1,
                 azimuth_deg: float = 60.0, elevation_deg: float = 28.0, lens: float = 50.0):
    """A camera aimed at a target empty: ``follow`` rides along the body's path, ``orbit`` also circles
    it once over the animation, ``fixed`` frames the whole path from one place."""
    if mode not in ("follow", "orbit", "fixed"):
        raise PostprocessError(f"camera {mode!r}: choose follow, orbit or fixed")
    scene = bpy.context.scene
    for name in (CAMERA, TARGET):
        old = bpy.data.objects.get(name)
        if old is not None:
            bpy.data.objects.remove(old)
    target = bpy.data.objects.new(TARGET, None)
    scene.collection.objects.link(target)
    cam = bpy.data.objects.new(CAMERA, bpy.data.cameras.new(CAMERA))
    scene.collection.objects.link(cam)
    cam.data.lens = lens
    span = float(np.ptp(path[:, :2], axis=0).max()) if mode == "fixed" else 0.0
    # Distance that fits ``extent`` (plus the path, for a fixed camera) in the narrower film side.
    half_fov = math.atan(0.5 * cam.data.sensor_width * min(1.0, scene.render.resolution_y /
                                                          max(1, scene.render.resolution_x)) / lens)
    dist = 0.6 * (extent + span) / math.tan(half_fov)
    cam.data.clip_start, cam.data.clip_end = dist * 0.01, dist * 20
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    cam.location = (dist * math.cos(el) * math.cos(az), dist * math.cos(el) * math.sin(az), dist * math.sin(el))
    cam.parent = target
    track = cam.constraints.new("TRACK_TO")
    track.target, track.track_axis, track.up_axis = target, "TRACK_NEGATIVE_Z", "UP_Y"
    prefs = bpy.context.preferences.edit
    old = prefs.keyframe_new_interpolation_type
    prefs.keyframe_new_interpolation_type = "LINEAR"
    try:
        if mode == "fixed":
            target.location = tuple(path.mean(axis=0))
        else:
            n = len(path)
            for f in range(n):
                target.location = tuple(path[f])
                target.keyframe_insert("location", frame=frame_start + f)
                if mode == "orbit":
                    target.rotation_euler = (0.0, 0.0, 2 * math.pi * f / n)
                    target.keyframe_insert("rotation_euler", index=2, frame=frame_start + f)
    finally:
        prefs.keyframe_new_interpolation_type = old
    scene.camera = cam
    return cam


def studio_look(ground_z: float, extent: float, floor: bool = True) -> list:
    """A soft studio: light grey world, a key and a fill area light, and a matte floor at ``ground_z``."""
    scene = bpy.context.scene
    old = bpy.data.collections.get(STUDIO)
    if old is not None:
        for ob in list(old.objects):
            bpy.data.objects.remove(ob)
        bpy.data.collections.remove(old)
    coll = bpy.data.collections.new(STUDIO)
    scene.collection.children.link(coll)
    world = bpy.data.worlds.get(STUDIO) or bpy.data.worlds.new(STUDIO)
    if bpy.app.version < (5, 0, 0):
        world.use_nodes = True
    bg = world.node_tree.nodes["Background"]
    bg.inputs["Color"].default_value = (0.8, 0.82, 0.85, 1.0)
    bg.inputs["Strength"].default_value = 0.6
    scene.world = world
    made = []
    for name, pos, energy in (("key", (1.0, -1.2, 2.0), 1.0), ("fill", (-1.5, 1.0, 1.0), 0.35)):
        light = bpy.data.lights.new(f"{STUDIO} {name}", "AREA")
        light.size = extent
        # Area lights fall off with distance squared: scale power with the scene's size (mm units).
        light.energy = energy * 40.0 * extent ** 2
        ob = bpy.data.objects.new(light.name, light)
        ob.location = Vector(pos) * 2.5 * extent
        tr = ob.constraints.new("TRACK_TO")
        tr.target = bpy.data.objects.get(TARGET)
        tr.track_axis, tr.up_axis = "TRACK_NEGATIVE_Z", "UP_Y"
        coll.objects.link(ob)
        made.append(ob)
    if floor:
        me = bpy.data.meshes.new(f"{STUDIO} floor")
        s = 50.0 * extent
        me.from_pydata([(-s, -s, 0), (s, -s, 0), (s, s, 0), (-s, s, 0)], [], [(0, 1, 2, 3)])
        ob = bpy.data.objects.new(me.name, me)
        ob.location.z = ground_z
        mat = bpy.data.materials.new(f"{STUDIO} floor")
        bsdf = mat.node_tree.nodes.get("Principled BSDF")
        if bsdf is not None:
            bsdf.inputs["Base Color"].default_value = (0.7, 0.7, 0.68, 1.0)
            bsdf.inputs["Roughness"].default_value = 0.9
        me.materials.append(mat)
        coll.objects.link(ob)
        made.append(ob)
    return made


def scanner_look(camera_obj) -> list:
    """The scanner's dome and LED rings (``lighting.build_scanner_lighting``) around the camera's target,
    carried with it, so a walking specimen stays lit as in its scan, on the scanner's black."""
    from .lighting import build_scanner_lighting

    bpy.context.view_layer.update()  # the camera's aim (its Track To) evaluated: the dome's port faces it
    made = build_scanner_lighting(camera_obj)
    target = camera_obj.parent
    if target is not None:
        inv = target.matrix_world.to_3x3().inverted()
        for ob in made:
            # Built about the origin in the camera's orientation: the same, centred on the moving target.
            rot = ob.matrix_world.to_3x3()
            ob.parent = target
            ob.matrix_parent_inverse.identity()
            ob.matrix_basis = (inv @ rot).to_4x4()
    for ob in made:
        # The scanner's port frames a macro lens's narrow view; a wider animation camera would see the
        # dome's dark outside around it. The dome still lights the specimen, unseen.
        ob.visible_camera = False
    return made


def render_frames(folder: Path, width: int, height: int, engine: str = "cycles", samples: int = 16,
                  threads: int = 0) -> list[Path]:
    """Render the scene's frame range to ``folder/frame_0001.png``...; returns the files in order."""
    scene = bpy.context.scene
    if scene.camera is None:
        raise PostprocessError("the scene has no camera to render the animation through")
    r = scene.render
    engines = {"cycles": "CYCLES", "eevee": "BLENDER_EEVEE", "workbench": "BLENDER_WORKBENCH"}
    if engine not in engines:
        raise PostprocessError(f"render engine {engine!r}: choose cycles, eevee or workbench")
    r.engine = engines[engine]
    if engine == "cycles":
        scene.cycles.device = "CPU"
        scene.cycles.samples = samples
        scene.cycles.use_denoising = False
    elif engine == "eevee":
        scene.eevee.taa_render_samples = samples
    if threads:
        r.threads_mode, r.threads = "FIXED", threads
    r.resolution_x, r.resolution_y, r.resolution_percentage = width, height, 100
    r.film_transparent = False
    r.image_settings.media_type = "IMAGE"
    r.image_settings.file_format = "PNG"
    r.image_settings.color_mode = "RGB"
    scene.view_settings.view_transform = "Standard"
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    files = []
    for f in range(scene.frame_start, scene.frame_end + 1):
        scene.frame_set(f)
        r.filepath = str(folder / f"frame_{f:04d}.png")
        bpy.ops.render.render(write_still=True)
        files.append(folder / f"frame_{f:04d}.png")
    missing = [p for p in files if not p.exists()]
    if missing:
        raise PostprocessError(f"{missing[0]}: the render was not written (disk full or read-only?)")
    return files


def encode_mp4(frames: list[Path], out: Path, fps: float) -> Path:
    """PNG frames -> an H.264 MP4 through Blender's sequencer and FFmpeg output (a scene of its own)."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.exists():
        out.unlink()
    main = bpy.context.window.scene if bpy.context.window else bpy.context.scene
    enc = bpy.data.scenes.new("scant encode")
    try:
        set_frame_rate(enc, fps)
        ed = enc.sequence_editor_create()
        strip = ed.strips.new_image("frames", str(frames[0]), 1, 1)
        for p in frames[1:]:
            strip.elements.append(p.name)
        enc.frame_start, enc.frame_end = 1, len(frames)
        r = enc.render
        from PIL import Image

        with Image.open(frames[0]) as im:
            w, h = im.size
        # H.264 wants even sides.
        r.resolution_x, r.resolution_y, r.resolution_percentage = w + w % 2, h + h % 2, 100
        r.image_settings.media_type = "VIDEO"
        r.image_settings.file_format = "FFMPEG"
        r.ffmpeg.format, r.ffmpeg.codec = "MPEG4", "H264"
        r.ffmpeg.constant_rate_factor = "HIGH"
        r.use_sequencer = True
        enc.view_settings.view_transform = "Standard"
        r.filepath = str(out)
        with bpy.context.temp_override(scene=enc):
            bpy.ops.render.render(animation=True, scene=enc.name)
    finally:
        bpy.data.scenes.remove(enc)
        if bpy.context.window:
            bpy.context.window.scene = main
    if not out.exists():
        # Blender appends the frame range to names without an extension it knows.
        made = sorted(out.parent.glob(out.stem + "*.mp4"))
        if not made:
            raise PostprocessError(f"{out}: FFmpeg wrote no video (is this Blender built with FFmpeg?)")
        made[0].rename(out)
    return out


def write_gif(frames: list[Path], out: Path, fps: float) -> Path:
    """PNG frames -> a looping GIF (Pillow), one frame per rendered frame.

    GIF stores delays in hundredths of a second, so 24 fps (41.7 ms) cannot be one delay: each
    frame gets the whole hundredths that keep the running time on the video's (40, 40, 50, ...),
    so the loop lasts what the video does. Browsers treat delays under 20 ms as 100 ms, hence the
    floor (above 50 fps the GIF runs slower than the video)."""
    from PIL import Image

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    ims = [Image.open(p).convert("RGB") for p in frames]
    ticks = [round(i * 100 / fps) for i in range(len(ims) + 1)]
    delays = [max(10 * (b - a), 20) for a, b in zip(ticks, ticks[1:])]
    ims[0].save(out, save_all=True, append_images=ims[1:], duration=delays if len(ims) > 1 else delays[0],
                loop=0, disposal=1)
    for im in ims:
        im.close()
    return out


def video_frame_count(path: Path) -> int:
    """Frames in a video file, as Blender's movie clip reader counts them."""
    clip = bpy.data.movieclips.load(str(path))
    try:
        return int(clip.frame_duration)
    finally:
        bpy.data.movieclips.remove(clip)


def render_animation(mp4: Path | None, gif: Path | None, width: int, height: int, engine: str = "cycles",
                     samples: int = 16, threads: int = 0, keep_frames: Path | None = None) -> list[Path]:
    """Render the scene's frame range and write the MP4 and/or GIF; returns the files written."""
    if mp4 is None and gif is None and keep_frames is None:
        raise PostprocessError("name an output: an .mp4, a .gif or a folder for the frames")
    fps = bpy.context.scene.render.fps / bpy.context.scene.render.fps_base
    folder = Path(keep_frames) if keep_frames else Path(tempfile.mkdtemp(prefix="scant-frames-"))
    try:
        frames = render_frames(folder, width, height, engine, samples, threads)
        out = []
        if mp4 is not None:
            out.append(encode_mp4(frames, mp4, fps))
        if gif is not None:
            out.append(write_gif(frames, gif, fps))
        return out
    finally:
        if keep_frames is None:
            shutil.rmtree(folder, ignore_errors=True)


def export_gltf(path: Path, objects) -> Path:
    """The animated rig and its mesh as glTF (``.glb`` binary, else ``.gltf``), every frame sampled."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    for ob in bpy.context.view_layer.objects:
        ob.select_set(False)
    for ob in objects:
        ob.select_set(True)
    bpy.context.view_layer.objects.active = objects[0]
    fmt = "GLB" if path.suffix.lower() == ".glb" else "GLTF_SEPARATE"
    scene = bpy.context.scene
    bpy.ops.export_scene.gltf(filepath=str(path), export_format=fmt, use_selection=True,
                              export_animations=True, export_force_sampling=True, export_frame_range=True,
                              export_optimize_animation_size=False, export_anim_single_armature=True,
                              export_current_frame=False)
    scene.frame_set(scene.frame_current)
    if not path.exists():
        raise PostprocessError(f"{path}: the glTF exporter wrote nothing")
    return path
