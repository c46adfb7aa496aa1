"""Typed, versioned scan configuration in physical units.

A scan configuration is one YAML file (``scan.yaml``). Everything is in
physical units (degrees, millimetres, microseconds, milliamps); the hardware
section holds the calibration that turns those units into Tic microsteps, so
that a preset is portable between scanners that differ only in gearing.

Presets are just configuration files. ``load_config`` reports every problem as
one line naming the file, the key and the allowed range.
"""

from __future__ import annotations

import difflib
import math
import re
from enum import Enum
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import BaseModel, Field, ValidationError, model_validator

from .config_base import ConfigError, _Model
# Re-exported: ``scant_core.config`` is the configuration's one namespace.
from .config_hardware import (  # noqa: F401
    MICROSTEP_MODES,
    AxisCalibration,
    AxisKind,
    GeometryModel,
    HardwareConfig,
    HomeDirection,
    PupilDistance,
    ScannerGeometry,
)

SCHEMA_VERSION = 1


# --------------------------------------------------------------------------- camera


class CameraBackend(str, Enum):
    simulated = "simulated"
    gphoto2 = "gphoto2"
    opencv = "opencv"
    spinnaker = "spinnaker"


class WhiteBalance(_Model):
    red: Annotated[float, Field(gt=0, le=8)] = 1.0
    blue: Annotated[float, Field(gt=0, le=8)] = 1.0
    auto: bool = False


class CameraConfig(_Model):
    backend: CameraBackend = CameraBackend.simulated
    make: str = "scant"
    model: str = "Synthetic Camera"
    serial: str = "SIM-0001"
    device: str | None = Field(
        None, description="Backend-specific device: V4L2 index or path, or an image pattern (opencv); "
        "a gphoto2 port such as usb:001,007."
    )
    width_px: Annotated[int, Field(ge=16, le=20000)] = 1024
    height_px: Annotated[int, Field(ge=16, le=20000)] = 768
    sensor_width_mm: Annotated[float, Field(gt=0, le=100)] = 13.1
    sensor_height_mm: Annotated[float, Field(gt=0, le=100)] = 9.825
    pixel_size_um: Annotated[float, Field(gt=0, le=100)] | None = Field(
        None, description="Derived from sensor width / width_px when omitted."
    )
    lens_make: str = "scant"
    lens_model: str = "Synthetic 35 mm macro"
    focal_length_mm: Annotated[float, Field(gt=0, le=2000)] = 35.0
    aperture_f: Annotated[float, Field(ge=0.5, le=128)] = 8.0
    focus_distance_mm: Annotated[float, Field(gt=0, le=10000)] = Field(
        122.5, description="Object distance from the entrance pupil at which the lens is focused."
    )
    exposure_us: Annotated[float, Field(gt=0, le=60e6)] = 20000.0
    exposure_auto: bool = False
    gain_db: Annotated[float, Field(ge=0, le=48)] = 0.0
    gain_auto: bool = False
    gamma: Annotated[float, Field(gt=0, le=4)] = 1.0
    white_balance: WhiteBalance = WhiteBalance()
    bit_depth: Literal[8, 16] = 8
    pixel_format: str | None = Field(None, description="The camera's own name: a FLIR PixelFormat (RGB8, Mono8) "
                                     "or a UVC FOURCC (MJPG, YUYV); None: RGB8 on FLIR, the driver's on UVC.")
    # DSLR settings as the camera spells them (gphoto2 widget names and choice strings, e.g. shutterspeed,
    # aperture or f-number, iso, whitebalance, imageformat); the nearest offered choice is taken.
    dslr: dict[str, str] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _optics(self) -> "CameraConfig":
        if self.focus_distance_mm <= self.focal_length_mm:
            raise ValueError(
                f"focus_distance_mm ({self.focus_distance_mm:g}) must exceed focal_length_mm "
                f"({self.focal_length_mm:g}): nothing would be in focus"
            )
        if self.pixel_size_um is not None:
            derived = self.sensor_width_mm * 1000.0 / self.width_px
            if abs(derived - self.pixel_size_um) > 0.05 * derived:
                raise ValueError(
                    f"pixel_size_um ({self.pixel_size_um:g}) disagrees with sensor_width_mm/width_px "
                    f"({derived:.3f} um): allowed within 5 %"
                )
        return self

    @property
    def pixel_mm(self) -> float:
        if self.pixel_size_um is not None:
            return self.pixel_size_um / 1000.0
        return self.sensor_width_mm / self.width_px

    @property
    def image_distance_mm(self) -> float:
        """Lens-to-sensor distance for the set focus (thin lens)."""
        f, u = self.focal_length_mm, self.focus_distance_mm
        return f * u / (u - f)

    @property
    def magnification(self) -> float:
        """Magnification of the in-focus plane."""
        return self.focal_length_mm / (self.focus_distance_mm - self.focal_length_mm)

    @property
    def focal_length_35mm(self) -> int:
        # As EXIF writers do: floor(36 * f / sensor width).
        return int(math.floor(36.0 * self.focal_length_mm / self.sensor_width_mm))


