"""Make docs/img/blender-pin-reconstructed.jpg: Remove Pin on the pipeline's own reconstructed model,
the previous method beside the current one, rendered with the add-on's scanner lighting (Cycles, CPU).

    .venv/bin/scant demo --seed 4242 --out /tmp/r4242       # the issue's model (realistic scanner)
    .venv/bin/python docs/make_pin_figure.py /tmp/r4242 [OLD_MESH_PY]

OLD_MESH_PY: the previous ``blender_addon/postprocess/mesh.py`` (from git, e.g. ``git show
4b9dff7:blender_addon/postprocess/mesh.py``, its import of ``scant_core.postprocess.pin`` pointed
at that commit's ``pin.py`` saved beside it as ``oldpin.py``) for the "before" panel; without it
the figure shows the imported model and the current result only.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import bpy  # first: see platform-notes
import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "docs"))

from make_blender_figures import OUT, fresh, label, render, side_view  # noqa: E402

from blender_addon.postprocess import lighting, mesh  # noqa: E402
from scant_core.evaluate_pin import pin_removal_scores, truth_body  # noqa: E402


def panel(project: Path, remove=None, title: str = "") -> np.ndarray:
    obj, cams = fresh(project)
    body, pin = truth_body(project)
    note = ""
    if remove is not None:
        remove(obj)
        s = pin_removal_scores(*mesh.mesh_arrays(obj), body, pin)
        note = f": {s['pin_vertices_outside']} pin vert. >0.1 mm out{'' if s['watertight'] else ', open'}"
    cam = side_view(cams)
    lighting.build_scanner_lighting(cam)
    return label(render(cam, title.split(" ")[0], samples=12, percent=40), title + note)


def main() -> None:
    project = Path(sys.argv[1])
    print(f"Blender {bpy.app.version_string}, Cycles on the CPU")
    oldmesh = None
    if len(sys.argv) > 2:
        old = Path(sys.argv[2])
        sys.path.insert(0, str(old.parent))
        spec = importlib.util.spec_from_file_location("oldmesh", old)
        oldmesh = importlib.util.module_from_spec(spec)
        sys.modules["oldmesh"] = oldmesh  # its dataclasses look their module up
        spec.loader.exec_module(oldmesh)
    tiles = [panel(project, None, "imported model")]
    if oldmesh is not None:
        tiles.append(panel(project, oldmesh.remove_pin, "before"))
    tiles.append(panel(project, mesh.remove_pin, "now"))
    fig = np.hstack(tiles)
    h = fig.shape[0]
    out = OUT / "blender-pin-reconstructed.jpg"
    cv2.imwrite(str(out), cv2.resize(fig, (fig.shape[1] * 420 // h, 420)), [cv2.IMWRITE_JPEG_QUALITY, 88])
    print(out)


if __name__ == "__main__":
    main()
