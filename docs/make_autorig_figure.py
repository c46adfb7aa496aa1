"""Make docs/img/autorig.jpg: the automatic rig's bones over the reconstructed model, each face in the
colour of the part it was given (top and side views, orthographic).

    .venv/bin/scant demo --out demo_project          # a reconstructed synthetic scan
    .venv/bin/scant rig demo_project                 # model/rig.json (and model/specimen.blend)
    .venv/bin/python docs/make_autorig_figure.py demo_project

Drawn with OpenCV from the model and ``model/rig.json`` alone (painter's algorithm, flat shading).
"""

from __future__ import annotations

import colorsys
import json
import sys
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from scant_core.postprocess.autorig import load_model  # noqa: E402

OUT = ROOT / "docs" / "img" / "autorig.jpg"


def part_colours(names: list[str]) -> np.ndarray:
    """BGR per part: body grey, wings pale blue, pin dark, each leg and antenna its own hue, segments
    alternating light and dark."""
    limbs = sorted({n.rsplit("_", 1)[0] for n in names if n.startswith(("leg_", "antenna_"))})
    out = []
    for n in names:
        if n in ("head", "thorax", "abdomen"):
            g = {"head": 0.75, "thorax": 0.6, "abdomen": 0.85}[n]
            rgb = (g, g, g * 0.95)
        elif n.startswith("wing"):
            rgb = (0.7, 0.85, 1.0)
        elif n == "pin":
            rgb = (0.25, 0.25, 0.3)
        else:
            limb, seg = n.rsplit("_", 1)
            k = ("femur", "tibia", "tarsus", "scape", "flagellum").index(seg)
            rgb = colorsys.hsv_to_rgb(limbs.index(limb) / len(limbs), 0.8, 1.0 if k % 2 == 0 else 0.65)
        out.append(rgb[::-1])
    return np.array(out) * 255


def draw(v, f, face_part, colours, bones, axes, size=(720, 520), scale=None, pad=20):
    """One orthographic view: ``axes`` = (right, up, towards the viewer) as rows."""
    A = np.asarray(axes, float)
    p = v @ A.T
    lo, hi = p[:, :2].min(axis=0), p[:, :2].max(axis=0)
    s = scale or min((size[0] - 2 * pad) / (hi[0] - lo[0]), (size[1] - 2 * pad) / (hi[1] - lo[1]))

    def px(q):
        return np.c_[pad + (q[:, 0] - lo[0]) * s, size[1] - pad - (q[:, 1] - lo[1]) * s]

    img = np.full((size[1], size[0], 3), 255, np.uint8)
    tri = p[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
    shade = 0.45 + 0.55 * np.abs(n[:, 2])
    xy = px(tri.reshape(-1, 3)).reshape(-1, 3, 2)
    for i in np.argsort(tri[:, :, 2].mean(axis=1)):  # far to near
        c = colours[face_part[i]] * shade[i]
        cv2.fillConvexPoly(img, np.round(xy[i] * 4).astype(np.int32), c.tolist(), cv2.LINE_AA, shift=2)
    for b in bones:
        hp = px(np.array([b["head"]]) @ A.T)[0]
        tp = px(np.array([b["tail"]]) @ A.T)[0]
        cv2.line(img, tuple(np.round(hp).astype(int)), tuple(np.round(tp).astype(int)), (0, 0, 0), 3, cv2.LINE_AA)
        cv2.line(img, tuple(np.round(hp).astype(int)), tuple(np.round(tp).astype(int)), (40, 220, 255), 1,
                 cv2.LINE_AA)
        for q in (hp, tp):
            cv2.circle(img, tuple(np.round(q).astype(int)), 4, (0, 0, 0), -1, cv2.LINE_AA)
            cv2.circle(img, tuple(np.round(q).astype(int)), 2, (255, 255, 255), -1, cv2.LINE_AA)
    return img, s


def main(project: Path, out: Path = OUT) -> Path:
    rig = json.loads((project / "model" / "rig.json").read_text())
    v, f = load_model(project / "model" / rig.get("model", "specimen.ply"))
    face_part = np.asarray(rig["face_part"])
    colours = part_colours(rig["part_names"])
    top, s = draw(v, f, face_part, colours, rig["bones"], [[1, 0, 0], [0, 1, 0], [0, 0, 1]])
    side, _ = draw(v, f, face_part, colours, rig["bones"], [[1, 0, 0], [0, 0, 1], [0, -1, 0]],
                   size=(720, int(np.ptp(v[:, 2]) * s) + 40), scale=s)
    img = np.vstack([top, side])
    text = f"automatic rig: {rig['legs']} legs, {rig['antennae']} antennae, {len(rig['bones'])} bones (top, side)"
    cv2.putText(img, text, (10, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), img, [cv2.IMWRITE_JPEG_QUALITY, 88])
    return out


if __name__ == "__main__":
    print(main(Path(sys.argv[1]), Path(sys.argv[2]) if len(sys.argv) > 2 else OUT))
