"""Cameras behind one protocol: simulated, gphoto2 (DSLRs), OpenCV (UVC), Spinnaker (FLIR)."""

from .base import AppliedSettings, Camera, CameraCapabilities, CameraError, CameraInfo, Frame
from .registry import backend_names, open_camera, register_backend

__all__ = ["AppliedSettings", "Camera", "CameraCapabilities", "CameraError", "CameraInfo", "Frame", "backend_names",
           "open_camera", "register_backend"]
