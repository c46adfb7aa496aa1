"""Simulated scans written as project folders, with ground truth.

Two ways to fill a project folder from the synthetic world:

* :func:`simulate_scan` (``scant demo``): the real scan path. The
  :class:`~scant_core.scanning.ScanRunner` drives the :class:`Scanner` on
  simulated Tics at the USB level and photographs with the simulated camera
  from wherever the mechanics really are; the ground truth of each view is
  rendered in a worker process as the view completes (processing while
  scanning).
* :func:`render_synthetic_scan`: rendering only, every view in parallel
  worker processes with the camera placed exactly; what the rendering
  benchmark measures.

Both write the same layout and the same ground truth.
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
from ..geometry import focus_plane_offset, reference_slice
from ..meshio import write_labelled_ply
from ..project import Manifest, ProjectPaths, parse_view_name, slice_name, view_name, write_image, write_json
from .camera import SyntheticCamera
from .imperfections import ScannerImperfections

Progress = Callable[[int, int, str], None]

WRITTEN_WHERE = {
    "raw images": "raw/<view>/<slice>.tif", "EDOF images": "edof/<view>.tif (+ .depth.png, .json)",
    "masks": "masks/<view>.png (+ .json)", "cut-outs": "cutouts/<view>.png (RGBA) + .jpg (black)",
    "ground-truth EDOF images": "ground_truth/edof/",
    "ground-truth masks": "ground_truth/masks/", "ground-truth silhouettes": "ground_truth/silhouettes/",
    "ground-truth labels": "ground_truth/labels/", "depth maps": "ground_truth/depth/",
    "meshes": "ground_truth/specimen.ply", "specimen record": "ground_truth/specimen.json",
}


@dataclass
class SyntheticScanResult:
    root: Path
    views: list[str]
    captures: int
    seconds: float
    written: dict[str, int] = field(default_factory=dict)


# --------------------------------------------------------------------------- ground truth

_WORKER: dict = {}


def _init_worker(config_dict: dict) -> None:
    config = validate_config(config_dict, "<worker>")
    _WORKER["config"] = config
    _WORKER["camera"] = SyntheticCamera(config)


def write_view_ground_truth(config: ScanConfig, sc: SyntheticCamera, root: Path, x: float, y: float,
                            actual: dict[float, tuple[float, float, float]] | None = None) -> dict:
    """All-in-focus image, masks and depth of one view; returns its cameras.json entry.

    ``actual`` maps each planned Z to the (x, y, z) the mechanics really reached
    (microstep rounding); the ground truth is rendered from there, since that is
    where the raw images were taken. Without it the planned positions are used.
    """
    paths = ProjectPaths(Path(root))
    view = view_name(x, y)
    actual = actual or {}
    z_ref = reference_slice(config)
    xr, yr, zr = actual.get(z_ref, (x, y, z_ref))
    gt = sc.all_in_focus(xr, yr, zr)
    write_image(paths.gt_edof(view), gt.image)
    # Two truths from the render's own rays and a few more (SyntheticCamera.ground_truth): the mask a
    # perfect masking stage writes (coverage >= 1/2), and the silhouette of every pixel the specimen
    # touches (any of 2 x 2 rays), so that sub-pixel tarsi are in it, for the hull, poses and texture.
    truth = sc.ground_truth(gt.trace, level=0.5)
    depth, label = truth.depth, truth.label  # on the silhouette
    write_image(paths.gt_labels(view), np.where(label >= 0, label, 255).astype(np.uint8))
    write_image(paths.gt_mask(view), (truth.mask * 255).astype(np.uint8))
    write_image(paths.gt_silhouette(view), (truth.silhouette * 255).astype(np.uint8))
    paths.gt_depth(view).parent.mkdir(parents=True, exist_ok=True)
    np.save(paths.gt_depth(view), depth)
    slices = []
    for z in config.slices():
        xa, ya, za = actual.get(z, (x, y, z))
        cam = sc.camera(xa, ya, za)
        slices.append({"slice": slice_name(z), "z_mm": z, "pose": {"x_deg": xa, "y_deg": ya, "z_mm": za},
                       "R": cam.R.tolist(), "t": cam.t.tolist(), "center": cam.center.tolist(),
                       "focus_offset_mm": focus_plane_offset(config, za)})
    return {"view": view, "x_deg": x, "y_deg": y, "reference_z_mm": z_ref,
            "reference_pose": {"x_deg": xr, "y_deg": yr, "z_mm": zr}, "camera": gt.trace.camera.to_dict(),
            "slices": slices}


def _gt_in_worker(root: str, x: float, y: float, actual: dict | None = None) -> dict:
    return write_view_ground_truth(_WORKER["config"], _WORKER["camera"], Path(root), x, y, actual)


def _write_scene_truth(config: ScanConfig, sc: SyntheticCamera, paths: ProjectPaths, entries: list[dict],
                       y_zero_offset_deg: float = 0.0, x_zero_offset_deg: float = 0.0) -> None:
    sp = sc.specimen
    write_labelled_ply(paths.gt_mesh, sp.vertices, sp.faces, sp.labels, sp.label_names)
    write_json(paths.gt_specimen, {"labels": sp.label_names, **sp.info})
    # The true scanner: what calibration and self-calibration are scored against.
    write_json(paths.gt_scanner, {"scanner": config.simulation.scanner, **sc.imperfections.to_dict(),
                                  # Where the Tic's Y zero is in the true frame (backlash): evaluation removes it.
                                  "y_zero_offset_deg": y_zero_offset_deg, "x_zero_offset_deg": x_zero_offset_deg,
                                  # The true pupil distance (a calibration rewrites scan.yaml's).
                                  "pupil_distance": config.hardware.geometry.pupil_distance.model_dump()})
    write_json(paths.gt_cameras, {
        "units": "mm",
        "frame": "specimen: pin along +Z through the rotation centre (origin)",
        "convention": "OpenCV/COLMAP: x right, y down, z forward; p_cam = R p_world + t; pixel centres at +0.5",
        "depth": "ground_truth/depth/<view>.npy: nearest camera z (mm) in each pixel at the reference slice, "
                 "NaN off the silhouette",
        "masks": "ground_truth/masks/<view>.png: 255 where the specimen covers at least half of the pixel "
                 "(up to 8x8 rays on the outline): what a perfect mask is",
        "silhouettes": "ground_truth/silhouettes/<view>.png: 255 where the specimen covers any part of the pixel "
                       "(any of 2x2 rays): a superset, for the visual hull, poses and texture",
        "labels": "ground_truth/labels/<view>.png: index into specimen.json labels of the nearest surface "
                  "in each silhouette pixel, 255 elsewhere",
        "sensor": {"width_mm": config.camera.sensor_width_mm, "height_mm": config.camera.sensor_height_mm,
                   "focal_length_mm": config.camera.focal_length_mm,
                   "focus_distance_mm": config.camera.focus_distance_mm, "aperture_f": config.camera.aperture_f},
        "views": entries,
    })


def _clear_simulated_scan(paths: ProjectPaths) -> None:
    """Remove an earlier *simulated* scan; a folder with real captures is never touched."""
    real = [r for r in Manifest(paths.manifest).read() if r.get("camera") not in ("synthetic", "simulated")]
    if real:
        raise FileExistsError(
            f"{paths.root}: holds {len(real)} real captures (manifest.jsonl); refusing to overwrite them")
    for folder in (paths.raw, paths.ground_truth):
        if folder.exists():
            shutil.rmtree(folder)
    for f in (paths.manifest, paths.scan_state):
        f.unlink(missing_ok=True)


def _prepare(config: ScanConfig, out: Path, overwrite: bool) -> ProjectPaths:
    paths = ProjectPaths(Path(out))
    if paths.manifest.exists():
        if not overwrite:
            raise FileExistsError(f"{out}: already holds a scan (manifest.jsonl); choose another --out or remove it")
        _clear_simulated_scan(paths)
    paths.root.mkdir(parents=True, exist_ok=True)
    save_config(config, paths.config)
    return paths


def _result(config: ScanConfig, paths: ProjectPaths, t0: float, processed: bool) -> SyntheticScanResult:
    names = [view_name(x, y) for x, y in config.views()]
    n, total = len(names) * len(config.slices()), len(names)
    return SyntheticScanResult(
        root=paths.root, views=names, captures=n, seconds=time.perf_counter() - t0,
        written={"raw images": n, "EDOF images": total if processed and config.stacking.enabled else 0,
                 "masks": total if processed and config.masking.enabled else 0,
                 "cut-outs": total if processed and config.masking.enabled else 0,
                 "ground-truth EDOF images": total, "ground-truth masks": total,
                 "ground-truth silhouettes": total, "ground-truth labels": total,
                 "depth maps": total, "meshes": 1, "specimen record": 1},
    )


def _pool(config: ScanConfig, workers: int) -> cf.ProcessPoolExecutor:
    ctx = mp.get_context("spawn")  # never fork a process that may hold bpy or threads
    return cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker,
                                  initargs=(config_to_dict(config),))


# --------------------------------------------------------------------------- through the scanner


def _true_pose(record: dict) -> tuple[float, float, float]:
    t = record.get("simulated_true_pose")
    if t is not None:
        return t["x_deg"], t["y_deg"], t["z_mm"]
    return record["x_actual_deg"], record["y_actual_deg"], record["z_actual_mm"]


def simulate_scan(config: ScanConfig, out: Path, progress: Progress | None = None, overwrite: bool = False,
                  gt_workers: int = 1) -> SyntheticScanResult:
    """Scan the synthetic specimen through the simulated Tics and camera, then add the ground truth."""
    from ..hardware.simulated import SimulatedScannerRig
    from ..scanning import ScanRunner, ViewProcessor

    t0 = time.perf_counter()
    paths = _prepare(config, out, overwrite)
    total = len(config.views()) * len(config.slices())
    entries: dict[str, dict] = {}
    with _pool(config, gt_workers) as pool:

        def ground_truth(view: str, files: list[Path]) -> None:
            x, y = parse_view_name(view)
            # Where the mechanics really were (backlash: not always where the Tics count).
            actual = {r["z_mm"]: _true_pose(r) for r in Manifest(paths.manifest).read() if r["view"] == view}
            entries[view] = pool.submit(_gt_in_worker, str(paths.root), x, y, actual).result()

        def events(e) -> None:
            if progress and e.kind in ("start", "capture"):
                progress(e.done, total, f"{e.view} {e.slice}" if e.view else "homing")

        from ..pipeline import view_stages

        rig = SimulatedScannerRig(config.hardware)
        play = ScannerImperfections.for_config(config).backlash
        for axis in ("x", "y", "z"):  # the realistic scanner's backlash lives in the mechanics
            rig.firmware(axis).axis.backlash = play[axis] * getattr(config.hardware, axis).microsteps_per_unit
        processing = config.stacking.enabled or config.masking.enabled
        stages = [ground_truth] + ([view_stages(paths.root, config)] if processing else [])
        processor = ViewProcessor(stages, workers=gt_workers, max_pending=4)
        try:
            ScanRunner(config, paths.root, rig.scanner(), rig.camera(config), events=events,
                       processor=processor).run()
        finally:
            processor.close()
    sc = SyntheticCamera(config)
    recs = Manifest(paths.manifest).read()
    lag = [_true_pose(r)[1] - r["y_actual_deg"] for r in recs]
    lag_x = [_true_pose(r)[0] - r["x_actual_deg"] for r in recs]
    _write_scene_truth(config, sc, paths, [entries[view_name(x, y)] for x, y in config.views()],
                       float(np.median(lag)) if lag else 0.0, float(np.median(lag_x)) if lag_x else 0.0)
    return _result(config, paths, t0, processed=True)


# --------------------------------------------------------------------------- rendering only


def _render_view(root: str, index: int, x: float, y: float) -> tuple[int, list[dict], dict]:
    """Render and write one view's focus stack and ground truth, camera placed exactly."""
    config: ScanConfig = _WORKER["config"]
    sc: SyntheticCamera = _WORKER["camera"]
    paths = ProjectPaths(Path(root))
    view = view_name(x, y)
    records = []
    hw = config.hardware
    for k, z in enumerate(config.slices()):
        rng = np.random.default_rng([config.simulation.seed, index, k])
        file = paths.raw_image(view, slice_name(z))
        write_image(file, sc.capture(x, y, z, rng).image)
        records.append({
            "view": view, "slice": slice_name(z), "view_index": index, "slice_index": k,
            "x_deg": x, "y_deg": y, "z_mm": z,
            "x_steps": hw.x.to_microsteps(x), "y_steps": hw.y.to_microsteps(y), "z_steps": hw.z.to_microsteps(z),
            "file": str(file.relative_to(paths.root)),
            "exposure_us": config.camera.exposure_us, "gain_db": config.camera.gain_db,
            "camera": "synthetic", "time": time.time(),
        })
    return index, records, write_view_ground_truth(config, sc, paths.root, x, y)


def render_synthetic_scan(config: ScanConfig, out: Path, workers: int = 2, progress: Progress | None = None,
                          overwrite: bool = False) -> SyntheticScanResult:
    """Render a whole simulated scan into ``out``, views in parallel (no motion simulation)."""
    t0 = time.perf_counter()
    paths = _prepare(config, out, overwrite)
    views = config.views()
    names = [view_name(x, y) for x, y in views]
    done: dict[int, tuple[list[dict] | None, dict]] = {}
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
            progress(len(done), len(views), names[index])

    sc = SyntheticCamera(config)
    if workers <= 1 or len(views) == 1:
        _WORKER.update(config=config, camera=sc)
        for i, (x, y) in enumerate(views):
            collect(*_render_view(str(paths.root), i, x, y))
    else:
        with _pool(config, workers) as pool:
            futures = [pool.submit(_render_view, str(paths.root), i, x, y) for i, (x, y) in enumerate(views)]
            for fut in cf.as_completed(futures):
                collect(*fut.result())
    _write_scene_truth(config, sc, paths, [done[i][1] for i in range(len(views))])
    return _result(config, paths, t0, processed=False)
