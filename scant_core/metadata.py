"""Camera metadata in EDOF images and cut-outs, written with exiftool, synchronously.

Reconstruction tools group images by camera body and read the focal length
from EXIF: one body serial number across a scan lets Meshroom and COLMAP
share one set of intrinsics. AliceVision takes the sensor width from its
camera database by Make/Model, which has no entry for a scanner camera, and
otherwise estimates it from ``FocalLengthIn35mmFormat``; the focal-plane
resolution tags carry it exactly, and ``cameras/cameras.sfm`` states it
outright. exiftool writes each file to a temporary copy and renames it, and
the stage counts a view done only after exiftool returned: nothing downstream
can read a half-tagged file (the reference scanner's race).
"""

from __future__ import annotations

import json
import math
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

from .config import CameraConfig

EXIFTOOL = "exiftool"


class MetadataError(RuntimeError):
    pass


def focal_length_35mm(focal_mm: float, sensor_width_mm: float) -> int:
    """The reference scanner's rule: floor(36 f / sensor width)."""
    return int(math.floor(36.0 * focal_mm / sensor_width_mm))


def iso_from_gain(gain_db: float) -> int:
    """Machine-vision gain as an ISO speed: 0 dB is ISO 100, every 6 dB doubles it."""
    return int(round(100.0 * 10.0 ** (gain_db / 20.0)))


@dataclass
class CameraMetadata:
    make: str
    model: str
    serial: str
    lens_make: str
    lens_model: str
    focal_length_mm: float
    sensor_width_mm: float
    sensor_height_mm: float
    pixel_pitch_mm: float
    aperture_f: float
    exposure_us: float
    gain_db: float
    iso: int | None = None
    software: str = "scant"

    @classmethod
    def from_camera(cls, cam: CameraConfig, exposure_us: float | None = None,
                    gain_db: float | None = None) -> "CameraMetadata":
        iso = None
        if cam.dslr.get("iso", "").isdigit():
            iso = int(cam.dslr["iso"])
        return cls(cam.make, cam.model, cam.serial, cam.lens_make, cam.lens_model, cam.focal_length_mm,
                   cam.sensor_width_mm, cam.sensor_height_mm,
                   cam.pixel_size_um / 1000.0 if cam.pixel_size_um else cam.sensor_width_mm / cam.width_px,
                   cam.aperture_f, exposure_us if exposure_us is not None else cam.exposure_us,
                   gain_db if gain_db is not None else cam.gain_db, iso)

    def tags(self, extra: dict[str, str] | None = None) -> dict[str, str]:
        # Pixels per cm on the sensor, from the pixel pitch: an EDOF image cropped to the area
        # every slice covers has fewer pixels but the same pitch.
        res = 10.0 / self.pixel_pitch_mm
        tags = {
            "EXIF:Make": self.make, "EXIF:Model": self.model,
            "EXIF:SerialNumber": self.serial,  # BodySerialNumber (0xa431)
            "EXIF:LensMake": self.lens_make, "EXIF:LensModel": self.lens_model,
            "EXIF:FocalLength": f"{self.focal_length_mm:g}",
            "EXIF:FocalLengthIn35mmFormat": str(focal_length_35mm(self.focal_length_mm, self.sensor_width_mm)),
            "EXIF:FNumber": f"{self.aperture_f:g}",
            "EXIF:ExposureTime": f"{self.exposure_us / 1e6:.9g}",
            "EXIF:ISO": str(self.iso if self.iso is not None else iso_from_gain(self.gain_db)),
            "EXIF:FocalPlaneXResolution": f"{res:.6g}", "EXIF:FocalPlaneYResolution": f"{res:.6g}",
            "EXIF:FocalPlaneResolutionUnit": "3",  # cm
            "EXIF:Software": self.software,
            # Older tools read the body serial from the XMP aux namespace, and lenses from it too.
            "XMP-aux:SerialNumber": self.serial, "XMP-aux:Lens": self.lens_model,
            "XMP-exif:GainControl": "None" if self.gain_db == 0 else "Low gain up",
            "XMP-dc:Description": json.dumps({"sensor_width_mm": self.sensor_width_mm,
                                              "sensor_height_mm": self.sensor_height_mm,
                                              "gain_db": self.gain_db, "exposure_us": self.exposure_us}),
        }
        for k, v in (extra or {}).items():
            tags[k] = str(v)
        return tags


def exiftool_available() -> bool:
    return shutil.which(EXIFTOOL) is not None


def write_metadata(files: list[Path], meta: CameraMetadata, extra: dict[str, str] | None = None) -> None:
    """Write the tags into every file in one exiftool run; raise with exiftool's own words on failure."""
    files = [Path(f) for f in files]
    if not files:
        return
    if not exiftool_available():
        raise MetadataError("exiftool not found: install it (Debian: apt-get install libimage-exiftool-perl, "
                            "`make` does this as root) or set metadata.write_exif: false")
    missing = [f for f in files if not f.is_file()]
    if missing:
        raise MetadataError(f"{missing[0]}: no such image to tag")
    args = [EXIFTOOL, "-overwrite_original", "-q", "-q", "-m"]
    # Numeric values as numbers (-n per tag via '#'), text as given.
    numeric = {"EXIF:FocalPlaneResolutionUnit", "EXIF:ISO", "EXIF:FocalLengthIn35mmFormat"}
    for tag, value in meta.tags(extra).items():
        args.append(f"-{tag}{'#' if tag in numeric else ''}={value}")
    args += [str(f) for f in files]
    proc = subprocess.run(args, capture_output=True, text=True)
    if proc.returncode != 0:
        detail = (proc.stderr or proc.stdout).strip().splitlines()
        raise MetadataError(f"{files[0].parent}: exiftool failed ({detail[0] if detail else proc.returncode}); "
                            "the images are unchanged")


def read_metadata(path: Path) -> dict:
    """Every tag exiftool reads from a file, group-prefixed (``EXIF:Make``) and numeric."""
    proc = subprocess.run([EXIFTOOL, "-j", "-G1", "-n", str(path)], capture_output=True, text=True)
    if proc.returncode != 0:
        raise MetadataError(f"{path}: exiftool could not read it ({proc.stderr.strip()})")
    return json.loads(proc.stdout)[0]
