"""Self-calibration of the full scanner model from the specimen's own images.

The ideal gimbal is about 2 % of the camera distance away from a real scanner
(``../shared/reference/real-scanner-geometry.md``). :class:`GimbalModel` is the
scanner as a rigid-body chain with the parameters a real one gets wrong::

    p_lab = R(a, x + x0) @ (Rz(y) @ p + o)                 # a: X axis direction, o: pin offset
    p_cam = R_point @ R_CAM_FROM_LAB @ (p_lab - C)         # C = (sx, -D(z), sz): camera beside the line
    pixel = K(f, cx, cy) . distort(k1, k2, p1, p2)

Gauge: the lab origin is on the X axis; the specimen frame is the pin's, turned as the Y
counter says; the distance D(z) comes from the configuration (or the focus-depth scale of
``refine.py``): images alone cannot fix it.

:func:`self_calibrate` takes the SIFT tracks between gimbal neighbours (pycolmap, as
``refine.py`` finds them) and adjusts the model to them, the 3D points eliminated by
triangulation at every step (variable projection), with weak priors that keep the nearly
interchangeable pairs apart (a turned camera and a shifted principal point look alike at a macro
lens's narrow field of view). It refuses a solution whose reprojection error is not lower than
the prior's.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import numpy as np

from .config import ScanConfig
from .geometry import R_CAM_FROM_LAB, PinholeCamera, distort, intrinsics, reference_slice, rotation_about, undistort


_rot = rotation_about


@dataclass(frozen=True)
class GimbalModel:
    """The scanner's geometry beyond the ideal gimbal; all zero is the ideal one."""

    log_focal: float = 0.0  # focal length: nominal x exp(log_focal)
    cx_px: float = 0.0  # principal point offset from the image centre, pixels of the configured size
    cy_px: float = 0.0
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0
    x_axis_a_deg: float = 0.0  # X axis tilted about lab Y
    x_axis_b_deg: float = 0.0  # ... and about lab Z
    pin_y_mm: float = 0.0  # the pin's offset from the X axis (lab y, z at x = 0)
    pin_z_mm: float = 0.0
    point_x_deg: float = 0.0  # camera turned about its x and y axes
    point_y_deg: float = 0.0
    shift_x_mm: float = 0.0  # camera beside the line through the X axis (lab x, z)
    shift_z_mm: float = 0.0
    x_offset_deg: float = 0.0  # the X home angle's error
    # The focus rail against the optical axis (turned about lab X, then lab Z): slices away from the
    # reference one are taken from beside the line, not only nearer or farther.
    rail_a_deg: float = 0.0
    rail_b_deg: float = 0.0

    @classmethod
    def names(cls) -> list[str]:
        return [f.name for f in fields(cls)]

    def vector(self) -> np.ndarray:
        return np.array([getattr(self, n) for n in self.names()])

    @classmethod
    def from_vector(cls, v) -> "GimbalModel":
        return cls(**{n: float(x) for n, x in zip(cls.names(), v)})

    def arrays(self, config: ScanConfig, views: np.ndarray, size: tuple[int, int],
               pupil: tuple[float, float] | None = None):
        """(R (n,3,3), t (n,3), K, dist) for views (n, 3) of (x deg, y deg, z mm): :meth:`camera`, vectorised.

        ``pupil`` (at_z0_mm, per_z_mm) overrides the configuration's pupil distance (a calibration
        target measures it; the specimen's own images cannot)."""
        w, h = size
        s = w / config.camera.width_px
        K = intrinsics(config.camera)
        f = np.exp(self.log_focal) * s
        K[0, 0] *= f
        K[1, 1] *= f
        K[0, 2], K[1, 2] = w / 2.0 + self.cx_px * s, h / 2.0 + self.cy_px * s
        a = _rot([0.0, 0.0, 1.0], self.x_axis_b_deg) @ _rot([0.0, 1.0, 0.0], self.x_axis_a_deg) @ [1.0, 0.0, 0.0]
        th = np.radians(views[:, 0] + self.x_offset_deg)[:, None, None]
        k = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
        rx = np.eye(3) + np.sin(th) * k + (1 - np.cos(th)) * (k @ k)
        c, sn = np.cos(np.radians(views[:, 1])), np.sin(np.radians(views[:, 1]))
        rz = np.zeros((len(views), 3, 3))
        rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1], rz[:, 2, 2] = c, -sn, sn, c, 1.0
        Rc = _rot([1.0, 0.0, 0.0], self.point_x_deg) @ _rot([0.0, 1.0, 0.0], self.point_y_deg) @ R_CAM_FROM_LAB
        b = rx @ np.array([0.0, self.pin_y_mm, self.pin_z_mm])
        if pupil is None:
            pd = config.hardware.geometry.pupil_distance
            pupil = (pd.at_z0_mm, pd.per_z_mm)
        d = pupil[0] + pupil[1] * views[:, 2]
        d_ref = pupil[0] + pupil[1] * reference_slice(config)
        # The camera centre: beside the line by the shift at the reference slice, along the rail elsewhere.
        rail = _rot([0.0, 0.0, 1.0], self.rail_b_deg) @ _rot([1.0, 0.0, 0.0], self.rail_a_deg) @ Rc[2]
        C = np.array([self.shift_x_mm, -d_ref, self.shift_z_mm])[None, :] - rail[None, :] * (d - d_ref)[:, None]
        dist = np.array([self.k1, self.k2, self.p1, self.p2, self.k3])
        return Rc @ rx @ rz, (b - C) @ Rc.T, K, dist

    def camera(self, config: ScanConfig, x_deg: float, y_deg: float, z_mm: float,
               size: tuple[int, int] | None = None, pupil: tuple[float, float] | None = None) -> PinholeCamera:
        """The camera of one recorded position under this model."""
        w, h = size or (config.camera.width_px, config.camera.height_px)
        R, t, K, dist = self.arrays(config, np.array([[x_deg, y_deg, z_mm]], float), (w, h), pupil)
        return PinholeCamera(K=K, R=R[0], t=t[0], width=w, height=h, dist=dist)


