"""FLIR machine-vision cameras (Blackfly S and others) through rotpy or PySpin, where installed.

Neither is a dependency: FLIR ships no PyPI wheel for PySpin, and rotpy's
wheels bundle one Spinnaker release for one Python. Without either, opening
the camera says exactly what to install.
"""

from __future__ import annotations

import importlib.util

from .base import CameraError

INSTALL_HINT = ("install rotpy (pip install rotpy, bundles Spinnaker) or FLIR's Spinnaker SDK with its PySpin wheel "
                "for this Python, then retry")


def available_sdk() -> str | None:
    for name in ("rotpy", "PySpin"):
        if importlib.util.find_spec(name) is not None:
            return name
    return None


class SpinnakerCamera:
    def __init__(self, cam_cfg=None):
        self.cam_cfg = cam_cfg
        self.sdk = available_sdk()

    def open(self) -> None:
        if self.sdk is None:
            raise CameraError(f"FLIR camera (camera.backend spinnaker): no Spinnaker SDK found; {INSTALL_HINT}")
        # Not written yet: it needs a FLIR camera to be tested against.
        raise CameraError(f"FLIR camera: {self.sdk} is installed, but scant's Spinnaker backend is not available "
                          "yet; use camera.backend gphoto2 or opencv meanwhile")
