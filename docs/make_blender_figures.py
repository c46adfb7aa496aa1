"""Make the pictures in docs/blender.md with the add-on's own functions in real bpy (Cycles, CPU).

    .venv/bin/scant demo --out demo_project          # a reconstructed synthetic scan
    .venv/bin/python docs/make_blender_figures.py demo_project [GAUGE_PROJECT]

Every picture is a render of what the operators did to the demo's model,
under the recreated scanner lighting, through one of the scan's cameras.
With a gauge-block project (``scant demo --scene gauge_blocks``) it also
prints the step-height table.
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

from blender_addon.postprocess import lighting, measure, mesh, rig, scene, wing  # noqa: E402

OUT = ROOT / "docs" / "img"
TMP = Path(tempfile.mkdtemp(prefix="scant-blender-fig-"))


def label(img: np.ndarray, text: str) -> np.ndarray:
    img = img.copy()
    cv2.rectangle(img, (0, 0), (img.shape[1], 24), (255, 255, 255), -1)
    cv2.putText(img, text, (6, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def render(cam, name: str, samples: int = 24, percent: int = 60) -> np.ndarray:
    path = lighting.render_inspection(cam, TMP / f"{name}.png", samples=samples, resolution_percentage=percent)
    return cv2.imread(str(path), cv2.IMREAD_COLOR)


def fresh(project: Path):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    obj = scene.import_model(project)
    cams = {c["scant_view"]: c for c in scene.import_cameras(project, link_images=False)}
    return obj, cams


def side_view(cams: dict, x: float = 0.0):
    """A level view from the side (X pitch nearest ``x``, yaw 90°): the pin runs up the picture."""
    return min(cams.values(), key=lambda c: abs(float(c["scant_view"][1:7]) - x)
               + abs((float(c["scant_view"].split("_y")[1]) - 90.0 + 180) % 360 - 180) / 100)


def pin_figure(project: Path) -> Path:
    obj, cams = fresh(project)
    cam = side_view(cams)
    lighting.build_scanner_lighting(cam)
    before = render(cam, "pin_before")
    res = mesh.remove_pin(obj)
    after = render(cam, "pin_after")
    h = before.shape[0]
    fig = np.hstack([label(before, "imported model, with its pin"),
                     label(after, f"pin removed ({res.removed_vertices} vertices)")])
    out = OUT / "blender-pin.jpg"
    cv2.imwrite(str(out), cv2.resize(fig, (fig.shape[1] * 540 // h, 540)), [cv2.IMWRITE_JPEG_QUALITY, 88])
    return out


def wing_and_rig_figure(project: Path) -> Path:
    import json

    obj, cams = fresh(project)
    mesh.remove_pin(obj)
    names = json.loads((project / "ground_truth" / "specimen.json").read_text())["labels"]
    wl = names.index("wing_left")
    best = max((project / "ground_truth" / "labels").glob("*.png"),
               key=lambda p: (cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) == wl).sum())
    wing_mask = cv2.imread(str(best), cv2.IMREAD_GRAYSCALE) == wl
    plane = wing.create_wing_plane(project, best.stem, wing_mask=wing_mask, mesh_obj=obj, remove_vertices=True,
                                   orient="fit")
    cam = cams[best.stem]
    lighting.build_scanner_lighting(cam)
    winged = render(cam, "wing")
    # Rig from the synthetic joints (the ground truth, asked for by name), bend the front legs' knees and
    # lay the abdomen straight.
    arm, _ = rig.rig_specimen(obj, project=project, use_ground_truth=True)
    for side in ("left", "right"):
        pb = arm.pose.bones[f"leg_front_{side}_tibia"]
        pb.rotation_mode = "XYZ"
        pb.rotation_euler = (np.radians(35), 0, 0)
    rig.straighten(arm, "abdomen")
    plane.obj.hide_render = True
    posed = render(cam, "posed")
    h = winged.shape[0]
    fig = np.hstack([label(winged, f"wing plane fitted in view {best.stem}"),
                     label(posed, "plane hidden; rigged, front knees bent 35 deg")])
    out = OUT / "blender-wing-rig.jpg"
    cv2.imwrite(str(out), cv2.resize(fig, (fig.shape[1] * 540 // h, 540)), [cv2.IMWRITE_JPEG_QUALITY, 88])
    return out


def inspection_figure(project: Path) -> Path:
    obj, cams = fresh(project)
    cam = side_view(cams, 30.0)
    lighting.build_scanner_lighting(cam)
    lit = render(cam, "inspection", samples=32, percent=100)
    edof = cv2.imread(cam["scant_image"], cv2.IMREAD_COLOR)
    edof = cv2.resize(edof, (lit.shape[1], lit.shape[0]))
    fig = np.hstack([label(edof, f"EDOF image {cam['scant_view']}"),
                     label(lit, "model under the recreated dome (Cycles)")])
    out = OUT / "blender-inspection.jpg"
    h = fig.shape[0]
    cv2.imwrite(str(out), cv2.resize(fig, (fig.shape[1] * 480 // h, 480)), [cv2.IMWRITE_JPEG_QUALITY, 88])
    return out


def gauge_table(project: Path) -> str:
    obj, _ = fresh(project)
    _, table = measure.gauge_table(obj, project, use_ground_truth=True)  # the true treads, asked for by name
    return table


if __name__ == "__main__":
    OUT.mkdir(parents=True, exist_ok=True)
    demo = Path(sys.argv[1])
    for make in (pin_figure, wing_and_rig_figure, inspection_figure):
        print("wrote", make(demo))
    if len(sys.argv) > 2:
        print(gauge_table(Path(sys.argv[2])))