def parse_shutter_us(text) -> float | None:
    """A shutter speed as cameras write it ('1/50', '0.0200s', '30') in microseconds; None for 'bulb'."""
    if text is None:
        return None
    s = str(text).strip().lower().rstrip("s").strip()
    m = re.fullmatch(r"(\d+)\s*/\s*(\d+)", s)
    try:
        seconds = int(m[1]) / int(m[2]) if m else float(s)
    except (ValueError, ZeroDivisionError):
        return None
    return seconds * 1e6


# --------------------------------------------------------------------------- scan ranges


class AngleRange(_Model):
    min_deg: Annotated[float, Field(ge=-3600, le=3600)]
    max_deg: Annotated[float, Field(ge=-3600, le=3600)]
    step_deg: Annotated[float, Field(gt=0, le=360)]

    @model_validator(mode="after")
    def _order(self) -> "AngleRange":
        if self.min_deg > self.max_deg:
            raise ValueError(f"min_deg ({self.min_deg:g}) must not exceed max_deg ({self.max_deg:g})")
        return self

    def values(self, wrap_full_turn: bool = False) -> list[float]:
        return _range_values(self.min_deg, self.max_deg, self.step_deg, 360.0 if wrap_full_turn else None)


class LinearRange(_Model):
    min_mm: Annotated[float, Field(ge=-10000, le=10000)]
    max_mm: Annotated[float, Field(ge=-10000, le=10000)]
    step_mm: Annotated[float, Field(gt=0, le=10000)]

    @model_validator(mode="after")
    def _order(self) -> "LinearRange":
        if self.min_mm > self.max_mm:
            raise ValueError(f"min_mm ({self.min_mm:g}) must not exceed max_mm ({self.max_mm:g})")
        return self

    def values(self) -> list[float]:
        return _range_values(self.min_mm, self.max_mm, self.step_mm, None)


def _range_values(lo: float, hi: float, step: float, period: float | None) -> list[float]:
    n = int(math.floor((hi - lo) / step + 1e-9)) + 1
    vals = [round(lo + i * step, 6) for i in range(n)]
    # A full turn of yaw would photograph the first view twice.
    if period is not None and len(vals) > 1 and abs((vals[-1] - vals[0]) - period) < 1e-6:
        vals = vals[:-1]
    return vals


class ScanRanges(_Model):
    x: AngleRange = AngleRange(min_deg=-30.0, max_deg=30.0, step_deg=30.0)
    y: AngleRange = AngleRange(min_deg=0.0, max_deg=360.0, step_deg=45.0)
    z: LinearRange = LinearRange(min_mm=-64.0, max_mm=-36.0, step_mm=2.8)
    settle_s: Annotated[float, Field(ge=0, le=60)] = Field(
        0.5, description="Wait after each move before the capture, for the gimbal's vibration to die down.")
    stagger_y: bool = Field(
        False, description="Turn each X row's yaws on by a share of the Y step (row k of n by k/n steps): "
        "three rows of eight yaws then look from 24 directions round the specimen instead of 8.")


# --------------------------------------------------------------------------- processing options


class StackingOptions(_Model):
    enabled: bool = True
    drop_blurred_slices: bool = True
    # "auto": derived from the stack's own sharpness statistics.
    sharpness_threshold: float | Literal["auto"] = "auto"
    additional_sharpening: bool = False


