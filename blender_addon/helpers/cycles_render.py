"""Render a mesh with Cycles from OpenCV-convention cameras: the independent reference renderer.

Run in a separate process (``python cycles_render.py JOB.json``) so that the
caller never loads bpy. The job names a mesh (``.npz`` with ``v`` and ``f``),
the camera intrinsics as a Blender lens, and a list of poses (``R`` world to
camera, ``C`` centre). Options: ``dof`` (thin lens with ``fstop`` and
``focus``), ``texture`` (a procedural noise cuticle), ``transparent`` film
(alpha = coverage), ``samples``, ``threads``. Prints one JSON line with the
render times.
"""

import json
import sys
import time

import bpy
import numpy as np
from mathutils import Matrix


def build_scene(job):
    d = np.load(job["mesh"])
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    mesh = bpy.data.meshes.new("specimen")
    mesh.from_pydata(d["v"].tolist(), [], d["f"].tolist())
    obj = bpy.data.objects.new("specimen", mesh)
    scene.collection.objects.link(obj)
    if job.get("texture"):
        mesh.shade_smooth()
        mat = bpy.data.materials.new("cuticle")
        mat.use_nodes = True
        nt = mat.node_tree
        noise = nt.nodes.new("ShaderNodeTexNoise")
        noise.inputs["Scale"].default_value = 8.0
        ramp = nt.nodes.new("ShaderNodeValToRGB")
        ramp.color_ramp.elements[0].color = (0.05, 0.02, 0.01, 1)
        ramp.color_ramp.elements[1].color = (0.45, 0.25, 0.1, 1)
        nt.links.new(noise.outputs["Fac"], ramp.inputs["Fac"])
        nt.links.new(ramp.outputs["Color"], nt.nodes["Principled BSDF"].inputs["Base Color"])
        obj.data.materials.append(mat)
        world = bpy.data.worlds.new("dome")
        world.use_nodes = True
        world.node_tree.nodes["Background"].inputs["Color"].default_value = (0.8, 0.8, 0.8, 1)
        scene.world = world
    cam_data = bpy.data.cameras.new("cam")
    cam_data.sensor_fit = "HORIZONTAL"
    cam_data.sensor_width = job["sensor_width"]
    cam_data.lens = job["lens"]
    cam_data.clip_start, cam_data.clip_end = 1.0, 1000.0
    if job.get("dof"):
        cam_data.dof.use_dof = True
        cam_data.dof.aperture_fstop = job["fstop"]
        cam_data.dof.focus_distance = job["focus"]
    cam = bpy.data.objects.new("cam", cam_data)
    scene.collection.objects.link(cam)
    scene.camera = cam
    r = scene.render
    r.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = job.get("samples", 16)
    scene.cycles.use_denoising = False
    if job.get("threads"):
        r.threads_mode = "FIXED"
        r.threads = job["threads"]
    r.film_transparent = bool(job.get("transparent"))
    r.resolution_x, r.resolution_y, r.resolution_percentage = job["width"], job["height"], 100
    r.image_settings.file_format = "PNG"
    r.image_settings.color_mode = "RGBA" if job.get("transparent") else "RGB"
    scene.view_settings.view_transform = "Standard"
    return scene, cam


def main(path):
    job = json.loads(open(path).read())
    scene, cam = build_scene(job)
    times = []
    for i, pose in enumerate(job["poses"]):
        # OpenCV camera (x right, y down, z forward) -> Blender camera (y up, looking down -z).
        R, C = np.array(pose["R"]), np.array(pose["C"])
        M = np.eye(4)
        M[:3, :3] = R.T @ np.diag([1.0, -1.0, -1.0])
        M[:3, 3] = C
        cam.matrix_world = Matrix([list(map(float, row)) for row in M])
        scene.render.filepath = f"{job['out']}/cycles_{i}.png"
        t = time.perf_counter()
        bpy.ops.render.render(write_still=True)
        times.append(time.perf_counter() - t)
    print(json.dumps({"times": times}))


if __name__ == "__main__":
    main(sys.argv[1])
