"""Render synthetic scenes with Blender Cycles, in a subprocess, as an independent reference.

Used to check the synthetic camera's conventions (tests) and as the
rendering benchmark's anchor. This module is the caller's half and never
imports bpy: it writes a job next to the mesh and runs ``cycles_render.py``
(beside it) in a child process, which alone loads bpy. Importing it as
``blender_addon.helpers.reference_render`` runs the add-on package's
``__init__`` (which imports bpy); a process that must stay free of bpy
(the rendering benchmark, whose spawned workers re-import it) puts this
folder on ``sys.path`` and imports ``reference_render`` directly, so it
uses absolute imports only.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from scant_core.config import ScanConfig
from scant_core.geometry import PinholeCamera
from scant_core.synthetic.specimen import Specimen

SCRIPT = Path(__file__).resolve().with_name("cycles_render.py")


def render_with_cycles(config: ScanConfig, specimen: Specimen, cameras: list[PinholeCamera], out: Path,
                       samples: int = 16, dof: bool = False, texture: bool = False, transparent: bool = False,
                       threads: int | None = None, timeout: float = 1800) -> tuple[list[Path], list[float]]:
    """Cycles renders of ``specimen`` from ``cameras``: the image paths and render times (s)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    np.savez(out / "mesh.npz", v=specimen.vertices, f=specimen.faces)
    cam = config.camera
    job = {
        "mesh": str(out / "mesh.npz"), "out": str(out), "width": cam.width_px, "height": cam.height_px,
        "sensor_width": cam.sensor_width_mm,
        # Blender's camera: lens = the pinhole-equivalent image distance; f-stop such that
        # the aperture diameter is that of the real lens (f / N).
        "lens": cam.image_distance_mm, "fstop": cam.image_distance_mm / (cam.focal_length_mm / cam.aperture_f),
        "focus": cam.focus_distance_mm, "samples": samples, "dof": dof, "texture": texture,
        "transparent": transparent, "threads": threads,
        "poses": [{"R": c.R.tolist(), "C": c.center.tolist()} for c in cameras],
    }
    (out / "job.json").write_text(json.dumps(job))
    run = subprocess.run([sys.executable, str(SCRIPT), str(out / "job.json")], capture_output=True, text=True,
                         timeout=timeout)
    if run.returncode != 0:
        raise RuntimeError(f"Cycles render failed: {run.stderr.strip().splitlines()[-1] if run.stderr else run.returncode}")
    times = json.loads(run.stdout.strip().splitlines()[-1])["times"]
    return [out / f"cycles_{i}.png" for i in range(len(cameras))], times
