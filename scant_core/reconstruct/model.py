"""`scant reconstruct`: masks and poses to a textured mesh in model/, on the CPU.

Stages: visual hull (octree carving) → free-space carving (what the views see
through the hull) → photo-consistency carving (off unless asked for) → clean-up
and decimation → photo-consistency → final clean-up → UV atlas and texture
baked from the EDOF images → model/specimen.{glb,obj,ply} in millimetres, plus model/reconstruction.json
recording what each stage did and how long it took.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, NamedTuple

import cv2
import numpy as np

from ..config import ScanConfig, load_config
from ..geometry import PinholeCamera
from ..project import ProjectPaths, read_image, write_json
from .cleanup import CleanupOptions, clean_mesh
from .carve import CarveOptions, CarveView, carve_free_space
from .hull import HullOptions, ReconstructionError, Silhouette, field_to_mesh, hull_field_from
from .photo import PhotoOptions, PhotoView, refine_surface
from .photo_carve import PhotoCarveOptions, photo_carve
from .working import MATCH_VIEWS, ViewFiles, grey, load_working, read_mask, rgb8, texture_loader, undistort


@dataclass
class ReconstructOptions:
    hull: HullOptions = field(default_factory=HullOptions)
    # Decimated to the final face count *before* the photo step, which only moves vertices: the
    # closed, manifold topology of the cleaned hull is then what the model keeps (decimating a
    # photo-refined surface made non-manifold folds).
    cleanup: CleanupOptions = field(default_factory=CleanupOptions)
    carve: CarveOptions | None = field(default_factory=CarveOptions)  # None: no free-space carving
    # Photo-consistency carving of the carved field's surface voxels (photo_carve.py); rounds 0: off.
    # 4 rounds by default since 2026-12-22: final F +0.016 / +0.017 on the demo's seeds 0 and 5.
    photo_carve: PhotoCarveOptions | None = field(default_factory=lambda: PhotoCarveOptions(rounds=4))
    photo: PhotoOptions | None = field(default_factory=PhotoOptions)  # None: the visual hull only
    final: CleanupOptions = field(default_factory=lambda: CleanupOptions(taubin_steps=4, target_faces=0))
    texture_px: int = 2048
    # "project": the pipeline's edof/ and masks/ (what cameras/cameras.json lists); "ground_truth": a
    # synthetic scan's ground_truth/edof and silhouettes, for benchmarks and tests only (never a fallback).
    inputs: str = "project"
    # The factor the EDOFs and masks are reduced by for the hull, free-space carving and
    # photo-consistency: "auto" from the hull's voxel size (working.py), or an integer (1: full
    # resolution). The texture is always baked from the full-resolution EDOFs.
    working_downsample: int | str = "auto"
    match_views: int = MATCH_VIEWS  # most views free-space carving and photo-consistency compare (0: all)

    @classmethod
    def from_config(cls, config: ScanConfig) -> "ReconstructOptions":
        rc = config.reconstruction
        return cls(hull=HullOptions(resolution=rc.resolution, dilate_px=rc.mask_dilate_px),
                   carve=CarveOptions() if rc.free_space_carving else None,
                   photo=PhotoOptions(rounds=rc.photo_rounds) if rc.photo_rounds else None,
                   photo_carve=PhotoCarveOptions(rounds=rc.photo_carve_rounds),
                   cleanup=CleanupOptions(target_faces=rc.faces), texture_px=rc.texture_px,
                   working_downsample=getattr(rc, "working_downsample", "auto"))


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
                  "mask": paths.gt_silhouette(name) if inputs == "ground_truth" else
                  paths.mask_silhouette(name) if paths.mask_silhouette(name).is_file() else paths.mask(name)}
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


_read_mask = read_mask  # the names before working.py
_rgb8 = rgb8


def reconstruct_project(root: Path, options: ReconstructOptions | None = None,
                        progress: Callable[[str], None] | None = None) -> ReconstructionResult:
    """Build model/specimen.{glb,obj,ply} for a project whose views have masks and cameras.

    The geometry works at the working resolution (``options.working_downsample``, working.py); the
    texture is baked from the full-resolution EDOFs, read one view at a time."""
    from .texture import TextureOptions, TextureSource, bake_texture, write_model

    paths = ProjectPaths(Path(root))
    say = progress or (lambda s: None)
    if options is None:
        options = ReconstructOptions.from_config(load_config(paths.config))
    t0 = time.perf_counter()
    files = [ViewFiles(v.name, v.camera, v.image, v.mask) for v in _views(paths, options.inputs)]
    shading = bool(options.carve is not None and options.carve.rounds or options.photo is not None and options.photo.rounds
                   or options.photo_carve is not None and options.photo_carve.rounds)
    work = load_working(files, options.hull, options.working_downsample, options.match_views, greys=shading, say=say)
    geo = _geometry(work.silhouettes, work.cameras, work.masks, work.greys, options, say,
                    sdf_seconds=work.seconds["distance_fields"])
    verts, faces, record, timings, watertight = geo
    timings["inputs"] = work.seconds["probe"] + work.seconds["read"]
    record["working"] = dict(work.record, read_s=round(work.seconds["read"], 2),
                             probe_s=round(work.seconds["probe"], 2))
    del work, geo  # the working pixels: the texture reads the full-resolution images itself
    say(f"UV atlas and texture from {len(files)} full-resolution views")
    t = time.perf_counter()
    sources = [TextureSource(f.camera, texture_loader(f), f.name) for f in files]
    factor = int(record["working"]["downsample"])
    textured = bake_texture(verts, faces, sources, TextureOptions(size=options.texture_px, depth_downsample=factor))
    timings["texture"] = time.perf_counter() - t
    written = write_model(textured, paths.model_dir)
    timings["total"] = time.perf_counter() - t0
    record.update(faces=len(faces), vertices=len(verts), watertight=watertight,
                  texture={"size": options.texture_px, "coverage": textured.coverage, "views": len(sources),
                           "depth_map_downsample": factor, "atlas": textured.stats.get("atlas"),
                           **({"atlas_fallback": textured.stats["atlas_fallback"]}
                              if "atlas_fallback" in textured.stats else {})},
                  units="mm", timings_s={k: round(v, 2) for k, v in timings.items()},
                  options=json.loads(json.dumps(asdict(options), default=str)))
    written["record"] = write_json(paths.reconstruction_json, record)
    return ReconstructionResult(written, len(verts), len(faces), watertight, len(files), timings, record)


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
        cam, m, img = undistort(v.camera, m, img)
        out_v.append(v if cam is v.camera else _ViewInput(v.name, cam, v.image, v.mask))
        out_m.append(m)
        out_i.append(img)
    return out_v, out_m, out_i


class Geometry(NamedTuple):
    vertices: np.ndarray
    faces: np.ndarray
    record: dict
    timings: dict
    watertight: bool


def build_geometry(cameras: list[PinholeCamera], masks: list[np.ndarray], images: list[np.ndarray],
                   options: ReconstructOptions, say: Callable[[str], None] = lambda s: None) -> Geometry:
    """Hull, free-space carving, clean-up, photo-consistency and final clean-up, before texturing, on
    images and masks in memory at the resolution given (every view compares: no working resolution)."""
    t = time.perf_counter()
    sils = [Silhouette(c, m, options.hull.dilate_px) for c, m in zip(cameras, masks)]
    carve_on = options.carve is not None and options.carve.rounds
    photo_on = options.photo is not None and options.photo.rounds
    peel_on = options.photo_carve is not None and options.photo_carve.rounds
    greys = [grey(img) for img in images] if carve_on or photo_on or peel_on else [None] * len(images)
    return _geometry(sils, cameras, masks, greys, options, say, sdf_seconds=time.perf_counter() - t)


def _geometry(silhouettes: list[Silhouette], cameras: list[PinholeCamera], masks: list[np.ndarray],
              greys: list[np.ndarray], options: ReconstructOptions, say: Callable[[str], None],
              sdf_seconds: float = 0.0) -> Geometry:
    """The hull from every silhouette; carving and photo-consistency on the (matching) views given."""
    timings: dict = {}
    say(f"visual hull from {len(silhouettes)} views")
    hf = hull_field_from(silhouettes, options.hull, sdf_seconds)
    del silhouettes[:]  # the distance fields are the hull's alone
    record: dict = {"views": hf.cells.get("views", len(cameras)),
                    "hull": {"voxel_mm": hf.voxel_mm, "bounds_mm": hf.bounds.tolist(), "timings_s": hf.timings,
                             "distance_field_mb": hf.cells.get("distance_field_mb")}}
    carve_on = options.carve is not None and options.carve.rounds
    photo_on = options.photo is not None and options.photo.rounds
    peel_on = options.photo_carve is not None and options.photo_carve.rounds
    hull_inside = hf.values < 0 if peel_on and options.photo_carve.peel_skins else None
    if carve_on:
        say(f"free-space carving ({len(cameras)} views)")
        carved = carve_free_space(hf, [CarveView(c, g, m) for c, g, m in zip(cameras, greys, masks)], options.carve)
        hf = carved.field
        record["carve"] = carved.rounds
        timings["carve"] = carved.seconds
    if peel_on:
        say(f"photo-consistency carving ({len(cameras)} views)")
        peeled = photo_carve(hf, [CarveView(c, g, m) for c, g, m in zip(cameras, greys, masks)], options.photo_carve,
                             hull_inside)
        del hull_inside
        hf = peeled.field
        record["photo_carve"] = peeled.rounds
        timings["photo_carve"] = peeled.seconds
    t = time.perf_counter()
    verts, faces = field_to_mesh(hf)
    timings["hull"] = hf.timings["total"] + time.perf_counter() - t
    record["hull"]["faces"] = len(faces)
    del hf
    t = time.perf_counter()
    clean = clean_mesh(verts, faces, options.cleanup)
    timings["cleanup"] = time.perf_counter() - t
    record["cleanup"] = clean.steps
    verts, faces = clean.vertices, clean.faces
    if photo_on:
        say(f"photo-consistency ({len(cameras)} views)")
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
