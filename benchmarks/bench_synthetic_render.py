"""Benchmark: the synthetic scanner against Blender Cycles rendering the same captures.

Renders a 24-view x 10-slice scan at 1024 x 768 with scant's renderer (Embree
ray casting + layered thin-lens depth of field, 2 worker processes, files
written), then renders a few of the same captures with Cycles on the CPU
(bpy, thin-lens camera with the same aperture, focus and field of view, the
same mesh, a procedural noise texture) in a subprocess, and prints both with
their ratio. The target from the foundation issue: the whole scan in under 60 s.

    .venv/bin/python benchmarks/bench_synthetic_render.py
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from scant_core.config import ScanConfig  # noqa: E402
from scant_core.synthetic import SyntheticCamera  # noqa: E402
from scant_core.synthetic.scan import render_synthetic_scan  # noqa: E402

CYCLES_SCRIPT = r"""
import json, sys, time
import numpy as np
import bpy
job = json.loads(sys.argv[1])
d = np.load(job["mesh"])
bpy.ops.wm.read_factory_settings(use_empty=True)
scene = bpy.context.scene
mesh = bpy.data.meshes.new("specimen")
mesh.from_pydata(d["v"].tolist(), [], d["f"].tolist())
mesh.shade_smooth()
obj = bpy.data.objects.new("specimen", mesh)
scene.collection.objects.link(obj)
mat = bpy.data.materials.new("cuticle")
mat.use_nodes = True
nt = mat.node_tree
bsdf = nt.nodes["Principled BSDF"]
noise = nt.nodes.new("ShaderNodeTexNoise")
noise.inputs["Scale"].default_value = 8.0
ramp = nt.nodes.new("ShaderNodeValToRGB")
ramp.color_ramp.elements[0].color = (0.05, 0.02, 0.01, 1)
ramp.color_ramp.elements[1].color = (0.45, 0.25, 0.1, 1)
nt.links.new(noise.outputs["Fac"], ramp.inputs["Fac"])
nt.links.new(ramp.outputs["Color"], bsdf.inputs["Base Color"])
obj.data.materials.append(mat)
world = bpy.data.worlds.new("dome")
world.use_nodes = True
world.node_tree.nodes["Background"].inputs["Color"].default_value = (0.8, 0.8, 0.8, 1)
scene.world = world
cam_data = bpy.data.cameras.new("cam")
cam_data.sensor_fit = "HORIZONTAL"
cam_data.sensor_width = job["sensor_width"]
cam_data.lens = job["lens"]
cam_data.clip_start = 1.0
cam_data.clip_end = 1000.0
cam_data.dof.use_dof = True
cam_data.dof.aperture_fstop = job["fstop"]
cam_data.dof.focus_distance = job["focus"]
cam = bpy.data.objects.new("cam", cam_data)
scene.collection.objects.link(cam)
scene.camera = cam
r = scene.render
r.engine = "CYCLES"
scene.cycles.device = "CPU"
scene.cycles.samples = job["samples"]
scene.cycles.use_denoising = False
r.threads_mode = "FIXED"
r.threads = job["threads"]
r.resolution_x, r.resolution_y, r.resolution_percentage = job["width"], job["height"], 100
r.image_settings.file_format = "PNG"
scene.view_settings.view_transform = "Standard"
times = []
for i, pose in enumerate(job["poses"]):
    # OpenCV camera (x right, y down, z forward) -> Blender camera (y up, looking down -z).
    R = np.array(pose["R"]); C = np.array(pose["C"])
    flip = np.diag([1.0, -1.0, -1.0])
    M = np.eye(4); M[:3, :3] = R.T @ flip; M[:3, 3] = C
    from mathutils import Matrix
    cam.matrix_world = Matrix([list(map(float, row)) for row in M])
    r.filepath = job["out"] + f"/cycles_{i}.png"
    t = time.perf_counter()
    bpy.ops.render.render(write_still=True)
    times.append(time.perf_counter() - t)