# Prior standard deviations: weak, but they part the near-degenerate pairs and keep the distortion
# sane where the tracks do not reach the corners.
PRIOR_SIGMA = {"log_focal": 0.05, "cx_px": None, "cy_px": None, "k1": 0.2, "k2": 0.2, "p1": 0.01, "p2": 0.01,
               "k3": 0.05, "x_axis_a_deg": 3.0, "x_axis_b_deg": 3.0, "pin_y_mm": 3.0, "pin_z_mm": 3.0, "point_x_deg": 3.0,
               "point_y_deg": 3.0, "shift_x_mm": 5.0, "shift_z_mm": 5.0, "x_offset_deg": 5.0,
               # The rail matters only between slices; one slice per view cannot see it.
               "rail_a_deg": 1.0, "rail_b_deg": 1.0}
PRINCIPAL_SIGMA_FRACTION = 0.05  # of the frame


@dataclass
class SelfCalibration:
    model: GimbalModel
    points: int
    observations: int
    reprojection_before_px: float
    reprojection_after_px: float
    sigma: dict = field(default_factory=dict)  # one standard deviation of each parameter, from the Jacobian
    accepted: bool = True
    reason: str = ""
    seconds: float = 0.0

    def record(self) -> dict:
        d = asdict(self)
        d["model"] = asdict(self.model)
        return d


def _triangulate(P: np.ndarray, obs_point, obs_image, xn: np.ndarray, npts: int) -> np.ndarray:
    """Linear triangulation of every track from normalised (undistorted) coordinates."""
    Pm = P[obs_image]
    rows = np.stack([xn[:, 0:1] * Pm[:, 2] - Pm[:, 0], xn[:, 1:2] * Pm[:, 2] - Pm[:, 1]], axis=1)
    M = np.zeros((npts, 4, 4))
    np.add.at(M, obs_point, np.einsum("mki,mkj->mij", rows, rows))
    _, vecs = np.linalg.eigh(M)
    Xh = vecs[:, :, 0]
    return Xh[:, :3] / Xh[:, 3:4]


