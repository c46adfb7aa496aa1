"""Camera poses from the scanner geometry, and their exports (Meshroom, COLMAP, JSON).

Every view's EDOF image is in the frame of its reference slice (the one focused
nearest the rotation centre), so its camera is the pinhole camera of the gimbal
and slider positions *recorded* for that capture (``x_actual_deg`` ... in the
manifest), never the planned ones and never a guess from file order. Images
are matched to those records through the stack record (``edof/<view>.json``
names the raw files it fused) or, for ground-truth images, through the view
name; either way the recorded angles must agree with the image's view name,
and every view of the manifest must have exactly one image.

``CalibrationCorrection`` holds what pose refinement estimates for the whole
scan (an error in the X home angle, the camera distance and the focal length);
the uncorrected geometry is the identity correction.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .config import ScanConfig, load_config
from .geometry import PinholeCamera, gimbal_camera, reference_slice
from .project import Manifest, ProjectPaths, parse_view_name, slice_name, write_json

ANGLE_TOLERANCE_DEG = 0.05  # recorded vs named angle, beyond the axis's own microstep rounding


class PoseError(ValueError):
    """Images and recorded positions that do not match; the message names the files."""


@dataclass(frozen=True)
class CalibrationCorrection:
    """Corrections to the calibrated geometry, the same for every view of a scan."""

    x_offset_deg: float = 0.0  # added to every recorded X angle (the X home angle's error)
    distance_scale: float = 1.0  # multiplies the pupil-to-rotation-centre distance
    focal_scale: float = 1.0  # multiplies the focal length in pixels

    def is_identity(self) -> bool:
        return self == CalibrationCorrection()


@dataclass
class ViewPose:
    view: str
    x_deg: float  # recorded gimbal pitch (before correction)
    y_deg: float  # recorded yaw
    z_mm: float  # recorded slider position of the reference slice
    camera: PinholeCamera
    image: Path  # relative to the project root
    mask: Path | None = None
    lash_deg: tuple[float, float] = (0.0, 0.0)  # the calibrated backlash taken off X and Y for the camera

    @property
    def mechanics(self) -> tuple[float, float, float]:
        """(x deg, y deg, z mm) where the mechanics were, as far as the calibration knows: the camera's."""
        return self.x_deg - self.lash_deg[0], self.y_deg - self.lash_deg[1], self.z_mm

    def record(self) -> dict:
        return {"view": self.view, "image": str(self.image), "mask": str(self.mask) if self.mask else None,
                "position": {"x_deg": self.x_deg, "y_deg": self.y_deg, "z_mm": self.z_mm},
                **self.camera.to_dict()}


@dataclass
class PoseResult:
    views: list[ViewPose]
    correction: CalibrationCorrection
    source: str  # the image folder: "edof", or "ground_truth/edof" when asked for with inputs="ground_truth"
    config: ScanConfig | None = None
    warnings: list[str] = field(default_factory=list)
    inputs: str = "project"  # "project" (the pipeline's edof/ and masks/) or "ground_truth" (benchmarks, tests)

    def cameras(self) -> dict[str, PinholeCamera]:
        return {v.view: v.camera for v in self.views}


def corrected_model(config: ScanConfig, correction: CalibrationCorrection = CalibrationCorrection()):
    """The calibrated scanner model (``scant calibrate``) under a correction, and its pupil distance
    (at_z0_mm, per_z_mm); None where the configuration has no calibrated model (the ideal gimbal)."""
    geometry = config.hardware.geometry
    if geometry.model is None:
        return None
    from dataclasses import replace

    from .selfcal import GimbalModel

    m = GimbalModel(**geometry.model.parameters)
    m = replace(m, x_offset_deg=m.x_offset_deg + correction.x_offset_deg,
                log_focal=m.log_focal + float(np.log(correction.focal_scale)))
    pd, s = geometry.pupil_distance, correction.distance_scale
    return m, (pd.at_z0_mm * s, pd.per_z_mm * s)