print(json.dumps({"times": times}))
"""


def bench_config(views_x: int, views_y: int, slices: int, width: int, height: int) -> ScanConfig:
    cfg = ScanConfig(project_name="bench")
    cfg.camera.width_px, cfg.camera.height_px = width, height
    cfg.camera.sensor_height_mm = cfg.camera.sensor_width_mm * height / width
    cfg.camera.gamma = 0.6
    cfg.camera.exposure_us = 30000.0
    x_step = 60.0 / max(views_x - 1, 1)
    cfg.scan.x = {"min_deg": -30.0, "max_deg": -30.0 + x_step * (views_x - 1), "step_deg": x_step}
    cfg.scan.y = {"min_deg": 0.0, "max_deg": 360.0, "step_deg": 360.0 / views_y}
    cfg.scan.z = {"min_mm": -62.0, "max_mm": -38.0, "step_mm": 24.0 / (slices - 1)}
    return ScanConfig.model_validate(cfg.model_dump())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views-x", type=int, default=3)
    ap.add_argument("--views-y", type=int, default=8)
    ap.add_argument("--slices", type=int, default=10)
    ap.add_argument("--width", type=int, default=1024)
    ap.add_argument("--height", type=int, default=768)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--cycles-captures", type=int, default=2)
    ap.add_argument("--cycles-samples", type=int, default=16)
    ap.add_argument("--json", help="also write the results here")
    ap.add_argument("--keep", help="copy the first capture of each renderer into this folder")
    args = ap.parse_args()
    console = Console()
    cfg = bench_config(args.views_x, args.views_y, args.slices, args.width, args.height)
    n = len(cfg.views()) * len(cfg.slices())

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        render_synthetic_scan(cfg, Path(tmp) / "scan", workers=args.workers)
        ours = time.perf_counter() - t0

        sc = SyntheticCamera(cfg)
        mesh = Path(tmp) / "mesh.npz"
        np.savez(mesh, v=sc.specimen.vertices, f=sc.specimen.faces)
        poses = []
        z_mid = cfg.slices()[len(cfg.slices()) // 2]
        for x, y in cfg.views()[: args.cycles_captures]:
            cam = sc.camera(x, y, z_mid)
            poses.append({"R": cam.R.tolist(), "C": cam.center.tolist()})
        job = {
            "mesh": str(mesh), "out": tmp, "poses": poses, "samples": args.cycles_samples, "threads": args.workers,
            "width": args.width, "height": args.height, "sensor_width": cfg.camera.sensor_width_mm,
            # Blender's thin-lens camera: lens = the pinhole-equivalent image distance,
            # f-stop such that the aperture diameter is f / N of the real lens.
            "lens": cfg.camera.image_distance_mm,
            "fstop": cfg.camera.image_distance_mm / (cfg.camera.focal_length_mm / cfg.camera.aperture_f),
            "focus": cfg.camera.focus_distance_mm,
        }
        run = subprocess.run([sys.executable, "-c", CYCLES_SCRIPT, json.dumps(job)], capture_output=True, text=True,
                             env={**os.environ, "PYTHONWARNINGS": "ignore"})
        if run.returncode != 0:
            console.print(run.stderr[-2000:])
            return 1
        cycles = json.loads(run.stdout.strip().splitlines()[-1])["times"]
        if args.keep:
            import shutil

            keep = Path(args.keep)
            keep.mkdir(parents=True, exist_ok=True)
            x, y = cfg.views()[0]
            from scant_core.project import slice_name, view_name

            shutil.copy(Path(tmp) / "scan" / "raw" / view_name(x, y) / f"{slice_name(z_mid)}.tif", keep / "scant.tif")
            shutil.copy(Path(tmp) / "cycles_0.png", keep / "cycles.png")

    per_ours = ours / n
    per_cycles = float(np.mean(cycles))
    t = Table(title=f"synthetic scan: {len(cfg.views())} views x {len(cfg.slices())} slices at "
                    f"{args.width} x {args.height}, {args.workers} workers")
    t.add_column("renderer")
    t.add_column("captures", justify="right")
    t.add_column("s / capture", justify="right")
    t.add_column("whole scan (s)", justify="right")
    t.add_row("scant (Embree + layered thin-lens DoF, files written)", str(n), f"{per_ours:.3f}", f"{ours:.1f}")
    t.add_row(f"Blender Cycles CPU, {args.cycles_samples} samples, DoF (anchor)", str(len(cycles)),
              f"{per_cycles:.3f}", f"{per_cycles * n:.1f} (extrapolated)")
    t.add_row("ratio (Cycles / scant)", "", f"{per_cycles / per_ours:.1f}x", "")
    console.print(t)
    console.print(f"target: whole scan under 60 s -> {'met' if ours < 60 else 'NOT met'} ({ours:.1f} s)")
    if args.json:
        Path(args.json).write_text(json.dumps({"ours_s": ours, "captures": n, "cycles_s_per_capture": per_cycles,
                                               "cycles_samples": args.cycles_samples}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
