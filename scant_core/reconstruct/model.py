"""`scant reconstruct`: masks and poses to a textured mesh in model/, on the CPU.

Stages: visual hull (octree carving) → free-space carving (what the views see
through the hull) → clean-up and decimation → photo-consistency → final
clean-up → UV atlas and texture baked from the EDOF images →
model/specimen.{glb,obj,ply} in millimetres, plus model/reconstruction.json
recording what each stage did and how long it took.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable, NamedTuple

import cv2
import numpy as np

from ..config import ScanConfig, load_config
from ..geometry import PinholeCamera
from ..project import ProjectPaths, read_image, write_json
from .cleanup import CleanupOptions, clean_mesh
from .carve import CarveOptions, CarveView, carve_free_space
from .hull import HullOptions, ReconstructionError, field_to_mesh, hull_field
from .photo import PhotoOptions, PhotoView, refine_surface


@dataclass
class ReconstructOptions:
    hull: HullOptions = field(default_factory=HullOptions)
    # Decimated to the final face count *before* the photo step, which only moves vertices: the
    # closed, manifold topology of the cleaned hull is then what the model keeps (decimating a
    # photo-refined surface made non-manifold folds).
    cleanup: CleanupOptions = field(default_factory=CleanupOptions)
    carve: CarveOptions | None = field(default_factory=CarveOptions)  # None: no free-space carving
    photo: PhotoOptions | None = field(default_factory=PhotoOptions)  # None: the visual hull only
    final: CleanupOptions = field(default_factory=lambda: CleanupOptions(taubin_steps=4, target_faces=0))
    texture_px: int = 2048
    # "project": the pipeline's edof/ and masks/ (what cameras/cameras.json lists); "ground_truth": a
    # synthetic scan's ground_truth/edof and masks, for benchmarks and tests only (never a fallback).
    inputs: str = "project"

    @classmethod
    def from_config(cls, config: ScanConfig) -> "ReconstructOptions":
        rc = config.reconstruction
        return cls(hull=HullOptions(resolution=rc.resolution, dilate_px=rc.mask_dilate_px),
                   carve=CarveOptions() if rc.free_space_carving else None,
                   photo=PhotoOptions(rounds=rc.photo_rounds) if rc.photo_rounds else None,
                   cleanup=CleanupOptions(target_faces=rc.faces), texture_px=rc.texture_px)


@dataclass
class ReconstructionResult:
    written: dict[str, Path]
    vertices: int
    faces: int
    watertight: bool
    views: int
    timings: dict
    record: dict

    def summary(self) -> str:
        return (f"{self.faces} faces from {self.views} views, {'watertight' if self.watertight else 'NOT watertight'}, "
                f"{self.timings['total']:.0f} s")


@dataclass
class _ViewInput:
    name: str
    camera: PinholeCamera
    image: Path
    mask: Path


def _views(paths: ProjectPaths, inputs: str = "project") -> list[_ViewInput]:
    """Cameras, images and masks of every view as cameras/cameras.json lists them (written first when
    missing). Each must be the pipeline's own output unless ``inputs="ground_truth"`` asks for the truth."""
    from ..poses import PoseError, estimate_poses, export_poses, load_cameras_json

    if inputs not in ("project", "ground_truth"):
        raise ValueError(f"inputs={inputs!r}: 'project' (edof/, masks/) or 'ground_truth' (benchmarks, tests)")
    cams = paths.cameras_json
    try:
        if not cams.exists():
            export_poses(paths.root, estimate_poses(paths.root, inputs=inputs))
        cameras = load_cameras_json(cams)
        entries = {v["view"]: v for v in json.loads(cams.read_text())["views"]}
    except PoseError as exc:
        raise ReconstructionError(str(exc)) from None
    truth = paths.relative(paths.ground_truth)
    out = []
    for name, cam in cameras.items():
        v = entries[name]
        wanted = {"image": paths.gt_edof(name) if inputs == "ground_truth" else paths.edof_image(name),
                  "mask": paths.gt_mask(name) if inputs == "ground_truth" else paths.mask(name)}
        for key, path in wanted.items():
            listed = v.get(key)
            if listed and (Path(listed).parts[:1] == (truth,)) != (inputs == "ground_truth"):
                raise ReconstructionError(
                    f"{cams}: view {name}'s {key} is {listed}; `scant reconstruct` reads the project's own EDOFs "
                    f"and masks: run `scant poses {paths.root}`" if inputs == "project" else
                    f"{cams}: view {name}'s {key} is {listed}, not ground truth; write the cameras with "
                    "estimate_poses(inputs='ground_truth') first")
            if not listed or not (paths.root / listed).is_file():
                stage, what = ("EDOF", "image") if key == "image" else ("mask", "mask")
                if inputs == "ground_truth":
                    raise ReconstructionError(f"{paths.root}: no ground-truth {stage} for view {name} "
                                              f"({paths.relative(path)}); only a complete synthetic scan has them")
                if path.is_file():  # made after the cameras were written
                    raise ReconstructionError(f"{cams}: lists no {what} for view {name} ({paths.relative(path)} is "
                                              f"there now); run `scant poses {paths.root}` again")
                raise ReconstructionError(f"{paths.root}: no {stage} for view {name} ({paths.relative(path)}); "
                                          f"run `scant process {paths.root}` first")
        out.append(_ViewInput(name, cam, paths.root / v["image"], paths.root / v["mask"]))
    if len(out) < 2:
        raise ReconstructionError(f"{cams}: {len(out)} view(s); a reconstruction needs at least two")
    return out


