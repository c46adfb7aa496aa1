"""Scanner geometry: gimbal angles and slider position to pinhole cameras.

Frames
------
*Specimen frame* (the world frame of every camera file): the mounting pin runs
along +Z (the yaw axis), the rotation centre is the origin, millimetres.

*Lab frame*: the camera sits at (0, -D, 0) looking along +Y, image right is
lab +X, image down is lab -Z. Gimbal pitch X rotates about lab X (positive
tips the specimen's top towards the camera), yaw Y about the pin:
``R_lab_from_specimen = Rx(x) @ Rz(y)``.

Cameras follow the OpenCV / COLMAP convention: x right, y down, z forward;
``p_cam = R @ p_world + t``; pixel centres at integer + 0.5, so the principal
point of a W x H image is (W/2, H/2).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .config import CameraConfig, ScanConfig

# Rows are the camera axes expressed in the lab frame.
R_CAM_FROM_LAB = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def rot_x(deg: float) -> np.ndarray:
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rotation_about(axis, deg: float) -> np.ndarray:
    """Rotation by ``deg`` about a unit ``axis`` (Rodrigues)."""
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    th = np.radians(deg)
    k = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + np.sin(th) * k + (1 - np.cos(th)) * (k @ k)


def rot_z(deg: float) -> np.ndarray:
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


NO_DISTORTION = np.zeros(5)


def distort(xy: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Normalised image coordinates through OpenCV's radial-tangential model (k1, k2, p1, p2, k3)."""
    k1, k2, p1, p2, k3 = dist
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([xd, yd], axis=-1)


def undistort(xy_d: np.ndarray, dist: np.ndarray, iterations: int = 20) -> np.ndarray:
    """The inverse of :func:`distort`, by fixed-point iteration (as OpenCV's undistortPoints)."""
    xy = np.array(xy_d, float)
    for _ in range(iterations):
        xy = xy - (distort(xy, dist) - xy_d)
    return xy


@dataclass(frozen=True)
class PinholeCamera:
    """A pinhole camera at the entrance pupil, world = specimen frame (mm), with OpenCV's
    radial-tangential lens distortion (``dist`` = k1, k2, p1, p2, k3; zeros: none)."""

    K: np.ndarray  # 3x3 intrinsics in pixels
    R: np.ndarray  # 3x3 world -> camera
    t: np.ndarray  # 3, world -> camera translation (mm)
    width: int
    height: int
    dist: np.ndarray = field(default_factory=lambda: NO_DISTORTION.copy())

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates."""
        return -self.R.T @ self.t

    @property
    def distorted(self) -> bool:
        return bool(np.any(np.asarray(self.dist) != 0))

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (N, 2) and camera depth (N,) of world points (N, 3)."""
        pc = points @ self.R.T + self.t
        z = pc[:, 2]
        xy = pc[:, :2] / z[:, None]
        if self.distorted:
            xy = distort(xy, np.asarray(self.dist, float))
        uv = xy * np.array([self.K[0, 0], self.K[1, 1]]) + self.K[:2, 2]
        return uv, z

    def rays_camera(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """Unit camera-frame ray directions through pixel centres (undistorted)."""
        xy = np.stack([(cols + 0.5 - self.K[0, 2]) / self.K[0, 0], (rows + 0.5 - self.K[1, 2]) / self.K[1, 1]],
                      axis=-1)
        if self.distorted:
            xy = undistort(xy, np.asarray(self.dist, float))
        d = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def pixel_rays(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """Unit world-frame ray directions through pixel centres."""
        return self.rays_camera(np.asarray(rows, float), np.asarray(cols, float)) @ self.R  # camera -> world: R^T

    def to_dict(self) -> dict:
        out = {
            "width": self.width,
            "height": self.height,
            "K": self.K.tolist(),
            "R": self.R.tolist(),
            "t": self.t.tolist(),
            "center": self.center.tolist(),
        }
        if self.distorted:
            out["dist"] = [float(v) for v in self.dist]  # OpenCV order: k1, k2, p1, p2, k3
        return out


def intrinsics(camera: CameraConfig) -> np.ndarray:
    """Pinhole intrinsics equivalent to the thin lens at its set focus.

    The sensor sits at the image distance v of the focused lens, so an object
    at distance s from the pupil is imaged at magnification v / s.
    """
    f_px = camera.image_distance_mm / camera.pixel_mm
    return np.array(
        [[f_px, 0.0, camera.width_px / 2.0], [0.0, f_px, camera.height_px / 2.0], [0.0, 0.0, 1.0]]
    )


def specimen_to_lab(x_deg: float, y_deg: float) -> np.ndarray:
    return rot_x(x_deg) @ rot_z(y_deg)


def gimbal_camera(config: ScanConfig, x_deg: float, y_deg: float, z_mm: float, *, x_offset_deg: float = 0.0,
                  distance_scale: float = 1.0, focal_scale: float = 1.0,
                  size: tuple[int, int] | None = None) -> PinholeCamera:
    """The camera, in the specimen frame, for gimbal angles and slider position.

    The one constructor of scanner cameras: the synthetic scanner renders through it, and pose
    estimation (``poses.camera_for_position``) calls it with a calibration correction (an X home
    offset, a distance and a focal-length scale) and, for resized images, their ``size``.
    """
    distance = config.hardware.geometry.pupil_distance.at(z_mm) * distance_scale
    if distance <= 0:
        raise ValueError(f"pupil distance at z={z_mm:g} mm is {distance:g} mm: check hardware.geometry in scan.yaml")
    R = R_CAM_FROM_LAB @ specimen_to_lab(x_deg + x_offset_deg, y_deg)
    K = intrinsics(config.camera)
    K[0, 0] *= focal_scale
    K[1, 1] *= focal_scale
    w, h = size or (config.camera.width_px, config.camera.height_px)
    K[0, 2], K[1, 2] = w / 2.0, h / 2.0
    return PinholeCamera(K=K, R=R, t=np.array([0.0, 0.0, distance]), width=w, height=h)


def circle_of_confusion_px(camera: CameraConfig, depth_mm: np.ndarray) -> np.ndarray:
    """Signed blur-circle diameter on the sensor, in pixels, for camera depths.

    Thin lens: c = A * v * (1/u_f - 1/s) with aperture diameter A = f/N,
    image distance v and focus distance u_f; positive behind the focus plane.
    """
    aperture = camera.focal_length_mm / camera.aperture_f
    c_mm = aperture * camera.image_distance_mm * (1.0 / camera.focus_distance_mm - 1.0 / depth_mm)
    return c_mm / camera.pixel_mm


def focus_plane_offset(config: ScanConfig, z_mm: float) -> float:
    """How far the in-focus plane lies behind the rotation centre (mm, along the view)."""
    return config.camera.focus_distance_mm - config.hardware.geometry.pupil_distance.at(z_mm)


def reference_slice(config: ScanConfig) -> float:
    """The Z whose frame a view's EDOF (and its ground truth) is in: focused nearest the rotation centre."""
    zs = config.slices()
    return min(zs, key=lambda z: (abs(focus_plane_offset(config, z)), z))
