"""Render synthetic labelled samples of a rigged specimen: the worker behind ``scant synth-data``.

Run in a separate process so that scant_core never loads bpy::

    python synth_render.py prepare JOB.json   # a rigged model -> a normalised .blend + its rig description
    python synth_render.py render JOB.json    # samples from that .blend, one done record each

``prepare`` (``synth_prepare.py``) job: ``model`` (a project folder or a .blend), ``mesh`` (``model``:
the reconstructed model where there is one; ``truth``: the ground-truth mesh), ``blend`` and ``meta``
(where to write).

``render`` job: ``blend``, ``meta``, ``width``, ``height``, ``engine`` (``eevee`` | ``cycles``),
``samples`` (render samples), ``threads`` (0: all), ``image_format`` (``jpg`` | ``png``),
``jpeg_quality``, ``passes`` (``depth``, ``normal``: EXR beside the picture), ``options`` (for
``scant_core.synthdata.randomize.draw_sample``), ``out`` (a folder) and ``items``:
``[{name, seed, digest, override?, keep_blend?}]``. Per item it writes
``<name>.<image_format>`` (the picture, sensor noise added), ``<name>_ids.png`` (8-bit instance IDs,
0 = background, i = instance i, from a flat-emission Cycles render sampled at the pixel centres) and,
last, ``<name>.json``: the camera (K, R, t; OpenCV convention, mm), every instance's keypoints in
pixels, 3D (mm) and visibility (COCO flags), the drawn parameters and ``digest``. It prints one JSON
line per item (name and seconds).
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from pathlib import Path

import bpy  # noqa: I001  (bpy before cv2: see docs/platform notes)
import numpy as np
from mathutils import Matrix, Quaternion, Vector
from mathutils.bvhtree import BVHTree

import cv2  # noqa: E402

from scant_core.synthdata.randomize import draw_sample, merge_override

from synth_prepare import WorkerError, prepare  # noqa: E402  (beside this script: run as a script)
from synth_scene import SceneDressing, _direction  # noqa: E402

ID_STEP = 16  # grey levels between instance IDs in the flat render: decoding survives rounding
MAX_INSTANCES = 255 // ID_STEP



# ---------------------------------------------------------------------------------------------- render

def _look_at(C: np.ndarray, target: np.ndarray, roll_deg: float) -> np.ndarray:
    """World -> camera rotation (OpenCV: x right, y down, z forward) looking from C at target."""
    z = target - C
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = math.cos(math.radians(roll_deg)), math.sin(math.radians(roll_deg))
    x, y = c * x + s * y, -s * x + c * y
    return np.stack([x, y, z])


def _linear_keys(obj) -> None:
    """Make ``obj``'s keys linear (Python's keyframe_insert makes Bezier keys whatever the preference):
    a steady motion, so the middle of the shutter is the middle of the motion."""
    from bpy_extras import anim_utils

    ad = obj.animation_data
    for fc in anim_utils.action_get_channelbag_for_slot(ad.action, ad.action_slot).fcurves:
        for key in fc.keyframe_points:
            key.interpolation = "LINEAR"


def _to_matrix(a) -> Matrix:
    return Matrix([list(map(float, row)) for row in np.asarray(a)])


def _eevee_settings(sc, samples: int) -> None:
    """EEVEE for training pictures on a CPU (Mesa's software GL, llvmpipe, is what headless Blender gets
    without a GPU): each temporal sample costs ~8 CPU seconds at 1024 x 1024 there, so one by default
    (the sensor noise hides the aliasing it leaves); no ray tracing and no horizon-scan GI (a matte
    scene: the light probes' reflections suffice), and coarser, untraced soft shadows (about 3 of those
    8 seconds are the sun's virtual shadow map)."""
    e = sc.eevee
    e.taa_render_samples = max(1, samples)
    e.use_raytracing = False
    e.use_fast_gi = False
    e.use_shadows = True
    e.shadow_resolution_scale = 0.5
    e.shadow_ray_count = 1
    e.shadow_step_count = 2
    e.shadow_pool_size = "64"
    e.use_volumetric_shadows = False


class Renderer(SceneDressing):
    def __init__(self, job: dict):
        self.job = job
        bpy.ops.wm.open_mainfile(filepath=str(job["blend"]))
        self.meta = json.loads(Path(job["meta"]).read_text())
        self.rig = bpy.data.objects["scant_rig"]
        self.specimen = bpy.data.objects["scant_specimen"]
        self.W, self.H = int(job["width"]), int(job["height"])
        n = len(self.specimen.data.polygons)
        fb = np.empty(n, np.int32)
        self.specimen.data.attributes["scant_bone"].data.foreach_get("value", fb)
        self.face_bone = fb
        self.bone_names = [b["name"] for b in self.meta["bones"]]
        for o in (self.rig, self.specimen):
            o.hide_render = True  # the template: every individual is a copy
        self.scene = bpy.context.scene
        self._setup_scene()

    def _setup_scene(self):
        sc, job = self.scene, self.job
        sc.unit_settings.system = "METRIC"
        sc.unit_settings.scale_length = 0.001  # one unit is a millimetre: depth of field in real units
        r = sc.render
        r.resolution_x, r.resolution_y, r.resolution_percentage = self.W, self.H, 100
        r.image_settings.file_format = "PNG"
        r.image_settings.color_mode = "RGB"
        r.image_settings.color_depth = "8"
        r.dither_intensity = 0.0
        if job.get("threads"):
            r.threads_mode = "FIXED"
            r.threads = int(job["threads"])
        sc.cycles.device = "CPU"
        sc.cycles.seed = 0
        sc.cycles.use_denoising = False
        sc.cycles.use_adaptive_sampling = False
        # Few bounces: a matte specimen on matte ground looks the same, and every bounce costs a ray.
        sc.cycles.max_bounces = int(job.get("max_bounces", 3))
        sc.cycles.diffuse_bounces = sc.cycles.glossy_bounces = min(2, sc.cycles.max_bounces)
        sc.cycles.use_light_tree = False  # two or three lights: the tree costs more than it saves
        sc.cycles.transmission_bounces = sc.cycles.volume_bounces = sc.cycles.transparent_max_bounces = 0
        sc.cycles.caustics_reflective = sc.cycles.caustics_refractive = False
        _eevee_settings(sc, int(job.get("samples", 1)))
        r.use_compositing = r.use_sequencer = False  # nothing to composite: the picture is the render
        r.image_settings.compression = 0  # the colour render is a temporary file, read back at once
        cam_data = bpy.data.cameras.new("scant_camera")
        cam_data.sensor_fit = "HORIZONTAL"
        self.camera = bpy.data.objects.new("scant_camera", cam_data)
        sc.collection.objects.link(self.camera)
        sc.camera = self.camera
        self.world = bpy.data.worlds.new("scant_world")
        sc.world = self.world
        self.black = bpy.data.worlds.new("scant_black")
        for w in (self.world, self.black):
            # EEVEE re-bakes the world's reflection probe whenever the world changes (every sample):
            # at the default 1024 that costs 3 CPU seconds a 1024-px frame on software GL, at 128 nothing
            # visible (a matte ground and a sky of one colour or a blurred HDRI).
            w.probe_resolution = "128"
        self.black.node_tree.nodes["Background"].inputs["Color"].default_value = (0, 0, 0, 1)
        # The flat ID material: emission = object pass index / 255 * ID_STEP, read back exactly.
        idm = bpy.data.materials.new("scant_ids")
        nt = idm.node_tree
        nt.nodes.clear()
        info = nt.nodes.new("ShaderNodeObjectInfo")
        mul = nt.nodes.new("ShaderNodeMath")
        mul.operation = "MULTIPLY"
        mul.inputs[1].default_value = ID_STEP / 255.0
        em = nt.nodes.new("ShaderNodeEmission")
        out = nt.nodes.new("ShaderNodeOutputMaterial")
        nt.links.new(info.outputs["Object Index"], mul.inputs[0])
        nt.links.new(mul.outputs[0], em.inputs["Color"])
        nt.links.new(em.outputs[0], out.inputs["Surface"])
        if hasattr(idm, "emission_sampling"):
            idm.emission_sampling = "NONE"  # the flat colours are no lights (else every face is one)
        self.id_material = idm
        self.ground_mat = self._ground_material()
        self.image_mat = None
        self.clutter_mat = self._clutter_material()
        self._flat = {}

    # -- one sample ---------------------------------------------------------------------------------

    def _new(self, obj):
        self.scene.collection.objects.link(obj)
        self.made.append(obj)
        return obj

    def _individual(self, k: int, ind: dict):
        arm = self._new(self.rig.copy())
        arm["scant_individual"] = k  # read back by the tests: which individual this posed rig is
        mesh = self._new(self.specimen.copy())
        mesh.parent = arm
        for m in mesh.modifiers:
            if m.type == "ARMATURE":
                m.object = arm
        to_arm = self.rig.matrix_world.to_3x3().normalized().inverted()
        for b in self.meta["bones"]:
            pb = arm.pose.bones[b["name"]]
            turn = ind["pose"].get(b["name"], (0.0, 0.0))
            rest = arm.data.bones[b["name"]].matrix_local.to_3x3()
            pb.rotation_mode = "QUATERNION"
            if len(turn) == 3:
                # A gait's turn: a rotation vector (degrees) in the rest orientation of the world.
                axis = Vector(turn)
                angle = axis.length
                q_arm = Quaternion(to_arm @ axis.normalized(), math.radians(angle)) if angle > 1e-9 else Quaternion()
                pb.rotation_quaternion = (rest.inverted() @ q_arm.to_matrix() @ rest).to_quaternion()
                continue
            fwd, up = turn
            d = np.asarray(b["tail"]) - np.asarray(b["head"])
            d /= np.linalg.norm(d)
            # Anatomical axes in the rest frame: "forward" about the vertical (sign by side, so the
            # same angle moves a left and a right leg towards the head), "up" across the bone.
            fwd_axis = Vector((0, 0, -1.0 if d[1] > 1e-3 else 1.0))
            across = np.cross(d, [0, 0, 1.0])
            up_axis = Vector(across / np.linalg.norm(across)) if np.linalg.norm(across) > 1e-6 else Vector((1, 0, 0))
            # The axes are in world coordinates (the meta's bones are); the pose works in the armature's.
            fwd_axis, up_axis = to_arm @ fwd_axis, to_arm @ up_axis
            q_arm = Quaternion(up_axis, math.radians(up)) @ Quaternion(fwd_axis, math.radians(fwd))
            pb.rotation_quaternion = (rest.inverted() @ q_arm.to_matrix() @ rest).to_quaternion()
        # Place: scale and yaw about the rest centre, then down onto the ground (z = 0).
        rc = np.asarray(self.meta["rest_centre"])
        s, yaw = float(ind["scale"]), math.radians(ind["yaw_deg"])
        Rz = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
        M = np.eye(4)
        M[:3, :3] = s * Rz
        M[:3, 3] = np.array([*ind["position"], 0.0]) - s * Rz @ rc
        arm.matrix_world = _to_matrix(M) @ self.rig.matrix_world
        bpy.context.view_layer.update()
        v = self._posed(mesh)
        arm.matrix_world = Matrix.Translation((0, 0, -float(v[:, 2].min()))) @ arm.matrix_world
        # The named landmarks: copies of the prepared file's empties on this individual's bones.
        arm["scant_landmarks"] = {}
        for kp in self.meta["keypoints"]:
            if kp["end"] == "landmark":
                e = self._new(bpy.data.objects[kp["object"]].copy())
                e.parent = arm  # (bone parenting and the parent inverse come with the copy)
                e["scant_individual"] = k
                arm["scant_landmarks"][kp["name"]] = e.name
        bpy.context.view_layer.update()
        # What is rendered is the posed mesh baked into world coordinates: exactly the geometry the
        # labels' ray casts see, and nothing left for a renderer to re-evaluate between the passes.
        body = self._new(bpy.data.objects.new(f"scant_individual_{k}", self.specimen.data.copy()))
        body.data.vertices.foreach_set("co", self._posed(mesh).ravel())
        body.data.update()
        body.pass_index = k
        motion = ind.get("motion")
        if motion:
            # Walking across the shutter (open from frame 0.5 to 1.5): at the labels' place on frame 1,
            # shift_mm further along the heading by the time it closes (linear keys: steady speed).
            h = math.radians(motion["heading_deg"])
            step = Vector((math.cos(h), math.sin(h), 0.0)) * float(motion["shift_mm"])
            for frame, f in ((0, -1.0), (2, 1.0), (1, 0.0)):
                body.location = f * step
                body.keyframe_insert("location", frame=frame)
            _linear_keys(body)
        c = ind["colour"]
        body["scant_hue"], body["scant_saturation"] = 0.5 + c["hue"], c["saturation"]
        body["scant_value"], body["scant_contrast"] = c["value"], c["contrast"]
        return arm, body

    def _posed(self, obj) -> np.ndarray:
        dg = bpy.context.evaluated_depsgraph_get()
        ev = obj.evaluated_get(dg)
        me = ev.to_mesh()
        v = np.empty(len(me.vertices) * 3)
        me.vertices.foreach_get("co", v)
        ev.to_mesh_clear()
        M = np.array(obj.matrix_world)
        return v.reshape(-1, 3) @ M[:3, :3].T + M[:3, 3]

    def _tree(self, obj) -> BVHTree:
        polys = [tuple(p.vertices) for p in obj.data.polygons]
        return BVHTree.FromPolygons(self._posed(obj).tolist(), polys)

    def _camera(self, p: dict):
        c = p["camera"]
        target = np.asarray(c["target"], float)
        C = target + c["distance_mm"] * _direction(c["elevation_deg"], c["azimuth_deg"])
        R = _look_at(C, target, c["roll_deg"])
        cd = self.camera.data
        cd.lens, cd.sensor_width = c["lens_mm"], c["sensor_mm"]
        cd.clip_start, cd.clip_end = max(0.05, 0.02 * c["distance_mm"]), 100 * c["distance_mm"]
        M = np.eye(4)
        M[:3, :3] = R.T @ np.diag([1.0, -1.0, -1.0])  # OpenCV camera -> Blender's (y up, looking down -z)
        M[:3, 3] = C
        self.camera.matrix_world = _to_matrix(M)
        f = c["lens_mm"] / c["sensor_mm"] * self.W
        K = np.array([[f, 0, self.W / 2], [0, f, self.H / 2], [0, 0, 1.0]])
        return K, R, -R @ C, C

    def _flat_material(self, kind: str):
        """A flat emission for the exact passes: ``ids`` (pass index x ID_STEP / 255), ``depth`` (the
        camera-frame z, mm: OpenCV's depth) or ``normal`` (the world-space unit normal)."""
        if kind == "ids":
            return self.id_material
        if kind not in self._flat:
            m = bpy.data.materials.new(f"scant_{kind}")
            nt = m.node_tree
            nt.nodes.clear()
            em = nt.nodes.new("ShaderNodeEmission")
            out = nt.nodes.new("ShaderNodeOutputMaterial")
            if kind == "depth":
                cam = nt.nodes.new("ShaderNodeCameraData")
                nt.links.new(cam.outputs["View Z Depth"], em.inputs["Color"])
            else:
                geo = nt.nodes.new("ShaderNodeNewGeometry")
                nt.links.new(geo.outputs["Normal"], em.inputs["Color"])
            nt.links.new(em.outputs[0], out.inputs["Surface"])
            if hasattr(m, "emission_sampling"):
                m.emission_sampling = "NONE"
            self._flat[kind] = m
        return self._flat[kind]

    def _render(self, path: Path, mode: str = "colour"):
        """Render the picture (``colour``) or a flat pass (``ids``, ``depth``, ``normal``) to ``path``."""
        sc = self.scene
        cd = self.camera.data
        fmt = sc.render.image_settings
        dof = cd.dof.use_dof
        if mode != "colour":
            sc.render.engine = "CYCLES"
            sc.cycles.samples = 1
            sc.cycles.filter_width = 0.01  # one sample at the pixel centre: exact geometry, no blending
            sc.view_settings.view_transform = "Raw"
            sc.view_layers[0].material_override = self._flat_material(mode)
            sc.world = self.black
            cd.dof.use_dof = False
            blur, sc.render.use_motion_blur = sc.render.use_motion_blur, False
            if mode == "ids":
                fmt.file_format, fmt.color_mode, fmt.color_depth = "PNG", "BW", "8"
            else:  # float values: a 32-bit EXR (linear, no view transform)
                fmt.file_format = "OPEN_EXR"
                fmt.color_mode, fmt.color_depth = ("BW", "32") if mode == "depth" else ("RGB", "16")
                fmt.exr_codec = "ZIP"
        else:
            eng = self.job.get("engine", "cycles")
            sc.render.engine = "BLENDER_EEVEE" if eng == "eevee" else "CYCLES"
            sc.cycles.samples = int(self.job.get("samples", 16))
            sc.cycles.filter_width = 1.5
            sc.view_settings.view_transform = "Standard"
            sc.view_layers[0].material_override = None
            sc.world = self.world
            fmt.file_format, fmt.color_mode, fmt.color_depth = "PNG", "RGB", "8"
        sc.render.filepath = str(path)
        bpy.ops.render.render(write_still=True)
        cd.dof.use_dof = dof
        if mode != "colour":
            sc.render.use_motion_blur = blur

    def sample(self, item: dict, out: Path) -> dict:
        t0, cpu0 = time.perf_counter(), time.process_time()
        self.made = []
        params = merge_override(draw_sample(item["seed"], self.meta, self.job.get("options")), item.get("override"))
        L = float(self.meta["length_mm"])
        n = len(params["individuals"])
        if n > MAX_INSTANCES:
            raise WorkerError(f"sample {item['name']}: {n} individuals, at most {MAX_INSTANCES} fit the ID pass")
        inds = [self._individual(k + 1, ind) for k, ind in enumerate(params["individuals"])]
        clutter = self._clutter(params)
        self._background(params, L)
        centre = np.array([*np.mean([i["position"] for i in params["individuals"]], axis=0), 0.0])
        self._lights(params, centre)
        K, R, t, C = self._camera(params)
        c = params["camera"]
        cd = self.camera.data
        cd.dof.use_dof = c.get("dof_fstop") is not None
        if cd.dof.use_dof:
            cd.dof.aperture_fstop = c["dof_fstop"]
            cd.dof.focus_distance = float(np.linalg.norm(np.asarray(c["target"]) - C))
        shake = params.get("motion_blur")
        moving = any(ind.get("motion") for ind in params["individuals"])
        self.scene.render.use_motion_blur = False
        if shake:
            # Keyframes at frames 0, 1, 2 with the camera at the labels' pose on frame 1: the shutter
            # (one frame, open from 0.5 to 1.5) sees the camera move shift_mm, centred on that pose.
            a = math.radians(shake["angle_deg"])
            step = (R.T @ np.array([math.cos(a), math.sin(a), 0.0])) * shake["shift_mm"]
            for frame, k in ((0, -1.0), (2, 1.0), (1, 0.0)):
                self.camera.location = Vector(C + k * step)
                self.camera.keyframe_insert("location", frame=frame)
            _linear_keys(self.camera)
        if shake or moving:
            self.scene.frame_set(1)
            self.scene.render.use_motion_blur = True
            self.scene.render.motion_blur_shutter = 1.0
        bpy.context.view_layer.update()
        name = item["name"]
        fmt = self.job.get("image_format", "jpg")
        tmp = out / f".{name}.render.png"
        timing = {"scene": time.perf_counter() - t0}
        self._render(tmp, "colour")
        timing["render"] = time.perf_counter() - t0 - sum(timing.values())
        img = cv2.imread(str(tmp), cv2.IMREAD_COLOR)
        rng = np.random.default_rng([int(item["seed"]), 1])
        noisy = img.astype(np.float32) + rng.normal(0.0, params["noise_sigma"], img.shape).astype(np.float32)
        img = np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
        image_path = out / f"{name}.{fmt}"
        flags = [cv2.IMWRITE_JPEG_QUALITY, int(self.job.get("jpeg_quality", 90))] if fmt == "jpg" else \
            [cv2.IMWRITE_PNG_COMPRESSION, 9]
        cv2.imwrite(str(out / f".{name}.partial.{fmt}"), img, flags)
        os.replace(out / f".{name}.partial.{fmt}", image_path)
        timing["noise"] = time.perf_counter() - t0 - sum(timing.values())
        self._render(tmp, "ids")
        timing["ids"] = time.perf_counter() - t0 - sum(timing.values())
        grey = cv2.imread(str(tmp), cv2.IMREAD_GRAYSCALE).astype(np.int32)
        ids = np.rint(grey / ID_STEP).astype(np.uint8)
        if not np.array_equal(ids.astype(np.int32) * ID_STEP, grey):
            raise WorkerError(f"sample {name}: the ID render has levels between instance IDs (colour management "
                              "changed the flat colours)")
        tmp.unlink()
        cv2.imwrite(str(out / f".{name}_ids.partial.png"), ids, [cv2.IMWRITE_PNG_COMPRESSION, 9])
        os.replace(out / f".{name}_ids.partial.png", out / f"{name}_ids.png")
        passes = {}
        for kind in self.job.get("passes", []):
            if kind not in ("depth", "normal"):
                raise WorkerError(f"pass {kind!r} unknown (depth, normal)")
            passes[kind] = f"{name}_{kind}.exr"
            self._render(out / f".{name}_{kind}.partial.exr", kind)
            os.replace(out / f".{name}_{kind}.partial.exr", out / passes[kind])
        if passes:
            timing["passes"] = time.perf_counter() - t0 - sum(timing.values())
        instances = self._labels(inds, clutter, K, R, t, C, L)
        timing["labels"] = time.perf_counter() - t0 - sum(timing.values())
        if item.get("keep_blend"):
            bpy.ops.wm.save_as_mainfile(filepath=str(out / f"{name}.blend"), copy=True, compress=True)
        record = {"name": name, "seed": int(item["seed"]), "digest": item.get("digest"), "width": self.W,
                  "height": self.H, "image": image_path.name, "ids": f"{name}_ids.png", "passes": passes,
                  "category": self.meta["name"], "keypoint_names": [k["name"] for k in self.meta["keypoints"]],
                  "camera": {"K": K.tolist(), "R": R.tolist(), "t": t.tolist()}, "instances": instances,
                  "params": params, "engine": self.job.get("engine", "cycles"),
                  "seconds": round(time.perf_counter() - t0, 3),
                  "cpu_seconds": round(time.process_time() - cpu0, 3),  # all of this process's threads (GL's too)
                  "timing": {k: round(v, 3) for k, v in timing.items()}}
        self.camera.animation_data_clear()
        for obj in self.made:
            bpy.data.objects.remove(obj)
        for coll in (bpy.data.meshes, bpy.data.lights, bpy.data.armatures, bpy.data.actions):
            for block in list(coll):
                if block.users == 0:
                    coll.remove(block)
        part = out / f".{name}.partial.json"
        part.write_text(json.dumps(record, indent=1))
        os.replace(part, out / f"{name}.json")  # the done record: written last
        return record

    def _labels(self, inds, clutter, K, R, t, C, L):
        trees = [self._tree(mesh) for _, mesh in inds] + [self._tree(o) for o in clutter]
        owner = list(range(1, len(inds) + 1)) + [0] * len(clutter)
        bone_index = {n: i for i, n in enumerate(self.bone_names)}
        out = []
        for k, (arm, mesh) in enumerate(inds, 1):
            M = np.array(arm.matrix_world)
            scale = float(np.cbrt(abs(np.linalg.det(M[:3, :3]))))
            pts, flags = [], []
            for kp in self.meta["keypoints"]:
                if kp["end"] == "landmark":  # where Blender's bone parenting carried the empty
                    p = np.array(bpy.data.objects[arm["scant_landmarks"][kp["name"]]].matrix_world.translation)
                else:
                    pb = arm.pose.bones[kp["bone"]]
                    local = pb.head if kp["end"] == "head" else pb.tail
                    p = M[:3, :3] @ np.array(local) + M[:3, 3]
                pts.append(p)
                pc = R @ p + t
                uv = (K @ pc)[:2] / pc[2] if pc[2] > 0 else np.array([np.nan, np.nan])
                if not (pc[2] > 0 and 0 <= uv[0] <= self.W and 0 <= uv[1] <= self.H):
                    flags.append(0)
                    continue
                d = p - C
                dist = float(np.linalg.norm(d))
                hit = None
                for tree, who in zip(trees, owner):
                    loc, _, face, h = tree.ray_cast(Vector(C), Vector(d / dist), dist)
                    if loc is not None and (hit is None or h < hit[0]):
                        hit = (h, who, face)
                joint = {bone_index[b] for b in self.meta["joint_bones"][kp["name"]]}
                if kp["end"] == "landmark":
                    # On the surface: seen where the first surface is this individual's, at the landmark
                    # (within 2 % of a body length: the skinned surface near a joint bends a little off it).
                    seen = hit is None or (hit[1] == k and dist - hit[0] <= 0.02 * L * scale)
                else:
                    # Seen: nothing in front, or the first surface is this individual's at a bone meeting
                    # there, within a tenth of a body length (the cuticle over the joint).
                    seen = hit is None or (hit[1] == k and int(self.face_bone[hit[2]]) in joint
                                           and dist - hit[0] <= 0.1 * L * scale)
                flags.append(2 if seen else 1)
            pts = np.array(pts)
            pc = pts @ R.T + t
            uv = (pc / pc[:, 2:3]) @ K[:2].T
            out.append({"id": k, "keypoints": uv.tolist(), "visibility": flags, "keypoints_3d": pts.tolist(),
                        "scale": scale})
        return out


def render(job: dict) -> None:
    out = Path(job["out"])
    out.mkdir(parents=True, exist_ok=True)
    r = Renderer(job)
    for item in job["items"]:
        rec = r.sample(item, out)
        print(json.dumps({"name": rec["name"], "seconds": rec["seconds"], "timing": rec["timing"]}), flush=True)


def main(argv):
    if len(argv) != 3 or argv[1] not in ("prepare", "render"):
        print("usage: synth_render.py prepare|render JOB.json", file=sys.stderr)
        return 2
    job = json.loads(Path(argv[2]).read_text())
    try:
        (prepare if argv[1] == "prepare" else render)(job)
    except WorkerError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
