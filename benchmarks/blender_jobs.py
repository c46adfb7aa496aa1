"""Benchmark: how long Blender's main thread is held by Remove Pin and Render Inspection, run blocking
(``execute``, as before issue 20) and as the modal jobs the panels start (``invoke``); and the bmesh
pin cut that Remove Pin made on the main thread before it cut the arrays on its worker; Measure
(area, volume, the CSV's rows) blocking and as a job.

A ball with a pin through it (icosphere, ``--subdivisions``) and a scan camera; the main thread's
longest stall is the longest gap between two turns of a loop that, like Blender's event loop with
the operator's 0.25 s timer, polls the job and sleeps 10 ms.

    .venv/bin/python benchmarks/blender_jobs.py [--subdivisions 5] [--size 25] [--samples 8]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import bpy  # noqa: F401  (first: platform notes)

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import trimesh  # noqa: E402


def pinned_ball(subdivisions: int):
    ball = trimesh.creation.icosphere(subdivisions=subdivisions, radius=3.0)
    pin = trimesh.creation.cylinder(radius=0.25, height=16.0, sections=32)
    pin.apply_translation((0.0, 0.0, 2.0))
    solid = trimesh.boolean.union([ball, pin])
    me = bpy.data.meshes.new("specimen")
    me.from_pydata(solid.vertices.tolist(), [], solid.faces.tolist())
    obj = bpy.data.objects.new("specimen", me)
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    return obj


def longest_stall(job) -> tuple[float, float]:
    """(total seconds, longest main-thread gap) while polling ``job`` as a modal operator's timer does."""
    t0 = last = time.monotonic()
    worst = 0.0
    job.start()
    while job.poll():
        time.sleep(0.01)
        now = time.monotonic()
        worst, last = max(worst, now - last), now
    t1 = time.monotonic()
    job.finish(bpy.context)
    worst = max(worst, time.monotonic() - t1)  # applying the result runs on the main thread too
    return time.monotonic() - t0, worst


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--subdivisions", type=int, default=5)
    ap.add_argument("--size", type=int, default=25, help="render size, percent of 640 x 480")
    ap.add_argument("--samples", type=int, default=8)
    a = ap.parse_args()
    import blender_addon
    from blender_addon.operators.postprocess import inspection_render_job, pin_removal_job

    bpy.ops.wm.read_factory_settings(use_empty=True)
    blender_addon.register()
    obj = pinned_ball(a.subdivisions)
    n = len(obj.data.vertices)
    t = time.monotonic()
    bpy.ops.scant.remove_pin()
    blocking = time.monotonic() - t
    bpy.data.objects.remove(obj)
    obj = pinned_ball(a.subdivisions)
    t = time.monotonic()
    job = pin_removal_job(obj, 0.75, "fill")  # reads the mesh's arrays: main thread too
    read = time.monotonic() - t
    total, stall = longest_stall(job)
    print(f"remove pin ({n} vertices): blocking {blocking:.2f} s; as a job {total + read:.2f} s, "
          f"longest main-thread stall {max(stall, read) * 1000:.0f} ms (reading the mesh {read * 1000:.0f} ms)")
    # The bmesh cut the job made on the main thread before (mesh.cut_pin, kept for shape-key meshes).
    from blender_addon.postprocess import mesh as pm
    from scant_core.postprocess.pin import find_pin

    bpy.data.objects.remove(obj)
    obj = pinned_ball(a.subdivisions)
    pin = find_pin(*pm.mesh_arrays(obj))
    t = time.monotonic()
    pm.cut_pin(obj, pin, "fill")
    print(f"  the bmesh cut on the main thread instead (as before): {time.monotonic() - t:.2f} s")

    from blender_addon.operators.postprocess import measure_job
    from blender_addon.postprocess.scene import use_millimetres

    use_millimetres(bpy.context.scene)
    s = bpy.context.scene.scant
    s.project_dir, s.project_name = tempfile.mkdtemp(), "ball"  # Measure writes its rows there
    bpy.context.view_layer.objects.active = obj
    t = time.monotonic()
    bpy.ops.scant.measure()
    blocking = time.monotonic() - t
    t = time.monotonic()
    job = measure_job(bpy.context, "distance")  # reads the posed mesh, groups, selection: main thread
    read = time.monotonic() - t
    total, stall = longest_stall(job)
    print(f"measure ({len(obj.data.vertices)} vertices): blocking {blocking:.2f} s; as a job {total + read:.2f} s, "
          f"longest main-thread stall {max(stall, read) * 1000:.0f} ms (reading the mesh {read * 1000:.0f} ms)")
    s.project_dir = ""

    cam = bpy.data.objects.new("cam v1", bpy.data.cameras.new("cam v1"))
    bpy.context.scene.collection.objects.link(cam)
    cam.location, cam.rotation_euler = (0.0, -40.0, 0.0), (np.pi / 2, 0.0, 0.0)
    cam["scant_view"] = "v1"
    bpy.context.scene.scant.view = "v1"
    r = bpy.context.scene.render
    r.resolution_x, r.resolution_y = 640, 480
    out = Path(tempfile.mkdtemp()) / "inspect.png"
    t = time.monotonic()
    bpy.ops.scant.render_inspection(samples=a.samples, percentage=a.size, filepath=str(out))
    blocking = time.monotonic() - t
    total, stall = longest_stall(inspection_render_job("v1", out, a.samples, a.size))
    print(f"render inspection ({640 * a.size // 100} x {480 * a.size // 100}, {a.samples} samples): blocking "
          f"{blocking:.2f} s; in a child Blender {total:.2f} s, longest main-thread stall {stall * 1000:.0f} ms")
    blender_addon.unregister()
    return 0


if __name__ == "__main__":
    sys.exit(main())