# The reference scanner worked at 1500 x 1500; its pixel sizes become fractions of that.
REFERENCE_MASK_AREA_PX = 1500 * 1500


class MaskingOptions(_Model):
    """Background removal (see docs/masking.md); sizes are fractions of the image area."""

    enabled: bool = True
    detector: Literal["threshold", "forest", "structured"] = Field(
        "threshold", description="threshold: outline where the smoothed distance from the dome passes the "
        "threshold (the default: on the varied benchmark worlds as good as the forest, and faster; "
        "docs/masking.md); forest: the edge forest shipped with scant; structured: OpenCV's structured edge "
        "detector, which needs structured_model.")
    structured_model: str | None = Field(None, description="Path to an OpenCV structured-edge model (.yml.gz).")
    background: Literal["auto", "dome", "chroma"] = Field(
        "auto", description="dome: the illumination dome (a pixel's largest channel difference); chroma: a green "
        "or blue screen (shadows keep its colour and stay background); auto: chroma when the fitted background "
        "is saturated.")
    clahe_clip: Annotated[float, Field(gt=0, le=40)] = 1.0
    clahe_tiles: Annotated[int, Field(ge=1, le=64)] = 7
    threshold: float | Literal["auto"] = Field(
        "auto", description="Relative colour distance from the dome above which a pixel is specimen; "
        "auto: from the background's own noise.")
    min_speck_fraction: Annotated[float, Field(ge=0, le=0.1)] = 2e-5
    min_hole_fraction: Annotated[float, Field(ge=0, le=0.1)] = 2e-5
    work_px: Annotated[int, Field(ge=256, le=8192)] = Field(
        1280, description="Long side at which the outline is traced; the mask itself is full resolution.")
    edge_fraction: Annotated[float, Field(gt=0, lt=1)] = Field(
        0.5, description="Share of the neighbouring contrast an outline pixel must reach, in linear light "
        "(camera.gamma): 0.5 puts the outline at half coverage, the ground truth's (docs/masking.md); 0.3 keeps "
        "a quarter-covered pixel at a leg's side.")
    silhouette_fraction: Annotated[float, Field(ge=0, lt=1)] = Field(
        0.3, description="The share for masks/<view>.silhouette.png: the mask grown into the fainter outline "
        "touching it, a superset the visual hull and the poses read (a leg under half a pixel wide is not in the "
        "mask at 0.5); 0: not written.")
    rim_max_sine: Annotated[float, Field(ge=0, le=1)] = Field(
        0.03, description="A part at the frame's edge, apart from the specimen, darker than the dome and of its "
        "colour within this (sine of the colour angle) is the dome's rim in shadow, not specimen; 0: off.")
    jpeg_quality: Annotated[int, Field(ge=50, le=100)] = 95

    @model_validator(mode="before")
    @classmethod
    def _legacy(cls, data):
        # Version-1 files written before masking existed used the reference scanner's keys.
        if isinstance(data, dict):
            data = dict(data)
            for key in ("threshold_min", "threshold_max"):
                data.pop(key, None)
            for old, new in (("min_artifact_white_px", "min_speck_fraction"),
                             ("min_artifact_black_px", "min_hole_fraction")):
                if old in data:
                    data.setdefault(new, float(data.pop(old)) / REFERENCE_MASK_AREA_PX)
        return data

    @model_validator(mode="after")
    def _detector(self) -> "MaskingOptions":
        if self.detector == "structured" and not self.structured_model:
            raise ValueError("detector 'structured' needs structured_model: the path to a model file")
        if isinstance(self.threshold, float) and not 0 < self.threshold < 1:
            raise ValueError(f"threshold {self.threshold:g} must be between 0 and 1 (relative distance), or auto")
        return self