def _read_mask(path: Path, cam: PinholeCamera) -> np.ndarray:
    m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if m is None:
        raise ReconstructionError(f"{path}: unreadable mask; rerun `scant process --force` for its view")
    if m.shape != (cam.height, cam.width):
        raise ReconstructionError(f"{path}: {m.shape[1]} x {m.shape[0]} px, its camera {cam.width} x {cam.height}")
    return m > 127


def _rgb8(img: np.ndarray) -> np.ndarray:
    return img if img.dtype == np.uint8 else (img.astype(np.float32) / 257.0 + 0.5).astype(np.uint8)


def reconstruct_project(root: Path, options: ReconstructOptions | None = None,
                        progress: Callable[[str], None] | None = None) -> ReconstructionResult:
    """Build model/specimen.{glb,obj,ply} for a project whose views have masks and cameras."""
    from .texture import TextureOptions, TextureView, bake_texture, write_model

    paths = ProjectPaths(Path(root))
    say = progress or (lambda s: None)
    if options is None:
        options = ReconstructOptions.from_config(load_config(paths.config))
    t0 = time.perf_counter()
    views, masks, images = read_inputs(paths, options.inputs)
    verts, faces, record, timings, watertight = build_geometry([v.camera for v in views], masks, images, options, say)
    say("UV atlas and texture")
    t = time.perf_counter()
    tviews = [TextureView(v.camera, img, m, v.name) for v, img, m in zip(views, images, masks)]
    textured = bake_texture(verts, faces, tviews, TextureOptions(size=options.texture_px))
    timings["texture"] = time.perf_counter() - t
    written = write_model(textured, paths.model_dir)
    timings["total"] = time.perf_counter() - t0
    record.update(faces=len(faces), vertices=len(verts), watertight=watertight,
                  texture={"size": options.texture_px, "coverage": textured.coverage}, units="mm",
                  timings_s={k: round(v, 2) for k, v in timings.items()},
                  options=json.loads(json.dumps(asdict(options), default=str)))
    written["record"] = write_json(paths.reconstruction_json, record)
    return ReconstructionResult(written, len(verts), len(faces), watertight, len(views), timings, record)


def read_inputs(paths: ProjectPaths, inputs: str = "project"
                ) -> tuple[list[_ViewInput], list[np.ndarray], list[np.ndarray]]:
    """The views with cameras, their masks (bool) and EDOF images (8-bit RGB), checked against each other.

    ``inputs="ground_truth"``: a synthetic scan's true EDOFs and masks (benchmarks and tests only)."""
    views = _views(paths, inputs)
    masks = [_read_mask(v.mask, v.camera) for v in views]
    images = [_rgb8(read_image(v.image)) for v in views]
    return undistort_views(views, masks, images)


