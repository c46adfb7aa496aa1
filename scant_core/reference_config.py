"""Import of the reference scanner's (scAnt's) YAML configuration.

The reference file stores axis ranges in raw Tic microsteps and has no
calibration section. Its calibration is taken as given: 200-step motors at
1/8 microstepping (1600 microsteps per revolution), X homed at the switch with
the arm level at 190 microsteps (so the switch sits 42.75 deg below level),
Y direct drive, Z on a 4 mm lead screw (40,000 microsteps is about 10 cm),
and the 13.1 mm wide sensor of the FLIR Blackfly S 20 MP camera. Everything
the file does not say is reported as an assumption.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from .config import (
    AxisCalibration,
    AxisKind,
    CameraBackend,
    ConfigError,
    HardwareConfig,
    HomeDirection,
    REFERENCE_MASK_AREA_PX,
    ScanConfig,
    parse_shutter_us,
    validate_config,
)

REFERENCE_MICROSTEPS = 8
REFERENCE_FULL_STEPS = 200
REFERENCE_X_LEVEL_STEPS = 190
REFERENCE_Z_LEAD_MM = 4.0
REFERENCE_SENSOR = {"width_mm": 13.1, "width_px": 5472, "height_px": 3648}
REFERENCE_CURRENT_MA = {"x": 174, "y": 174, "z": 343}
REFERENCE_FOCAL_MM = 35.0

SECTIONS = ("general", "camera_settings", "scanner_settings", "stacking", "masking", "exif_data")
# Keys of the reference's sections that have no counterpart here, and why (reported, never an error).
UNUSED = {
    "stacking.display_focus_check": "a live preview in scAnt's GUI",
    "stacking.stacking_method": "scant has one stacker (docs/stacking.md)",
    "masking.mask_thresh_min": "scant masks by distance from a fitted dome, not a colour range",
    "masking.mask_thresh_max": "scant masks by distance from a fitted dome, not a colour range",
    "masking.masking_focus_threshold": "scant masks by distance from a fitted dome and outline edges",
    "masking.masking_saturation_threshold": "scant masks by distance from a fitted dome and outline edges",
}


@dataclass
class ReferenceImport:
    config: ScanConfig
    assumptions: list[str] = field(default_factory=list)  # what the file does not say, filled in
    not_imported: list[str] = field(default_factory=list)  # what the file says that scant does not use


def reference_hardware() -> HardwareConfig:
    """The reference scanner's calibration, in this project's terms."""
    deg_per_step = 360.0 / (REFERENCE_FULL_STEPS * REFERENCE_MICROSTEPS)
    x_home = -REFERENCE_X_LEVEL_STEPS * deg_per_step
    mm_per_step = REFERENCE_Z_LEAD_MM / (REFERENCE_FULL_STEPS * REFERENCE_MICROSTEPS)
    common = dict(full_steps_per_rev=REFERENCE_FULL_STEPS, microsteps=REFERENCE_MICROSTEPS)
    return HardwareConfig(
        x=AxisCalibration(kind=AxisKind.rotary, has_limit_switch=True, home_direction=HomeDirection.reverse,
                          home_position=x_home, soft_min=x_home, soft_max=x_home + 450 * deg_per_step,
                          current_ma=REFERENCE_CURRENT_MA["x"], **common),
        y=AxisCalibration(kind=AxisKind.rotary, current_ma=REFERENCE_CURRENT_MA["y"], **common),
        z=AxisCalibration(kind=AxisKind.linear, lead_mm=REFERENCE_Z_LEAD_MM, has_limit_switch=True,
                          home_direction=HomeDirection.forward, home_position=0.0,
                          soft_min=-45000 * mm_per_step, soft_max=0.0, max_speed=5.0, acceleration=20.0,
                          current_ma=REFERENCE_CURRENT_MA["z"], **common),
    )


def _given(section: dict, key: str):
    """A value the file sets: scAnt writes '' (and YAML ~) for a setting the camera type has not."""
    v = section.get(key)
    return None if v is None or (isinstance(v, str) and not v.strip()) else v


def _num(section: dict, key: str, source: str, where: str):
    v = section.get(key)
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ConfigError([f"{source}: {where}.{key}: must be a number (got {v!r})"])
    return v


def _first_float(v) -> float | None:
    if v is None:
        return None
    m = re.search(r"[-+]?\d+(?:\.\d+)?", str(v))
    return float(m[0]) if m else None


def import_reference_config(path: str | Path) -> ReferenceImport:
    path = Path(path)
    source = str(path)
    try:
        raw = yaml.safe_load(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError([f"{source}: no such file"]) from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f":{mark.line + 1}:{mark.column + 1}" if mark is not None else ""
        raise ConfigError([f"{source}{where}: not valid YAML: {getattr(exc, 'problem', exc)}"]) from None
    if not isinstance(raw, dict) or "scanner_settings" not in raw:
        raise ConfigError([f"{source}: not a reference scanner config (no scanner_settings section; "
                           f"expected sections {', '.join(SECTIONS)})"])
    notes: list[str] = []
    skipped: list[str] = []
    # Newer scAnt versions add sections (the dev branch's `flash`): named, not refused.
    for k in (k for k in raw if k not in SECTIONS):
        value = raw[k]
        keys = f" ({', '.join(map(str, value))})" if isinstance(value, dict) and value else ""
        skipped.append(f"{k}{keys}: a section scant does not know (a newer scAnt?)")
    hw = reference_hardware()
    general = raw.get("general") or {}
    cam_in = raw.get("camera_settings") or {}
    ss = raw["scanner_settings"] or {}
    exif = raw.get("exif_data") or {}

    # --- scan ranges from microsteps
    ranges = {}
    for axis, unit in (("x", "deg"), ("y", "deg"), ("z", "mm")):
        cal = getattr(hw, axis)
        lo, hi, step = (_num(ss, f"{axis}_{k}", source, "scanner_settings") for k in ("min", "max", "step"))
        if step <= 0:
            raise ConfigError([f"{source}: scanner_settings.{axis}_step: must be > 0 microsteps (got {step})"])
        if lo > hi:
            raise ConfigError([f"{source}: scanner_settings.{axis}_min: {lo} exceeds {axis}_max {hi}"])
        ranges[axis] = {
            f"min_{unit}": round(cal.from_microsteps(lo), 6),
            f"max_{unit}": round(cal.from_microsteps(hi), 6),
            f"step_{unit}": round(step / cal.microsteps_per_unit, 6),
        }

    # --- camera
    camera_type = str(general.get("camera_type", "FLIR")).upper()
    backend = CameraBackend.spinnaker if camera_type == "FLIR" else CameraBackend.gphoto2
    focal = _first_float(exif.get("FocalLength")) or REFERENCE_FOCAL_MM
    if exif.get("FocalLength") is None:
        notes.append(f"focal length not given: assumed {REFERENCE_FOCAL_MM:g} mm")
    w_mm = REFERENCE_SENSOR["width_mm"]
    h_mm = w_mm * REFERENCE_SENSOR["height_px"] / REFERENCE_SENSOR["width_px"]
    camera = {
        "backend": backend.value,
        "make": str(exif.get("Make") or ("FLIR" if backend is CameraBackend.spinnaker else "unknown")),
        "model": str(exif.get("Model") or general.get("camera_model") or "unknown"),
        "serial": str(exif.get("CameraSerialNumber") or exif.get("SerialNumber") or ""),
        "width_px": REFERENCE_SENSOR["width_px"], "height_px": REFERENCE_SENSOR["height_px"],
        "sensor_width_mm": w_mm, "sensor_height_mm": round(h_mm, 4),
        "lens_make": str(exif.get("LensManufacturer") or ""),
        "lens_model": str(exif.get("LensModel") or exif.get("Lens") or ""),
        "focal_length_mm": focal,
        "exposure_auto": bool(_given(cam_in, "exposure_auto") or False),
        "gain_auto": bool(_given(cam_in, "gain_auto") or False),
    }
    sensor = (f"sensor assumed {w_mm} x {h_mm:.2f} mm, {REFERENCE_SENSOR['width_px']} x "
              f"{REFERENCE_SENSOR['height_px']} px (FLIR Blackfly S 20 MP)")
    if backend is CameraBackend.gphoto2:  # the reference stores no sensor for a DSLR either
        sensor += (f" for a DSLR ({camera['model']}): set camera.width_px, height_px, sensor_width_mm and "
                   f"sensor_height_mm to the camera's")
    notes.append(sensor)
    if _given(cam_in, "exposure_time") is not None:
        camera["exposure_us"] = float(_num(cam_in, "exposure_time", source, "camera_settings"))
    elif parse_shutter_us(_given(cam_in, "shutterspeed")):
        camera["exposure_us"] = parse_shutter_us(_given(cam_in, "shutterspeed"))
    if _given(cam_in, "gain_level") is not None:
        camera["gain_db"] = float(_num(cam_in, "gain_level", source, "camera_settings"))
    if _given(cam_in, "gamma") is not None:
        camera["gamma"] = float(_num(cam_in, "gamma", source, "camera_settings"))
    wb = {}
    if _given(cam_in, "balance_ratio_red") is not None:
        wb["red"] = float(_num(cam_in, "balance_ratio_red", source, "camera_settings"))
    if _given(cam_in, "balance_ratio_blue") is not None:
        wb["blue"] = float(_num(cam_in, "balance_ratio_blue", source, "camera_settings"))
    if wb:
        camera["white_balance"] = wb
    if _first_float(_given(cam_in, "aperture")):
        camera["aperture_f"] = _first_float(_given(cam_in, "aperture"))
    dslr = {k: str(_given(cam_in, k)) for k in ("shutterspeed", "aperture", "iso", "whitebalance", "compression")
            if _given(cam_in, k) is not None}
    if dslr:
        camera["dslr"] = dslr

    # --- geometry: the reference file has none. Put the rotation centre in
    # focus at the middle of the Z range, the best guess a scan implies.
    focus = 122.5
    z_mid = 0.5 * (ranges["z"]["min_mm"] + ranges["z"]["max_mm"])
    per_z = -1.0
    geometry = {
        "pupil_distance": {"at_z0_mm": round(focus - per_z * z_mid, 6), "per_z_mm": per_z},
        "calibrated": False,
    }
    camera["focus_distance_mm"] = focus
    notes.append(f"scanner geometry not in the file: assumed the rotation centre is in focus at "
                 f"z = {z_mid:g} mm (focus distance {focus:g} mm); calibrate before reconstructing")

    stacking_in = raw.get("stacking") or {}
    masking_in = raw.get("masking") or {}
    for section, values in (("stacking", stacking_in), ("masking", masking_in)):
        for key in values:
            if f"{section}.{key}" in UNUSED:
                skipped.append(f"{section}.{key} = {values[key]!r}: {UNUSED[section + '.' + key]}")
    threshold = stacking_in.get("threshold", 10.0)
    stacking = {
        "enabled": bool(stacking_in.get("stack_images", True)),
        "drop_blurred_slices": bool(stacking_in.get("threshold_images", True)),
        "sharpness_threshold": float(threshold) if isinstance(threshold, (int, float)) else "auto",
        "additional_sharpening": bool(stacking_in.get("additional_sharpening", False)),
    }
    masking = {
        "enabled": bool(masking_in.get("mask_images", True)),
        # Its colour-range thresholds (mask_thresh_min/max) have no counterpart: scant
        # measures distance from a fitted dome background instead.
        "min_hole_fraction": int(masking_in.get("min_artifact_size_black", 1000)) / REFERENCE_MASK_AREA_PX,
        "min_speck_fraction": int(masking_in.get("min_artifact_size_white", 2000)) / REFERENCE_MASK_AREA_PX,
    }
    extra = {}
    f35 = exif.get("FocalLengthIn35mmFormat")
    if f35 is not None:
        expected = int(math.floor(36.0 * focal / w_mm))
        if _first_float(f35) is not None and int(_first_float(f35)) != expected:
            notes.append(f"exif_data.FocalLengthIn35mmFormat {f35} differs from floor(36 f / sensor width) "
                         f"= {expected}; the derived value is used")
    for key in ("SerialNumber", "Lens"):
        if exif.get(key) is not None:
            extra[key] = str(exif[key])

    doc = {
        "schema_version": 1,
        "project_name": str(general.get("project_name") or path.stem.removesuffix("_config")),
        "hardware": hw.model_dump(mode="json") | {"geometry": geometry},
        "camera": camera,
        "scan": ranges,
        "stacking": stacking,
        "masking": masking,
        "metadata": {"write_exif": True, "extra": extra},
    }
    return ReferenceImport(validate_config(doc, source), notes, skipped)