class ReconstructionOptions(_Model):
    """What `scant reconstruct` builds (see docs/reconstruction.md)."""

    resolution: Annotated[int, Field(ge=32, le=1024)] = Field(
        384, description="Visual-hull cells along the specimen's longest side (rounded up to 16 x 2^k: 384 -> 512).")
    mask_dilate_px: Annotated[int, Field(ge=0, le=10)] = Field(
        1, description="Masks are grown by this much first: a missed pixel would cut real geometry away.")
    free_space_carving: bool = Field(
        True, description="Carve what the views see through the hull (concavities no silhouette shows).")
    photo_rounds: Annotated[int, Field(ge=0, le=10)] = Field(
        4, description="Photo-consistency rounds after the hull (0: the visual hull only).")
    photo_carve_rounds: Annotated[int, Field(ge=0, le=20)] = Field(
        4, description="Photo-consistency carving of the carved volume's surface voxels, layers (0: off; "
        "4 gained F 0.016-0.017 on the demo's seeds 0 and 5, docs/reconstruction.md).")
    faces: Annotated[int, Field(ge=1000, le=2_000_000)] = Field(
        60_000, description="Faces of the final mesh (decimated); the UV atlas time grows with it.")
    texture_px: Annotated[int, Field(ge=256, le=16384)] = Field(2048, description="Texture atlas side.")
    working_downsample: Literal["auto"] | Annotated[int, Field(ge=1, le=32)] = Field(
        "auto", description="Factor the EDOFs and masks are reduced by for the hull, free-space carving and "
        "photo-consistency: 'auto' from the voxel size (at least 3 working pixels a voxel: 1 up to 2 MP, 3 at "
        "20 MP); 1: full resolution. The texture is always baked from the full-resolution EDOFs.")


class MetadataOptions(_Model):
    write_exif: bool = True
    extra: dict[str, str] = Field(default_factory=dict, description="Further EXIF tags, written as given.")


class SimulationOptions(_Model):
    """What the synthetic scanner puts in front of the simulated camera."""

    scene: Literal["arthropod", "gauge_blocks", "charuco"] = "arthropod"  # charuco: a calibration board
    seed: int = 0
    scanner: Literal["ideal", "realistic"] = "ideal"  # realistic: synthetic/imperfections.py, drawn per seed
    scanner_seed: int | None = None  # the imperfections' seed (default: seed)
    length_mm: Annotated[float, Field(gt=1, le=80)] = 20.0
    wings: bool = True
    full_well_e: Annotated[float, Field(gt=10, le=1e6)] = 12000.0
    read_noise_e: Annotated[float, Field(ge=0, le=1000)] = 4.0
    # Exposure (us) at which a white surface reaches the full well at 0 dB.
    exposure_for_full_well_us: Annotated[float, Field(gt=0)] = 40000.0
    # The dome behind the specimen, relative to a white Lambertian surface, and its
    # top-to-bottom brightness change (varied when the edge forest is trained).
    dome_radiance: Annotated[float, Field(gt=0, le=2)] = 0.8
    dome_gradient: Annotated[float, Field(ge=-0.5, le=0.5)] = 0.04


class ScanConfig(_Model):
    schema_version: int = SCHEMA_VERSION
    project_name: str = "specimen"
    hardware: HardwareConfig = Field(default_factory=HardwareConfig)
    camera: CameraConfig = CameraConfig()
    scan: ScanRanges = ScanRanges()
    stacking: StackingOptions = StackingOptions()
    masking: MaskingOptions = MaskingOptions()
    metadata: MetadataOptions = MetadataOptions()
    reconstruction: ReconstructionOptions = ReconstructionOptions()
    simulation: SimulationOptions = SimulationOptions()

    @model_validator(mode="after")
    def _ranges_within_limits(self) -> "ScanConfig":
        problems = []
        for axis, rng, lo_key, hi_key in (
            ("x", self.scan.x, "min_deg", "max_deg"),
            ("y", self.scan.y, "min_deg", "max_deg"),
            ("z", self.scan.z, "min_mm", "max_mm"),
        ):
            cal: AxisCalibration = getattr(self.hardware, axis)
            for key in (lo_key, hi_key):
                v = getattr(rng, key)
                if not cal.allows(v):
                    problems.append(
                        f"scan.{axis}.{key}: {v:g} is outside hardware.{axis} soft limits "
                        f"(allowed range {cal.range_text()})"
                    )
        if problems:
            raise ValueError("\n".join(problems))  # one line each; they name their own keys
        return self

    # Views in scan order: X outer, Y inner; Y keeps its sign and unit in names.
    def views(self) -> list[tuple[float, float]]:
        xs, ys = self.scan.x.values(), self.scan.y.values(wrap_full_turn=True)
        if not self.scan.stagger_y or len(xs) < 2 or len(ys) == len(self.scan.y.values()):  # a full turn only
            return [(x, y) for x in xs for y in ys]
        step = self.scan.y.step_deg / len(xs)
        return [(x, round((y + k * step) % 360.0, 6)) for k, x in enumerate(xs) for y in ys]

    def slices(self) -> list[float]:
        return self.scan.z.values()