def undistort_views(views: list[_ViewInput], masks: list[np.ndarray], images: list[np.ndarray]):
    """Views whose cameras have lens distortion (a self-calibrated or calibrated scanner) become
    pinhole cameras on undistorted images and masks, so that the hull, carving, photo-consistency
    and texture all project through one model: the same K, every pixel remapped once."""
    out_v, out_m, out_i = [], [], []
    for v, m, img in zip(views, masks, images):
        cam = v.camera
        if not cam.distorted:
            out_v.append(v), out_m.append(m), out_i.append(img)
            continue
        # Pixel centres at +0.5 in this project, at integers in OpenCV: its K is ours less half a pixel.
        k_cv = cam.K.copy()
        k_cv[:2, 2] -= 0.5
        maps = cv2.initUndistortRectifyMap(k_cv, np.asarray(cam.dist, float), None, k_cv, (cam.width, cam.height),
                                           cv2.CV_32FC1)
        out_i.append(cv2.remap(img, *maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE))
        # A mask pixel stays specimen where any of it was (the hull must not lose a thin leg).
        soft = cv2.remap(m.astype(np.float32), *maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        out_m.append(soft > 0.25)
        out_v.append(_ViewInput(v.name, replace(cam, dist=np.zeros(5)), v.image, v.mask))
    return out_v, out_m, out_i


class Geometry(NamedTuple):
    vertices: np.ndarray
    faces: np.ndarray
    record: dict
    timings: dict
    watertight: bool


def build_geometry(cameras: list[PinholeCamera], masks: list[np.ndarray], images: list[np.ndarray],
                   options: ReconstructOptions, say: Callable[[str], None] = lambda s: None) -> Geometry:
    """Hull, free-space carving, clean-up, photo-consistency and final clean-up, before texturing."""
    timings: dict = {}
    say(f"visual hull from {len(cameras)} views")
    hf = hull_field(cameras, masks, options.hull)
    record: dict = {"views": len(cameras), "hull": {"voxel_mm": hf.voxel_mm, "bounds_mm": hf.bounds.tolist(),
                                                    "timings_s": hf.timings}}
    carve_on = options.carve is not None and options.carve.rounds
    photo_on = options.photo is not None and options.photo.rounds
    greys = [cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0 for img in images] \
        if carve_on or photo_on else []
    if carve_on:
        say("free-space carving")
        carved = carve_free_space(hf, [CarveView(c, g, m) for c, g, m in zip(cameras, greys, masks)], options.carve)
        hf = carved.field
        record["carve"] = carved.rounds
        timings["carve"] = carved.seconds
    t = time.perf_counter()
    verts, faces = field_to_mesh(hf)
    timings["hull"] = hf.timings["total"] + time.perf_counter() - t
    record["hull"]["faces"] = len(faces)
    t = time.perf_counter()
    clean = clean_mesh(verts, faces, options.cleanup)
    timings["cleanup"] = time.perf_counter() - t
    record["cleanup"] = clean.steps
    verts, faces = clean.vertices, clean.faces
    if photo_on:
        say("photo-consistency")
        t = time.perf_counter()
        pviews = [PhotoView(c, g, cv2.dilate(m.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0)
                  for c, g, m in zip(cameras, greys, masks)]
        photo = refine_surface(verts, faces, pviews, options.photo)
        verts, faces = photo.vertices, photo.faces
        record["photo"] = photo.rounds
        timings["photo"] = time.perf_counter() - t
    say("final clean-up")
    t = time.perf_counter()
    final = clean_mesh(verts, faces, options.final)
    record["final"] = final.steps
    timings["final"] = time.perf_counter() - t
    return Geometry(final.vertices, final.faces, record, timings, final.watertight)


__all__ = ["Geometry", "ReconstructOptions", "ReconstructionResult", "ReconstructionError", "build_geometry",
           "read_inputs", "reconstruct_project"]