def camera_for_position(config: ScanConfig, x_deg: float, y_deg: float, z_mm: float,
                        correction: CalibrationCorrection = CalibrationCorrection(),
                        size: tuple[int, int] | None = None) -> PinholeCamera:
    """The pinhole camera (specimen frame, mm) of recorded axis positions under a correction: through the
    calibrated scanner model where ``scant calibrate`` wrote one, else the ideal gimbal."""
    try:
        calibrated = corrected_model(config, correction)
        if calibrated is not None:
            m, pupil = calibrated
            return m.camera(config, x_deg, y_deg, z_mm, size, pupil=pupil)
        return gimbal_camera(config, x_deg, y_deg, z_mm, x_offset_deg=correction.x_offset_deg,
                             distance_scale=correction.distance_scale, focal_scale=correction.focal_scale, size=size)
    except ValueError as exc:
        raise PoseError(str(exc)) from None


def _image_for(paths: ProjectPaths, view: str, inputs: str = "project") -> Path:
    """A view's image: the stacked EDOF, or with ``inputs="ground_truth"`` the synthetic truth's. Never
    one for the other: a stage whose output is missing is named, not replaced by perfect inputs."""
    return paths.gt_edof(view) if inputs == "ground_truth" else paths.edof_image(view)


def _mask_for(paths: ProjectPaths, view: str, inputs: str = "project") -> Path:
    """A view's mask as :func:`_image_for` picks its image (it may not exist yet): a superset, as the
    visual hull wants. The project's is masking's silhouette where it wrote one (the mask grown into
    the fainter outline, ``masks/<view>.silhouette.png``), else the mask; the truth's is the
    silhouette (any of 2 x 2 rays), not the coverage >= 1/2 mask."""
    if inputs == "ground_truth":
        return paths.gt_silhouette(view)
    grown = paths.mask_silhouette(view)
    return grown if grown.is_file() else paths.mask(view)


def _reference_record(paths: ProjectPaths, config: ScanConfig, view: str, records: list[dict],
                      stacked: bool = True) -> dict:
    """The manifest record of the capture whose frame the view's image is in: the stack's reference
    slice (``stacked``: the stack record names it), or the scan's reference slice (ground-truth images)."""
    stack_record = paths.edof_record(view)
    if stacked and stack_record.exists():
        try:
            rec = json.loads(stack_record.read_text())
            source = Path(rec["slices"][rec["reference"]]["source"]).name
        except (ValueError, KeyError, IndexError, TypeError) as exc:
            raise PoseError(f"{stack_record}: unreadable stack record ({exc}); rerun `scant process --force`") from None
        match = [r for r in records if Path(r["file"]).name == source]
        if not match:
            raise PoseError(f"{stack_record}: its reference slice {source} is not in manifest.jsonl for view {view}")
        return match[0]
    want = slice_name(reference_slice(config))
    match = [r for r in records if r["slice"] == want]
    if not match:
        raise PoseError(f"manifest.jsonl: view {view} has no capture at the reference slice {want}")
    return match[0]