# --------------------------------------------------------------------------- YAML I/O

# schema_version -> function upgrading a raw dict to version + 1.
MIGRATIONS: dict[int, Any] = {}


def _upgrade(raw: dict, source: str) -> dict:
    version = raw.get("schema_version", SCHEMA_VERSION)
    if not isinstance(version, int):
        raise ConfigError([f"{source}: schema_version: must be an integer (got {version!r})"])
    if version > SCHEMA_VERSION:
        raise ConfigError(
            [f"{source}: schema_version: {version} is newer than this scant understands "
             f"(allowed range 1..{SCHEMA_VERSION}); upgrade scant"]
        )
    while version < SCHEMA_VERSION:
        if version not in MIGRATIONS:
            raise ConfigError([f"{source}: schema_version: {version} is not supported (allowed range 1..{SCHEMA_VERSION})"])
        raw = MIGRATIONS[version](raw)
        version += 1
        raw["schema_version"] = version
    return raw


def _model_at(loc: tuple) -> type[BaseModel] | None:
    """The model class that holds the field at ``loc[:-1]`` (for key suggestions)."""
    model: Any = ScanConfig
    for part in loc[:-1]:
        field = model.model_fields.get(part) if isinstance(part, str) else None
        if field is None:
            return None
        ann = field.annotation
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            model = ann
        else:
            return None
    return model


def _format_error(err: dict, source: str) -> str:
    loc = tuple(p for p in err["loc"] if not (isinstance(p, str) and p.startswith("function-")))
    key = ".".join(str(p) for p in loc) or "(top level)"
    msg = err["msg"].removeprefix("Value error, ")
    if err["type"] == "extra_forbidden":
        model = _model_at(loc)
        hint = ""
        if model is not None:
            close = difflib.get_close_matches(str(loc[-1]), list(model.model_fields), n=1)
            hint = f" (did you mean {close[0]}?)" if close else f" (allowed keys: {', '.join(model.model_fields)})"
        return f"{source}: {key}: unknown key{hint}"
    if not loc:  # whole-document checks name their keys themselves
        return "\n".join(f"{source}: {line}" for line in msg.splitlines())
    got = err.get("input")
    got_text = "" if err["type"] == "missing" or isinstance(got, dict) else f" (got {got!r})"
    return f"{source}: {key}: {msg}{got_text}"


def validate_config(raw: Any, source: str = "<config>") -> ScanConfig:
    """Validate a parsed mapping; errors become one line each naming source and key."""
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        raise ConfigError([f"{source}: top level must be a mapping of sections (got {type(raw).__name__})"])
    raw = _upgrade(dict(raw), source)
    try:
        return ScanConfig.model_validate(raw)
    except ValidationError as exc:
        raise ConfigError([line for e in exc.errors() for line in _format_error(e, source).splitlines()]) from None


def load_config(path: str | Path) -> ScanConfig:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError([f"{path}: no such file; create one with 'scant config init -o {path}'"]) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError([f"{path}: cannot be read ({exc})"]) from None
    try:
        raw = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f":{mark.line + 1}:{mark.column + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ConfigError([f"{path}{where}: not valid YAML: {problem}"]) from None
    return validate_config(raw, str(path))


def config_to_dict(config: ScanConfig) -> dict:
    return config.model_dump(mode="json")


def dump_config(config: ScanConfig) -> str:
    return yaml.safe_dump(config_to_dict(config), sort_keys=False, allow_unicode=True)


def save_config(config: ScanConfig, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(dump_config(config), encoding="utf-8")
    tmp.replace(path)  # atomic: a crash never leaves half a config
    return path
