"""An independent renderer (Blender Cycles) sees the specimen where our ground-truth camera says.

The cameras file is what every later stage (poses, reconstruction) trusts, so
its convention is checked against Blender's camera model, not against our
own projection code.
"""

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from scant_core.config import ScanConfig
from scant_core.synthetic import SyntheticCamera

CYCLES = r"""
import json, sys
import numpy as np
import bpy
from mathutils import Matrix
job = json.loads(sys.argv[1])
d = np.load(job["mesh"])
bpy.ops.wm.read_factory_settings(use_empty=True)
scene = bpy.context.scene
mesh = bpy.data.meshes.new("specimen")
mesh.from_pydata(d["v"].tolist(), [], d["f"].tolist())
obj = bpy.data.objects.new("specimen", mesh)
scene.collection.objects.link(obj)
cam_data = bpy.data.cameras.new("cam")
cam_data.sensor_fit = "HORIZONTAL"
cam_data.sensor_width = job["sensor_width"]
cam_data.lens = job["lens"]
cam_data.clip_start, cam_data.clip_end = 1.0, 1000.0
cam = bpy.data.objects.new("cam", cam_data)
scene.collection.objects.link(cam)
scene.camera = cam
R, C = np.array(job["R"]), np.array(job["C"])
M = np.eye(4); M[:3, :3] = R.T @ np.diag([1.0, -1.0, -1.0]); M[:3, 3] = C
cam.matrix_world = Matrix([list(map(float, r)) for r in M])
r = scene.render
r.engine = "CYCLES"
scene.cycles.samples = 16
scene.cycles.use_denoising = False
r.film_transparent = True
r.resolution_x, r.resolution_y, r.resolution_percentage = job["width"], job["height"], 100
r.image_settings.file_format = "PNG"
r.image_settings.color_mode = "RGBA"
r.filepath = job["out"]
bpy.ops.render.render(write_still=True)
"""


@pytest.mark.parametrize("view", [(0.0, 0.0), (30.0, 120.0), (-30.0, 250.0)])
def test_cycles_silhouette_matches_ground_truth_mask(tmp_path, view):
    cfg = ScanConfig()
    cfg.camera.width_px, cfg.camera.height_px = 320, 240
    sc = SyntheticCamera(cfg)
    x, y = view
    z = cfg.slices()[3]
    cam = sc.camera(x, y, z)
    np.savez(tmp_path / "mesh.npz", v=sc.specimen.vertices, f=sc.specimen.faces)
    job = {"mesh": str(tmp_path / "mesh.npz"), "out": str(tmp_path / "cycles.png"), "width": 320, "height": 240,
           "sensor_width": cfg.camera.sensor_width_mm, "lens": cfg.camera.image_distance_mm,
           "R": cam.R.tolist(), "C": cam.center.tolist()}
    run = subprocess.run([sys.executable, "-c", CYCLES, json.dumps(job)], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    alpha = cv2.imread(str(tmp_path / "cycles.png"), cv2.IMREAD_UNCHANGED)[:, :, 3]
    theirs = alpha >= 128
    ours = sc.trace(cam).mask
    iou = (theirs & ours).sum() / (theirs | ours).sum()
    assert iou > 0.97, f"IoU with Cycles {iou:.3f}"
    # Same place, not just same area: centroids agree well inside half a pixel
    # (a half-pixel convention slip would show as 0.5).
    c_ours = np.argwhere(ours).mean(0)
    c_theirs = np.argwhere(theirs).mean(0)
    assert np.abs(c_ours - c_theirs).max() < 0.35