def estimate_poses(root: Path, correction: CalibrationCorrection = CalibrationCorrection(),
                   config: ScanConfig | None = None, inputs: str = "project") -> PoseResult:
    """One camera per view of a project, from the recorded positions and the calibrated geometry.

    The images and masks are what the pipeline wrote (``edof/``, ``masks/``); a view without its
    EDOF image is refused with the command that makes it. ``inputs="ground_truth"`` reads a synthetic
    scan's ``ground_truth/edof`` and ``ground_truth/silhouettes`` instead, for benchmarks and tests only.
    """
    if inputs not in ("project", "ground_truth"):
        raise ValueError(f"inputs={inputs!r}: 'project' (edof/, masks/) or 'ground_truth' (benchmarks, tests)")
    paths = ProjectPaths(Path(root))

    def listed(files: list[Path]) -> str:
        return ", ".join(paths.relative(f) for f in files[:3]) + (", ..." if len(files) > 3 else "")

    if not paths.manifest.exists():
        raise PoseError(f"{paths.manifest}: missing; a project folder needs the scan's manifest")
    config = config or load_config(paths.config)
    manifest = Manifest(paths.manifest).read()
    by_view: dict[str, list[dict]] = {}
    for r in manifest:
        by_view.setdefault(r["view"], []).append(r)
    if not by_view:
        raise PoseError(f"{paths.manifest}: no captures recorded")
    # Images that no recorded view explains are refused too: they would get no camera.
    strays = sorted(p.name for p in paths.edof_images() if p.stem not in by_view) if inputs == "project" else []
    if strays:
        raise PoseError(f"{paths.edof_dir}: {len(strays)} image(s) with no recorded view in manifest.jsonl "
                        f"({', '.join(strays[:3])}{', ...' if len(strays) > 3 else ''}); remove them or restore "
                        "the manifest")
    missing = [_image_for(paths, v, inputs) for v in by_view if not _image_for(paths, v, inputs).exists()]
    if missing:
        which = (f"view {missing[0].stem}" if len(missing) == 1
                 else f"{len(missing)} of {len(by_view)} views")
        if inputs == "ground_truth":
            raise PoseError(f"{paths.root}: no ground-truth EDOF for {which} ({listed(missing)}); only a "
                            "complete synthetic scan has them")
        off = "" if config.stacking.enabled else " (stacking is off in scan.yaml: turn it on, or put the EDOFs there)"
        raise PoseError(f"{paths.root}: no EDOF for {which} ({listed(missing)}); run `scant process "
                        f"{paths.root}` first{off}")
    views, warnings = [], []
    model = config.hardware.geometry.model
    lash = {a: float((model.backlash.get(a) if model else None) or 0.0) for a in ("x", "y")}
    if any(lash.values()):
        from .calibrate import approach_signs

        signs = approach_signs(manifest)
    else:
        signs = {}
    for view, records in by_view.items():
        image = _image_for(paths, view, inputs)
        ref = _reference_record(paths, config, view, records, stacked=inputs == "project")
        x = float(ref.get("x_actual_deg", ref["x_deg"]))
        y = float(ref.get("y_actual_deg", ref["y_deg"]))
        z = float(ref.get("z_actual_mm", ref["z_mm"]))
        xn, yn = parse_view_name(view)
        dy = (y - yn + 180.0) % 360.0 - 180.0
        hw = config.hardware
        if (abs(x - xn) > ANGLE_TOLERANCE_DEG + 1.0 / hw.x.microsteps_per_unit
                or abs(dy) > ANGLE_TOLERANCE_DEG + 1.0 / hw.y.microsteps_per_unit):
            raise PoseError(f"{image}: named for X={xn:g}, Y={yn:g} but manifest.jsonl records X={x:g}, Y={y:g} "
                            "for its reference capture; the images and the manifest do not belong together")
        size = _image_size(image)
        if size != (config.camera.width_px, config.camera.height_px):
            raise PoseError(f"{image}: {size[0]} x {size[1]} px, but scan.yaml's camera is "
                            f"{config.camera.width_px} x {config.camera.height_px}")
        sx, sy = signs.get((view, ref["slice"]), (0, 0))
        # A calibrated backlash: the load lags the counter by half the play, behind its last move.
        off = (sx * lash["x"] / 2, sy * lash["y"] / 2)
        cam = camera_for_position(config, x - off[0], y - off[1], z, correction, size)
        mask = _mask_for(paths, view, inputs)
        views.append(ViewPose(view, x, y, z, cam, image.relative_to(paths.root),
                              mask.relative_to(paths.root) if mask.exists() else None, off))
    unmasked = [_mask_for(paths, v.view, inputs) for v in views if v.mask is None]
    if unmasked:
        # Poses need no masks; the stages after them do, so the missing stage is named now.
        warnings.append(f"no mask for {len(unmasked)} of {len(views)} views ({listed(unmasked)}): "
                        f"`scant reconstruct` and `--refine` need them; run `scant process {paths.root}`")
    views.sort(key=lambda v: (v.x_deg, v.y_deg))
    source = paths.relative(_image_for(paths, views[0].view, inputs).parent) if views else ""
    return PoseResult(views, correction, source, config, warnings, inputs)


