"""Cameras behind one protocol: simulated, gphoto2 (DSLRs), OpenCV (UVC), Spinnaker (FLIR)."""

from .base import Camera, CameraCapabilities, CameraError, CameraInfo, Frame, open_camera

__all__ = ["Camera", "CameraCapabilities", "CameraError", "CameraInfo", "Frame", "open_camera"]
