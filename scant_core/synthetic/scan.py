"""A simulated scan written as a project folder, with ground truth.

Every view is a focus stack along Z; views run in scan order (X outer, Y
inner). Views are rendered in worker processes (Embree calls are
single-threaded); the main process writes the manifest in scan order as
views complete, so an interrupted run keeps a consistent record of what is
on disk.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from ..config import ScanConfig, config_to_dict, save_config, validate_config
from ..geometry import focus_plane_offset
from ..meshio import write_labelled_ply
from ..project import Manifest, ProjectPaths, slice_name, view_name, write_image, write_json
from .camera import SyntheticCamera

Progress = Callable[[int, int, str], None]


@dataclass
class SyntheticScanResult:
    root: Path
    views: list[str]
    captures: int
    seconds: float
    written: dict[str, int] = field(default_factory=dict)


def reference_slice(config: ScanConfig) -> float:
    """The slice whose ground truth is recorded: the one focused nearest the rotation centre."""
    zs = config.slices()
    return min(zs, key=lambda z: (abs(focus_plane_offset(config, z)), z))


_WORKER: dict = {}


def _init_worker(config_dict: dict) -> None:
    config = validate_config(config_dict, "<worker>")
    _WORKER["config"] = config
    _WORKER["camera"] = SyntheticCamera(config)


def _render_view(root: str, index: int, x: float, y: float) -> tuple[int, list[dict], dict]:
    """Render and write one view's focus stack and ground truth; return manifest records."""
    config: ScanConfig = _WORKER["config"]
    sc: SyntheticCamera = _WORKER["camera"]
    paths = ProjectPaths(Path(root))
    view = view_name(x, y)
    records = []
    cam_cfg = config.camera
    hw = config.hardware
    for k, z in enumerate(config.slices()):
        rng = np.random.default_rng([config.simulation.seed, index, k])
        cap = sc.capture(x, y, z, rng)
        file = paths.raw_image(view, slice_name(z))
        write_image(file, cap.image)
        records.append({
            "view": view, "slice": slice_name(z), "view_index": index, "slice_index": k,
            "x_deg": x, "y_deg": y, "z_mm": z,
            "x_steps": hw.x.to_microsteps(x), "y_steps": hw.y.to_microsteps(y), "z_steps": hw.z.to_microsteps(z),
            "file": str(file.relative_to(paths.root)),
            "exposure_us": cam_cfg.exposure_us, "gain_db": cam_cfg.gain_db,
            "camera": "synthetic", "time": time.time(),
        })
    z_ref = reference_slice(config)
    gt = sc.all_in_focus(x, y, z_ref)
    write_image(paths.gt_edof(view), gt.image)
    # Masks count every pixel the specimen touches, so sub-pixel tarsi are in them.
    mask, depth = sc.coverage(gt.trace.camera, samples=2)
    write_image(paths.gt_mask(view), (mask * 255).astype(np.uint8))
    paths.gt_depth(view).parent.mkdir(parents=True, exist_ok=True)
    np.save(paths.gt_depth(view), depth)
    cam = gt.trace.camera
    entry = {
        "view": view, "x_deg": x, "y_deg": y, "reference_z_mm": z_ref,
        "camera": cam.to_dict(),
        "slices": [
            {
                "slice": slice_name(z), "z_mm": z,
                "t": sc.camera(x, y, z).t.tolist(), "center": sc.camera(x, y, z).center.tolist(),
                "focus_offset_mm": focus_plane_offset(config, z),
            }
            for z in config.slices()
        ],
    }
    return index, records, entry


def _clear_synthetic_scan(paths: ProjectPaths) -> None:
    """Remove an earlier *simulated* scan; a folder with real captures is never touched."""
    real = [r for r in Manifest(paths.manifest).read() if r.get("camera") != "synthetic"]
    if real:
        raise FileExistsError(
            f"{paths.root}: holds {len(real)} real captures (manifest.jsonl); refusing to overwrite them")
    for folder in (paths.raw, paths.ground_truth):
        if folder.exists():
            shutil.rmtree(folder)
    paths.manifest.unlink()


def render_synthetic_scan(config: ScanConfig, out: Path, workers: int = 2, progress: Progress | None = None,
                          overwrite: bool = False) -> SyntheticScanResult:
    """Render a whole simulated scan into the project folder ``out``."""
    t0 = time.perf_counter()
    out = Path(out)
    paths = ProjectPaths(out)
    if paths.manifest.exists():
        if not overwrite:
            raise FileExistsError(f"{out}: already holds a scan (manifest.jsonl); choose another --out or remove it")
        _clear_synthetic_scan(paths)
    out.mkdir(parents=True, exist_ok=True)
    save_config(config, paths.config)

    sc = SyntheticCamera(config)
    sp = sc.specimen
    write_labelled_ply(paths.gt_mesh, sp.vertices, sp.faces, sp.labels, sp.label_names)

    views = config.views()
    names = [view_name(x, y) for x, y in views]
    total = len(views)
    done: dict[int, tuple[list[dict], dict]] = {}
    manifest = Manifest(paths.manifest)
    next_to_write = 0

    def collect(index, records, entry):
        nonlocal next_to_write
        done[index] = (records, entry)
        # Manifest lines go out in scan order, as soon as the order allows.
        while next_to_write in done and done[next_to_write][0] is not None:
            for rec in done[next_to_write][0]:
                manifest.append(rec)
            done[next_to_write] = (None, done[next_to_write][1])
            next_to_write += 1
        if progress:
            progress(len(done), total, names[index])

    if workers <= 1 or total == 1:
        _WORKER.update(config=config, camera=sc)
        for i, (x, y) in enumerate(views):
            collect(*_render_view(str(out), i, x, y))
    else:
        ctx = mp.get_context("spawn")  # never fork a process that may hold bpy or threads
        with cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker,
                                    initargs=(config_to_dict(config),)) as pool:
            futures = [pool.submit(_render_view, str(out), i, x, y) for i, (x, y) in enumerate(views)]
            for fut in cf.as_completed(futures):
                collect(*fut.result())

    cameras = {
        "units": "mm",
        "frame": "specimen: pin along +Z through the rotation centre (origin)",
        "convention": "OpenCV/COLMAP: x right, y down, z forward; p_cam = R p_world + t; pixel centres at +0.5",
        "depth": "ground_truth/depth/<view>.npy: nearest camera z (mm) in each pixel at the reference slice, "
                 "NaN on background",
        "masks": "ground_truth/masks/<view>.png: 255 where the specimen covers any part of the pixel (2x2 rays)",
        "sensor": {"width_mm": config.camera.sensor_width_mm, "height_mm": config.camera.sensor_height_mm,
                   "focal_length_mm": config.camera.focal_length_mm,
                   "focus_distance_mm": config.camera.focus_distance_mm,
                   "aperture_f": config.camera.aperture_f},
        "views": [done[i][1] for i in range(total)],
    }
    write_json(paths.gt_cameras, cameras)
    write_json(paths.gt_specimen, {"labels": sp.label_names, **sp.info})
    n_caps = total * len(config.slices())
    return SyntheticScanResult(
        root=out, views=names, captures=n_caps, seconds=time.perf_counter() - t0,
        written={"raw images": n_caps, "ground-truth EDOF images": total, "ground-truth masks": total,
                 "depth maps": total, "meshes": 1, "specimen record": 1},
    )
