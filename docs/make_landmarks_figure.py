"""docs/img/landmarks.jpg: the insect template's landmarks placed on a synthetic specimen by its rig.

    .venv/bin/python docs/make_landmarks_figure.py

The specimen (seed 5, pin removed) is rendered from above and from the side with the project's
preview renderer; each landmark is drawn where scant_core.landmarks placed it (red: body apices
and dorsal points, yellow: leg joints and tips, cyan: antennae).
"""

import sys
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "docs"))

from make_figures import _virtual_camera, label  # noqa: E402

from scant_core.landmarks import load_template, place_landmarks  # noqa: E402
from scant_core.postprocess.rig import skeleton_from_joints  # noqa: E402
from scant_core.reconstruct.preview import render_mesh  # noqa: E402
from scant_core.synthetic.specimen import make_arthropod  # noqa: E402


def main(out: Path = ROOT / "docs" / "img" / "landmarks.jpg") -> None:
    sp = make_arthropod(seed=5)
    body = sp.solid(exclude=("pin",))
    bones = {b.name: (np.asarray(b.head), np.asarray(b.tail)) for b in skeleton_from_joints(sp.info["joints"])}
    lms = place_landmarks(load_template("insect"), bones, body)
    tiles = []
    for pitch, yaw, title in ((80.0, 0.0, "insect template, from above"), (10.0, 90.0, "from the front")):
        cam = _virtual_camera(400.0, 900, 600, 34.0, pitch=pitch, yaw=yaw)
        img = render_mesh(body.vertices, body.faces, cam).copy()
        px, _ = cam.project(np.array([lm.position for lm in lms]))
        for lm, (x, y) in zip(lms, px):
            colour = (255, 220, 0) if lm.name.startswith("leg_") else (0, 220, 255) if lm.name.startswith(
                "antenna_") else (255, 40, 40)
            cv2.circle(img, (int(round(x)), int(round(y))), 6, colour, -1, cv2.LINE_AA)
            cv2.circle(img, (int(round(x)), int(round(y))), 6, (0, 0, 0), 1, cv2.LINE_AA)
        tiles.append(label(img, title))
    fig = np.hstack(tiles)
    cv2.imwrite(str(out), cv2.cvtColor(fig, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 88])
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
