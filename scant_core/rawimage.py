"""Camera RAW files (CR2, NEF, ARW, DNG, ...) decoded with rawpy (LibRaw) as linear 16-bit RGB.

Focus stacking and masking take RAW slices from scans made elsewhere: a DSLR's focus bracket is
often RAW only. They are decoded scene-linear (no tone curve, no automatic brightening) at 16 bits,
so the blend mixes light, not a camera's rendering of it, and nothing is clipped that the sensor
kept. Only 8-bit formats for viewing get a transfer curve (:func:`to_display8`).
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

RAW_SUFFIXES = frozenset({".cr2", ".cr3", ".crw", ".nef", ".nrw", ".arw", ".srf", ".sr2", ".raf", ".orf", ".rw2",
                          ".pef", ".dng", ".srw", ".x3f", ".3fr", ".iiq", ".erf", ".kdc", ".mrw", ".raw", ".rwl"})


class RawDecodeError(ValueError):
    pass


def is_raw(path: str | Path) -> bool:
    return Path(path).suffix.lower() in RAW_SUFFIXES


def decode_raw(source: str | Path | bytes, name: str | None = None, linear: bool = True,
               bit_depth: int = 16) -> np.ndarray:
    """RGB (H, W, 3) from a RAW file or its bytes: white-balanced as shot, demosaiced by LibRaw.

    ``linear``: no tone curve and no auto-brightening (what stacking wants); otherwise LibRaw's
    default sRGB-like rendering (what a camera preview shows)."""
    label = name or (str(source) if not isinstance(source, bytes) else "RAW data")
    try:
        import rawpy
    except ImportError:
        raise RawDecodeError(f"{label}: a RAW file, and rawpy is not installed; pip install rawpy") from None
    kwargs = dict(use_camera_wb=True, output_bps=16 if bit_depth == 16 else 8)
    if linear:
        kwargs.update(gamma=(1.0, 1.0), no_auto_bright=True)
    try:
        with rawpy.imread(io.BytesIO(source) if isinstance(source, bytes) else str(source)) as raw:
            return raw.postprocess(**kwargs)
    except Exception as exc:  # noqa: BLE001 - LibRaw's errors have many types
        raise RawDecodeError(f"{label}: cannot be decoded by rawpy ({type(exc).__name__}: {exc}); is it a complete "
                             "RAW file from a camera LibRaw supports?") from None


def to_display8(linear16: np.ndarray) -> np.ndarray:
    """A linear 16-bit image as 8-bit sRGB (IEC 61966-2-1's curve), for JPEG and other viewing formats."""
    x = linear16.astype(np.float32) / 65535.0
    srgb = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(np.maximum(x, 0.0031308), 1 / 2.4) - 0.055)
    return np.clip(srgb * 255.0 + 0.5, 0, 255).astype(np.uint8)