# Not seen by one slice per view at a macro lens's field of view: held at the prior unless asked for.
# And the two gauge freedoms `scant calibrate` holds too (calibrate.GAUGE_FIXED: the pin's height at
# the X axis, the X axis's turn about the vertical): no image tells them, and left to the weak prior
# the 72-view, 2 MP scan drifted 2.9 mm along the pin (every camera 2.8 mm off, F 0.04).
SELFCAL_FIXED = ("k3", "rail_a_deg", "rail_b_deg", "pin_z_mm", "x_axis_b_deg")


def prior_sigmas(size: tuple[int, int], given: dict | None = None) -> np.ndarray:
    """One standard deviation per :class:`GimbalModel` parameter: a calibration's own (``given``), else
    the nominal scanner's weak ones."""
    w, h = size
    out = []
    for n in GimbalModel.names():
        nominal = PRIOR_SIGMA[n] if PRIOR_SIGMA[n] is not None else PRINCIPAL_SIGMA_FRACTION * (w if n == "cx_px" else h)
        g = (given or {}).get(n)
        out.append(min(max(float(g), 1e-9), nominal) if g is not None else nominal)
    return np.array(out)


class _Problem:
    """Reprojection residuals of tracks under the model, plus the prior's, over the free parameters."""

    def __init__(self, config: ScanConfig, views: list[tuple[float, float, float]], size, tracks: dict,
                 prior: np.ndarray, sigma: np.ndarray, free: np.ndarray):
        self.config, self.views, self.size = config, views, size
        self.view_array = np.asarray(views, float)
        self.obs_point, self.obs_image = tracks["obs_point"], tracks["obs_image"]
        self.obs_xy = tracks["obs_xy"] - 0.5  # COLMAP's pixel centres at +0.5 -> this project's pinhole
        self.npts = int(self.obs_point.max()) + 1
        self.prior, self.sigma, self.free = prior, sigma, free

    def full(self, v: np.ndarray) -> np.ndarray:
        out = self.prior.copy()
        out[self.free] = v
        return out

    def residuals(self, v: np.ndarray) -> np.ndarray:
        full = self.full(v)
        R, t, K, dist = GimbalModel.from_vector(full).arrays(self.config, self.view_array, self.size)
        P = np.concatenate([R, t[:, :, None]], axis=2)
        xd = (self.obs_xy + 0.5 - K[:2, 2]) / np.array([K[0, 0], K[1, 1]])
        xn = undistort(xd, dist, iterations=8)
        X = _triangulate(P, self.obs_point, self.obs_image, xn, self.npts)
        pc = np.einsum("mij,mj->mi", P[self.obs_image][:, :, :3], X[self.obs_point]) + P[self.obs_image][:, :, 3]
        z = np.where(np.abs(pc[:, 2]) < 1e-9, 1e-9, pc[:, 2])
        uv = distort(pc[:, :2] / z[:, None], dist) * np.array([K[0, 0], K[1, 1]]) + K[:2, 2] - 0.5
        r = (uv - self.obs_xy).ravel()
        return np.concatenate([r, ((full - self.prior) / self.sigma)[self.free]])

    def rms(self, v: np.ndarray) -> float:
        r = self.residuals(v)[: 2 * len(self.obs_point)]
        return float(np.sqrt(np.mean(r[0::2] ** 2 + r[1::2] ** 2)))

    def subset(self, keep: np.ndarray) -> "_Problem":
        kept = {"obs_point": self.obs_point[keep], "obs_image": self.obs_image[keep], "obs_xy": self.obs_xy[keep] + 0.5}
        counts = np.bincount(kept["obs_point"], minlength=self.npts)
        two = counts[kept["obs_point"]] >= 2  # a track needs two views left
        kept = {k: a[two] for k, a in kept.items()}
        _, kept["obs_point"] = np.unique(kept["obs_point"], return_inverse=True)
        return _Problem(self.config, self.views, self.size, kept, self.prior, self.sigma, self.free)