def _image_size(path: Path) -> tuple[int, int]:
    """The image's width and height from its header: decoding every EDOF (a 20 MP 16-bit TIFF is 130 MB,
    and refinement estimates poses several times) cost minutes on a full scan for two numbers. A
    truncated body is reported by the stage that decodes it."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            return im.size
    except (OSError, UnidentifiedImageError, ValueError):
        raise PoseError(f"{path}: unreadable image; re-run `scant process --force` for its view") from None


# ------------------------------------------------------------------ exports


def _pixel_mm(config: ScanConfig) -> float:
    return config.camera.sensor_width_mm / config.camera.width_px


def write_cameras_json(result: PoseResult, path: Path) -> Path:
    cam = result.config.camera
    return write_json(path, {
        "units": "mm",
        "frame": "specimen: pin along +Z through the rotation centre (origin)",
        "convention": "OpenCV/COLMAP: x right, y down, z forward; p_cam = R p_world + t; pixel centres at +0.5",
        "correction": asdict(result.correction),
        "images": result.source,
        "sensor": {"width_mm": cam.sensor_width_mm, "height_mm": cam.sensor_height_mm, "serial": cam.serial,
                   "make": cam.make, "model": cam.model, "focal_length_mm": cam.focal_length_mm},
        "views": [v.record() for v in result.views],
    })


def write_sfm(result: PoseResult, root: Path, path: Path) -> Path:
    """Meshroom / AliceVision ``.sfm``: every value a string, poses locked.

    One intrinsic for the whole scan (one body serial), so AliceVision shares it.
    The focal length is the pinhole one (the lens's image distance at its set
    focus), in mm on the sensor: fx = focalLength / sensorWidth * width. The
    principal point is K's, written as its offset from the image centre (file
    version >= 1.2.1). Lens distortion, where the camera has any, goes in the
    form file version 1.2.7+ uses (type "pinhole" plus a distortionType; the
    older per-model types such as "radial3" are gone from recent AliceVision):
    "radialk3" (k1, k2, k3) for radial-only distortion, "brown" (k1, k2, k3,
    t1, t2, where AliceVision's t1, t2 are OpenCV's p1, p2) with tangential terms.
    """
    cfg = result.config
    cam = cfg.camera
    first = result.views[0].camera
    fx = first.K[0, 0]
    focal_mm = fx * _pixel_mm(cfg)
    s = lambda v: repr(float(v)) if isinstance(v, (float, np.floating)) else str(v)  # noqa: E731
    k1, k2, p1, p2, k3 = (float(d) for d in first.dist)
    if not first.distorted:
        distortion, params = "none", []
    elif p1 == 0.0 and p2 == 0.0:
        distortion, params = "radialk3", [k1, k2, k3]
    else:
        distortion, params = "brown", [k1, k2, k3, p1, p2]
    intrinsic = {
        "intrinsicId": "1", "width": s(first.width), "height": s(first.height),
        "sensorWidth": s(cam.sensor_width_mm), "sensorHeight": s(cam.sensor_height_mm),
        "serialNumber": cam.serial, "type": "pinhole", "initializationMode": "calibrated",
        "initialFocalLength": s(focal_mm), "focalLength": s(focal_mm), "pixelRatio": "1",
        "pixelRatioLocked": "true",
        # K's principal point as an offset from the image centre (AliceVision >= 1.2.1).
        "principalPoint": [s(first.K[0, 2] - first.width / 2.0), s(first.K[1, 2] - first.height / 2.0)],
        "distortionInitializationMode": "calibrated" if first.distorted else "none",
        "distortionParams": [s(d) for d in params], "undistortionOffset": ["0", "0"],
        "undistortionParams": [], "distortionType": distortion, "undistortionType": "none", "locked": "true",
    }
    views, poses = [], []
    for i, v in enumerate(result.views, start=1):
        c = v.camera
        views.append({
            "viewId": str(i), "poseId": str(i), "frameId": str(i), "intrinsicId": "1",
            "path": str((Path(root) / v.image).resolve()), "width": s(c.width), "height": s(c.height),
            "metadata": {"Make": cam.make, "Model": cam.model, "Exif:BodySerialNumber": cam.serial,
                         "Exif:FocalLength": s(cam.focal_length_mm), "AliceVision:SensorWidth": s(cam.sensor_width_mm),
                         "scant:view": v.view},
        })
        # World->camera R, column-major (= camera->world, row-major); centre in the world.
        poses.append({"poseId": str(i), "pose": {"transform": {
            "rotation": [s(x) for x in c.R.flatten(order="F")], "center": [s(x) for x in c.center]},
            "locked": "true"}})
    return write_json(path, {"version": ["1", "2", "8"], "featuresFolders": [], "matchesFolders": [],
                             "views": views, "intrinsics": [intrinsic], "poses": poses})


def rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """w, x, y, z (COLMAP's file order), w >= 0."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    q = np.array([w, x, y, z])
    return -q if q[0] < 0 else q


COLMAP_IMAGE_LIST = "image-list.txt"  # in cameras/colmap/: the images, in COLMAP's order
COLMAP_MASKS = "masks"  # in cameras/colmap/: <image name>.png, as --ImageReader.mask_path wants them


def colmap_order(result: PoseResult) -> list[ViewPose]:
    """The views in the order COLMAP numbers its images: by file name, byte-wise (``std::sort`` of
    the names, which is how ``feature_extractor`` lists a folder and how it reads the image list)."""
    return sorted(result.views, key=lambda v: Path(v.image).name.encode())


def _colmap_camera(cam: PinholeCamera) -> str:
    """COLMAP's camera line for the scan's one camera (ID 1); principal point always from K."""
    fx, fy, cx, cy = cam.K[0, 0], cam.K[1, 1], cam.K[0, 2], cam.K[1, 2]
    k1, k2, p1, p2, k3 = (float(d) for d in cam.dist)
    if not cam.distorted:
        model, params = "PINHOLE", [fx, fy, cx, cy]
    elif k3 == 0.0:
        model, params = "OPENCV", [fx, fy, cx, cy, k1, k2, p1, p2]
    else:  # OPENCV has no k3; FULL_OPENCV's rational model with k4 = k5 = k6 = 0 is OpenCV's five terms
        model, params = "FULL_OPENCV", [fx, fy, cx, cy, k1, k2, p1, p2, k3, 0.0, 0.0, 0.0]
    return f"1 {model} {cam.width} {cam.height} " + " ".join(repr(float(v)) for v in params)


def write_colmap(result: PoseResult, folder: Path, root: Path | None = None) -> dict[str, Path]:
    """COLMAP text model: one camera, one image per view, no points; the image list and (with
    the project ``root``) the masks named as COLMAP reads them.

    The camera is PINHOLE, or OPENCV (FULL_OPENCV where k3 is non-zero) for a distorted lens.
    COLMAP's pixel convention (the top-left pixel's centre at 0.5, 0.5) is this project's, so
    the intrinsics carry over unchanged. Image names are the file names under the image folder
    the poses came from (``result.source``, normally ``edof/``).

    Numbering: COLMAP's ``point_triangulator`` matches the model's images to its database by
    image ID and aborts (``Check failed: existing_image.Name() == image.second.Name()``) when
    they differ. ``feature_extractor`` reads the images in sorted-name order (a folder's files,
    or this image list, which is written sorted), so images are numbered 1..N in that order here,
    not in scan order, and the one camera is camera 1 as with ``--ImageReader.single_camera 1``.
    COLMAP's writer thread can still store an image or two out of order when extraction runs on
    several threads; ``point_triangulator --clear_points 1`` renumbers the model by name against
    the database, which the documented commands (docs/reconstruction.md) use for that reason.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    views = colmap_order(result)
    c0 = views[0].camera
    sizes = {(v.camera.width, v.camera.height, *np.round(v.camera.K[[0, 1, 0, 1], [0, 1, 2, 2]], 9),
              *np.round(np.asarray(v.camera.dist, float), 12)) for v in views}
    if len(sizes) > 1:
        raise PoseError("views have different intrinsics; one COLMAP camera per scan expects one size, focal "
                        "length, principal point and distortion")
    names = [Path(v.image).name for v in views]
    if len(set(names)) < len(names):
        raise PoseError("two views' images share a file name; COLMAP names images by file name")
    out = {"cameras": folder / "cameras.txt", "images": folder / "images.txt", "points3D": folder / "points3D.txt",
           "image list": folder / COLMAP_IMAGE_LIST}
    _write_text(out["cameras"], ["# Camera list with one line of data per camera:",
                                 "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]", "# Number of cameras: 1",
                                 _colmap_camera(c0)])
    lines = ["# Image list with two lines of data per image:",
             "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME", "#   POINTS2D[] as (X, Y, POINT3D_ID)",
             f"# Number of images: {len(views)}",
             "# IDs in COLMAP's order (sorted names, as feature_extractor inserts them), not scan order"]
    for i, (v, name) in enumerate(zip(views, names), start=1):
        q = rotation_to_quaternion(v.camera.R)
        t = v.camera.t
        lines.append(f"{i} {' '.join(repr(float(a)) for a in q)} {' '.join(repr(float(a)) for a in t)} 1 {name}")
        lines.append("")
    _write_text(out["images"], lines)
    _write_text(out["points3D"], ["# 3D point list with one line of data per point:",
                                  "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
                                  "# Number of points: 0"])
    _write_text(out["image list"], names)
    if root is not None:
        out.update(_write_colmap_masks(views, names, Path(root), folder / COLMAP_MASKS))
    return out


def _write_colmap_masks(views: list[ViewPose], names: list[str], root: Path, folder: Path) -> dict[str, Path]:
    """Each view's mask copied to ``<image name>.png`` (``x.tif`` -> ``x.tif.png``), the name
    ``--ImageReader.mask_path`` looks up; scant's masks are white on the specimen, black elsewhere,
    which is COLMAP's convention too (features in black are dropped). Stale copies are removed."""
    import shutil

    wanted = {f"{name}.png": root / v.mask for v, name in zip(views, names) if v.mask and (root / v.mask).is_file()}
    for old in folder.glob("*.png"):
        if old.name not in wanted:
            old.unlink()
    if not wanted:
        return {}
    folder.mkdir(parents=True, exist_ok=True)
    for name, src in wanted.items():
        tmp = folder / (name + ".part")
        shutil.copyfile(src, tmp)
        tmp.replace(folder / name)
    return {"masks": folder}


def _write_text(path: Path, lines: list[str]) -> None:
    tmp = path.with_name(path.name + ".part")
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(path)


def export_poses(root: Path, result: PoseResult) -> dict[str, Path]:
    """cameras/cameras.json, cameras/cameras.sfm and cameras/colmap/ (the model, its image list and
    the masks under COLMAP's names) for a project."""
    paths = ProjectPaths(Path(root))
    written = {"json": write_cameras_json(result, paths.cameras_json),
               "sfm": write_sfm(result, root, paths.cameras_sfm)}
    written.update({f"colmap {k}": p for k, p in write_colmap(result, paths.colmap_dir, paths.root).items()})
    return written


def load_cameras_json(path: Path) -> dict[str, PinholeCamera]:
    """Cameras by view from a cameras.json (this project's or the ground truth's)."""
    try:
        data = json.loads(Path(path).read_text())
        out = {}
        for v in data["views"]:
            c = v.get("camera", v)
            out[v["view"]] = PinholeCamera(K=np.array(c["K"], float), R=np.array(c["R"], float),
                                           t=np.array(c["t"], float), width=int(c["width"]), height=int(c["height"]),
                                           dist=np.array(c.get("dist", [0.0] * 5), float))
        return out
    except FileNotFoundError:
        raise PoseError(f"{path}: missing; run `scant poses` first") from None
    except (ValueError, KeyError, TypeError) as exc:
        raise PoseError(f"{path}: not a cameras file ({exc})") from None


def angle_between(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """Rotation angle (degrees) between two rotation matrices."""
    from scipy.spatial.transform import Rotation

    # From the rotation vector, not acos of the trace: that loses half the digits near zero.
    return math.degrees(Rotation.from_matrix(Ra @ Rb.T).magnitude())
