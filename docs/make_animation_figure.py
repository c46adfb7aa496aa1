"""Make docs/img/animation-tripod.jpg: the demo's model walking in a tripod gait, and the gait's diagram.

    .venv/bin/scant demo --out demo_project          # a reconstructed synthetic scan
    .venv/bin/python docs/make_animation_figure.py demo_project

The top row is six frames across one gait cycle, rendered with Cycles by the
add-on's animation functions (the model rigged on its true joints, the gait
from ``scant_core.kinematics.walk``); the bottom is the gait diagram the walk
was planned with: a bar for each foot while it is on the ground, and the
height the posed rig's foot actually has (black line) under it.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import bpy  # first: see platform-notes (pymeshlab before bpy breaks bpy)
import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from blender_addon.postprocess import animate, mesh, rig, scene  # noqa: E402
from scant_core import kinematics as kin  # noqa: E402

OUT = ROOT / "docs" / "img" / "animation-tripod.jpg"
FPS, PICKS = 24.0, (0, 4, 8, 12, 16, 20)


def label(img: np.ndarray, text: str) -> np.ndarray:
    img = img.copy()
    cv2.rectangle(img, (0, 0), (img.shape[1], 22), (255, 255, 255), -1)
    cv2.putText(img, text, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def gait_diagram(g, sk, width: int, row: int = 26) -> np.ndarray:
    n = len(g.stance)
    legs = [sk.names[lg.bones[0]].removeprefix("leg_").removesuffix("_femur").replace("_", " ") for lg in g.legs]
    img = np.full((row * len(legs) + 30, width, 3), 255, np.uint8)
    x0, x1 = 120, width - 10
    xs = np.linspace(x0, x1, n)
    _, _, T = sk.pose(g.motion.angles, g.motion.location)
    for k, name in enumerate(legs):
        y = 8 + k * row
        cv2.putText(img, name, (6, y + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
        for f in range(n - 1):
            if g.stance[f, k]:
                cv2.rectangle(img, (int(xs[f]), y + 2), (int(xs[f + 1]), y + row - 4), (120, 170, 230), -1)
        h = T[:, g.legs[k].bones[-1], 2] - g.ground_z
        pts = np.c_[xs, y + row - 4 - h / max(1e-9, h.max()) * (row - 8)].astype(np.int32)
        cv2.polylines(img, [pts], False, (0, 0, 0), 1, cv2.LINE_AA)
    for f in PICKS:
        cv2.line(img, (int(xs[f]), 4), (int(xs[f]), img.shape[0] - 24), (0, 0, 200), 1)
    cv2.putText(img, f"frames 0..{n - 1} at {FPS:g} fps: bars = foot down (duty 0.5), line = foot height; red = frames "
                "above", (x0, img.shape[0] - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def main(project: Path) -> None:
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene.use_millimetres(bpy.context.scene)
    obj = scene.import_model(project)
    try:
        mesh.remove_pin(obj)
    except mesh.PostprocessError:
        pass
    arm, _ = rig.rig_specimen(obj, project=project, use_ground_truth=True)
    sk = animate.skeleton_from_armature(arm)
    g = kin.walk(sk, "tripod", fps=FPS, cycles=1.0)
    animate.keyframe_motion(arm, g.motion)
    extent = float(np.ptp(np.vstack([sk.heads, sk.tails]), axis=0).max())
    sc = bpy.context.scene
    sc.render.resolution_x, sc.render.resolution_y = 360, 270
    path = animate.body_path(sk, g.motion)
    animate.setup_camera(path, extent * 0.9, "follow", azimuth_deg=75, elevation_deg=38)
    animate.studio_look(g.ground_z, extent)
    tiles = []
    with tempfile.TemporaryDirectory() as tmp:
        for f in PICKS:
            sc.frame_start = sc.frame_end = 1 + f
            (png,) = animate.render_frames(Path(tmp) / str(f), 360, 270, "cycles", samples=24)
            down = int(g.stance[f].sum())
            tiles.append(label(cv2.imread(str(png)), f"frame {f}: {down} feet down"))
    strip = np.hstack(tiles)
    fig = np.vstack([strip, gait_diagram(g, sk, strip.shape[1])])
    OUT.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(OUT), fig, [cv2.IMWRITE_JPEG_QUALITY, 85])
    print(OUT, fig.shape)


if __name__ == "__main__":
    main(Path(sys.argv[1] if len(sys.argv) > 1 else "demo_project"))