def self_calibrate(config: ScanConfig, views: list[tuple[float, float, float]], size: tuple[int, int],
                   tracks: dict, prior: GimbalModel = GimbalModel(), loss_scale_px: float = 1.0,
                   prior_sigma: dict | None = None, fixed: tuple[str, ...] = SELFCAL_FIXED) -> SelfCalibration:
    """Adjust the gimbal model to feature tracks (``obs_point``, ``obs_image``, ``obs_xy`` in COLMAP pixels)
    seen from the views' recorded positions (x deg, y deg, z mm of each view's reference slice).

    ``prior`` is the nominal scanner (all zero) or a calibration, ``prior_sigma`` its standard deviations
    (a calibration's own; default: the nominal scanner's weak ones); ``fixed`` parameters stay at the prior.
    """
    from scipy.optimize import least_squares

    t0 = time.perf_counter()
    names = GimbalModel.names()
    free = np.array([n not in fixed for n in names])
    sigma = prior_sigmas(size, prior_sigma)
    x0 = prior.vector()
    prob = _Problem(config, views, size, tracks, x0, sigma, free)
    before = prob.rms(x0[free])
    scale = sigma[free] * 0.05
    # Mismatches first: a robust solve with a wide loss, then rounds that drop observations far off
    # and solve again with the loss narrowed.
    prob2, v = prob, x0[free]
    for f_scale in (10 * loss_scale_px, 3 * loss_scale_px, loss_scale_px):
        sol = least_squares(prob2.residuals, v, loss="soft_l1", f_scale=f_scale, x_scale=scale, method="trf",
                            diff_step=1e-6, max_nfev=100)
        v = sol.x
        r = sol.fun[: 2 * len(prob2.obs_point)].reshape(-1, 2)
        e = np.hypot(r[:, 0], r[:, 1])
        prob2 = prob2.subset(e < max(3 * f_scale, 3 * np.median(e)))
    sol = least_squares(prob2.residuals, v, loss="huber", f_scale=loss_scale_px, x_scale=scale, method="trf",
                        diff_step=1e-6, max_nfev=100)
    after = prob2.rms(sol.x)
    before_kept = prob2.rms(x0[free])
    model = GimbalModel.from_vector(prob2.full(sol.x))
    sigma_out = {}
    try:
        J = sol.jac
        cov = np.linalg.pinv(J.T @ J) * max(after, 1e-3) ** 2
        sigma_out = {n: float(np.sqrt(max(cov[i, i], 0.0))) for i, n in enumerate(np.array(names)[free])}
    except np.linalg.LinAlgError:
        pass
    out = SelfCalibration(model, int(prob2.npts), int(len(prob2.obs_point)), before, after, sigma_out,
                          seconds=time.perf_counter() - t0)
    if not after < before_kept:
        out.accepted, out.reason = False, (f"the adjusted model reprojects at {after:.2f} px, not better than the "
                                           f"prior's {before_kept:.2f} px: kept the prior")
        out.model = prior
    return out


