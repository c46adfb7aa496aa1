"""Make docs/img/blender-turntable.jpg: four frames of a rigged specimen's turntable, with the add-on's functions.

    .venv/bin/python docs/make_turntable_figure.py

The synthetic arthropod (seed 3) rigged on its true joints, a hind knee bent 40°, turned by its
armature in front of a new turntable camera under the scanner's dome, 4 frames (0°, 90°, 180°, 270°)
rendered with Cycles on the CPU.
"""

from __future__ import annotations

import json
import math
import sys
import tempfile
from pathlib import Path

import bpy  # first: see platform-notes (pymeshlab before bpy breaks bpy)
import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import blender_addon  # noqa: E402
from blender_addon.postprocess import animate, rig  # noqa: E402
from scant_core.meshio import write_labelled_ply  # noqa: E402
from scant_core.synthetic.specimen import make_arthropod  # noqa: E402

OUT = ROOT / "docs" / "img" / "blender-turntable.jpg"


def main() -> Path:
    tmp = Path(tempfile.mkdtemp(prefix="scant-turntable-fig-"))
    bpy.ops.wm.read_factory_settings(use_empty=True)
    blender_addon.register()
    sp = make_arthropod(seed=3)
    body = sp.solid(exclude=("pin",))
    project = tmp / "p"
    write_labelled_ply(project / "ground_truth" / "specimen.ply", sp.vertices, sp.faces, sp.labels, sp.label_names)
    (project / "ground_truth" / "specimen.json").write_text(json.dumps({"labels": sp.label_names, **sp.info}))
    me = bpy.data.meshes.new("body")
    me.from_pydata(np.asarray(body.vertices).tolist(), [], np.asarray(body.faces).tolist())
    obj = bpy.data.objects.new("body", me)
    bpy.context.scene.collection.objects.link(obj)
    arm, _ = rig.rig_specimen(obj, project=project, use_ground_truth=True)
    pb = arm.pose.bones["leg_hind_left_tibia"]
    pb.rotation_mode = "XYZ"
    pb.rotation_euler = (math.radians(40), 0, 0)
    obj.select_set(True)
    bpy.context.view_layer.objects.active = obj
    assert bpy.ops.scant.render_turntable(frames=4, look="SCANNER", width=320, height=240, render=False) == {"FINISHED"}
    frames = animate.render_frames(tmp / "frames", 320, 240, "cycles", samples=32)
    imgs = []
    for i, f in enumerate(frames):
        img = cv2.imread(str(f), cv2.IMREAD_COLOR)
        cv2.putText(img, f"frame {i + 1}: {90 * i} deg", (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1,
                    cv2.LINE_AA)
        imgs.append(img)
    cv2.imwrite(str(OUT), np.hstack(imgs), [cv2.IMWRITE_JPEG_QUALITY, 88])
    blender_addon.unregister()
    return OUT


if __name__ == "__main__":
    print(f"wrote {main()}")