def focus_distance_scale(root: Path, result, tracks: dict, max_px: float = 3.0) -> tuple[float, int]:
    """How much farther the camera is than the poses say, from the focus stacks (``refine.py``'s
    step 3): each track triangulated from the poses, its depth against the metric depth at which
    its raw slices are sharpest, robustly averaged. Returns (scale, features used); (1.0, n) with
    fewer than 50 features (no raw focus stacks, or too little texture)."""
    from .refine import _focus_depths, _reprojection, _undistorted, depth_ratio, triangulate

    R = np.stack([v.camera.R for v in result.views])
    t = np.stack([v.camera.t for v in result.views])
    K = result.views[0].camera.K
    obs_point, obs_image = tracks["obs_point"], tracks["obs_image"]
    xy = _undistorted(tracks, result)["obs_xy"]
    X = triangulate(R, t, K, obs_point, obs_image, xy, int(obs_point.max()) + 1)
    res = _reprojection(R, t, K, X, obs_point, obs_image, xy)
    res = np.hypot(res[: len(res) // 2], res[len(res) // 2:])
    z_cam = np.einsum("nij,nj->ni", R[obs_image], X[obs_point])[:, 2] + t[obs_image, 2]
    focus = _focus_depths(root, result.config, result, obs_image, tracks["obs_xy"])
    ok = np.isfinite(focus) & (z_cam > 0) & (res < max_px)  # mismatches the adjustment dropped stay out
    if ok.sum() < 50:
        return 1.0, int(ok.sum())
    return depth_ratio(focus[ok], z_cam[ok])


def scaled(model: GimbalModel, config: ScanConfig, scale: float) -> tuple[GimbalModel, tuple[float, float]]:
    """The same scanner ``scale`` times larger about the rotation centre (what images cannot tell
    apart): the model's lengths and the camera's distance at the reference slice times ``scale``;
    the rail's steps (a lead screw, metric) as they are. Returns the model and the pupil distance
    (at_z0_mm, per_z_mm) for :meth:`GimbalModel.camera`."""
    pd = config.hardware.geometry.pupil_distance
    z_ref = reference_slice(config)
    d_ref = pd.at(z_ref) * scale
    lengths = {n: getattr(model, n) * scale for n in ("pin_y_mm", "pin_z_mm", "shift_x_mm", "shift_z_mm")}
    return replace(model, **lengths), (d_ref - pd.per_z_mm * z_ref, pd.per_z_mm)


def self_calibrate_project(root: Path, max_features: int = 4000, distance_from_focus: bool = False):
    """(poses from the self-calibrated model, what was estimated) for a processed project.

    Tracks come from pycolmap's verified matches between gimbal neighbours (``refine.py``'s worker,
    in its own process), joined without any pose, so a prior that is centimetres off still gives
    them all. ``distance_from_focus``: the camera distance too (images alone cannot fix the scale),
    from where the tracks are sharpest in the raw focus stacks (:func:`focus_distance_scale`); the
    record's ``distance_scale`` and ``pupil_distance_mm`` say what was applied.
    """
    import tempfile

    from .poses import PoseError, estimate_poses
    from .project import ProjectPaths, write_json
    from .refine import RefineOptions, _run_worker, neighbour_pairs

    root = Path(root)
    result = estimate_poses(root)
    opt = RefineOptions(max_features=max_features)
    with tempfile.TemporaryDirectory(prefix="scant-selfcal-") as tmp:
        _, tracks = _run_worker(root, result, neighbour_pairs(result, opt), opt, Path(tmp), tracks="matches")
    if len(tracks["obs_point"]) < 200:
        raise PoseError(f"self-calibration found only {len(tracks['obs_point'])} feature observations in "
                        f"{len(result.views)} views: too little texture inside the masks")
    size = (result.views[0].camera.width, result.views[0].camera.height)
    views = [v.mechanics for v in result.views]  # the counters, less a calibrated backlash
    geometry = result.config.hardware.geometry
    if geometry.model is not None:  # a board's calibration: the prior, with its own uncertainties
        sc = self_calibrate(result.config, views, size, tracks, GimbalModel(**geometry.model.parameters),
                            prior_sigma=geometry.model.sigma)
    else:
        sc = self_calibrate(result.config, views, size, tracks)
    record = sc.record()
    if sc.accepted:
        result.views = [replace(v, camera=sc.model.camera(result.config, *v.mechanics, size)) for v in result.views]
        if distance_from_focus:
            scale, n = focus_distance_scale(root, result, tracks)
            record.update(distance_scale=scale, distance_scale_features=n)
            if n < 50:
                result.warnings.append(f"camera distance not refined: {n} features with a focus depth (needs the "
                                       "raw focus stacks in raw/)")
            else:
                model, pupil = scaled(sc.model, result.config, scale)
                sc.model = model
                record.update(model=asdict(model), pupil_distance_mm={"at_z0_mm": pupil[0], "per_z_mm": pupil[1]})
                result.views = [replace(v, camera=model.camera(result.config, *v.mechanics, size, pupil=pupil))
                                for v in result.views]
    else:
        result.warnings.append(f"self-calibration: {sc.reason}")
    write_json(ProjectPaths(root).selfcal_json, record)
    return result, sc


__all__ = ["GimbalModel", "SelfCalibration", "self_calibrate", "self_calibrate_project"]
