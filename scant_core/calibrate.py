"""Calibration of the whole scanner from a scan of a ChArUco board on the gimbal (``scant calibrate``).

The board is scanned like a specimen (views over X and Y, a focus stack each). Its corners are
found in every raw capture that shows them; then one adjustment fits, to every corner seen, the
scanner model of
:class:`~scant_core.selfcal.GimbalModel` together with the board's pose on the pin:

* intrinsics: focal length, principal point, distortion k1, k2, p1, p2, k3;
* the gimbal: the X axis's direction and home-angle error, the pin's offset from the X axis;
* the camera: its pointing and its offset beside the line through the rotation centre;
* the focus rail: the pupil distance at the reference slice and per mm of Z, the rail's direction;
* backlash of X and Y, where the scan approached positions of an axis from both sides.

The board's known size gives the metric scale, which the specimen's own images cannot. One
standard deviation per parameter comes from the adjustment's Jacobian, scaled by the residual.
The result goes into ``scan.yaml``'s ``hardware.geometry`` (``calibrated: true``, ``model``), where
pose estimation uses it and self-calibration takes it as its prior.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .calibration_target import SYNTHETIC_TARGET, CharucoTarget, Detection, detect
from .config import ScanConfig, load_config
from .geometry import distort, reference_slice, rotation_about
from .selfcal import GimbalModel

# Held fixed, because no image can tell them (gauge freedoms): the pin's height where it passes the X
# axis (a shift of the specimen frame along the pin), and the X axis's turn about the vertical (turning
# the whole lab about the pin moves the X axis, the camera's pan and its sideways offset together, and
# the board with them: the same images). The lab is the one in which the X axis is level in plan.
GAUGE_FIXED = ("pin_z_mm", "x_axis_b_deg")
# Higher radial terms are barely seen inside a macro lens's narrow field: weak priors keep them sane.
WEAK_PRIORS = {"k2": 0.2, "k3": 0.05}
MIN_CORNERS = 8


class CalibrationError(ValueError):
    """A board scan that cannot calibrate the scanner; the message says why and what to do."""


@dataclass
class Observation:
    view: str
    slice: str
    position: tuple[float, float, float]  # x deg, y deg, z mm: where the counters were
    approach: tuple[int, int]  # the sign of the last move of X and of Y before the capture (0: none)
    detection: Detection


@dataclass
class CalibrationResult:
    model: GimbalModel
    pupil_at_z0_mm: float
    pupil_per_z_mm: float
    backlash: dict  # axis -> value (deg or mm) or None where the scan cannot show it
    sigma: dict  # one standard deviation of each estimated parameter
    reprojection_px: float  # RMS over the corners kept
    corners: int
    views: int
    slices: int  # raw captures that showed the board
    target: dict
    per_view_px: dict = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    seconds: float = 0.0

    def record(self) -> dict:
        d = asdict(self)
        d["model"] = asdict(self.model)
        return d

    def geometry(self) -> dict:
        """What goes into ``scan.yaml``'s ``hardware.geometry``."""
        return {"calibrated": True,
                "pupil_distance": {"at_z0_mm": round(self.pupil_at_z0_mm, 6), "per_z_mm": round(self.pupil_per_z_mm, 8)},
                "model": {"parameters": {k: float(v) for k, v in asdict(self.model).items()},
                          "sigma": {k: float(v) for k, v in self.sigma.items() if k in GimbalModel.names()},
                          "backlash": self.backlash, "reprojection_px": round(self.reprojection_px, 4),
                          "views": self.views, "corners": self.corners,
                          "method": "charuco board (scant calibrate)"}}


# --------------------------------------------------------------------------- observations


def approach_signs(records: list[dict]) -> dict[tuple[str, str], tuple[int, int]]:
    """(view, slice) -> the direction of the last move of X and Y before that capture, in capture order
    (the manifest's), from the counters where recorded: +1 forward, -1 back, 0 not yet moved. Backlash leaves the load behind the counter
    by half the play, on the side it came from."""
    out, last, sign = {}, [None, None], [0, 0]
    for r in records:
        for i, key in enumerate(("x", "y")):
            # The counter's position (Y keeps turning the same way through a full turn: 330 -> 360, not 0).
            v = float(r.get(f"{key}_actual_deg", r[f"{key}_deg"]))
            if last[i] is not None and abs(v - last[i]) > 1e-9:
                sign[i] = 1 if v > last[i] else -1
            last[i] = v
        out[(r["view"], r["slice"])] = (sign[0], sign[1])
    return out


def collect(root: Path, target: CharucoTarget, progress=lambda s: None,
            config: ScanConfig | None = None) -> tuple[ScanConfig, list[Observation]]:
    """Corners in every raw capture of a board scan, each at the position its counters recorded.

    Raw slices, not EDOF images: a slice is exactly one camera, where an EDOF is a mosaic of slices
    warped onto the reference one by estimated transforms (their errors would bias the focal length
    and the distance); blur leaves a chessboard saddle where it is, so every slice that shows corners
    is used. Nothing needs stacking first.
    """
    from .config import ConfigError
    from .project import Manifest, ProjectPaths, read_image

    paths = ProjectPaths(Path(root))
    if not paths.manifest.exists():
        raise CalibrationError(f"{paths.manifest}: missing; calibrate a scan project of the board (`scant scan`)")
    if config is None:
        try:
            config = load_config(paths.config)
        except ConfigError as exc:
            raise CalibrationError(str(exc)) from None
    records = Manifest(paths.manifest).read()
    signs = approach_signs(records)
    obs: list[Observation] = []
    for i, r in enumerate(records):
        if i % 20 == 0:
            progress(f"corners {i + 1}/{len(records)}")
        f = paths.root / r["file"]
        if not f.is_file():
            raise CalibrationError(f"{f}: listed in manifest.jsonl but missing; restore it or rescan the view")
        det = detect(read_image(f), target, MIN_CORNERS)
        if det is not None:
            pos = (float(r.get("x_actual_deg", r["x_deg"])), float(r.get("y_actual_deg", r["y_deg"])),
                   float(r.get("z_actual_mm", r["z_mm"])))
            obs.append(Observation(r["view"], r["slice"], pos, signs[(r["view"], r["slice"])], det))
    views = {o.view for o in obs}
    if len(views) < 6:
        n = len({r["view"] for r in records})
        raise CalibrationError(f"{paths.root}: the board was found in {len(views)} of {n} views (6 at least); check "
                               "its squares, sizes and dictionary (`scant calibrate --help`) and that it fills a good "
                               "part of the frame")
    return config, obs


# --------------------------------------------------------------------------- the adjustment


def _rvec_to_matrix(r: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(r))
    return np.eye(3) if th < 1e-15 else rotation_about(r / th, np.degrees(th))


def _matrix_to_rvec(R: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.Rodrigues(np.asarray(R, float))[0].ravel()


class _BoardProblem:
    """Corner reprojection residuals over (model parameters, pupil, backlash, board poses)."""

    def __init__(self, config: ScanConfig, obs: list[Observation], target: CharucoTarget, fit_backlash: dict,
                 fit_rail: bool):
        self.config, self.target = config, target
        self.sides = sorted({o.detection.side for o in obs})
        self.model_names = [n for n in GimbalModel.names() if n not in GAUGE_FIXED
                            and (fit_rail or n not in ("rail_a_deg", "rail_b_deg"))]
        self.extra = ["pupil_ref_mm"] + (["pupil_per_z_mm"] if fit_rail else []) + [
            f"backlash_{a}" for a in ("x", "y") if fit_backlash[a]]
        self.names = self.model_names + self.extra + [f"board_{s}_{k}" for s in self.sides for k in
                                                       ("r0", "r1", "r2", "t0", "t1", "t2")]
        self.z_ref = reference_slice(config)
        pos = np.array([o.position for o in obs], float)
        self.sign = np.array([o.approach for o in obs], float)
        self.pos = pos
        self.n_obs = np.array([o.detection.count for o in obs])
        self.view_of = np.repeat(np.arange(len(obs)), self.n_obs)
        self.side_of = np.repeat([self.sides.index(o.detection.side) for o in obs], self.n_obs)
        corners = {s: target.corners(s) for s in self.sides}
        self.obj = np.concatenate([corners[o.detection.side][o.detection.ids] for o in obs])
        self.xy = np.concatenate([o.detection.image_xy for o in obs])
        self.size = (config.camera.width_px, config.camera.height_px)
        self.weight = None  # 1 / sigma per capture (``_capture_weights``); None: all alike

    def unpack(self, v: np.ndarray):
        d = dict(zip(self.names, v))
        model = GimbalModel(**{n: d.get(n, 0.0) for n in GimbalModel.names()})
        per_z = d.get("pupil_per_z_mm", self.config.hardware.geometry.pupil_distance.per_z_mm)
        pupil = (d["pupil_ref_mm"] - per_z * self.z_ref, per_z)
        boards = [(_rvec_to_matrix(np.array([d[f"board_{s}_r{i}"] for i in range(3)])),
                   np.array([d[f"board_{s}_t{i}"] for i in range(3)])) for s in self.sides]
        return model, pupil, {a: d.get(f"backlash_{a}", 0.0) for a in ("x", "y")}, boards

    def project(self, v: np.ndarray) -> np.ndarray:
        model, pupil, lash, boards = self.unpack(v)
        pos = self.pos.copy()
        # The load lags the counter by half the play, behind the direction it came from.
        pos[:, 0] -= self.sign[:, 0] * lash["x"] / 2
        pos[:, 1] -= self.sign[:, 1] * lash["y"] / 2
        R, t, K, dist = model.arrays(self.config, pos, self.size, pupil=pupil)
        Rb = np.stack([b[0] for b in boards])[self.side_of]
        tb = np.stack([b[1] for b in boards])[self.side_of]
        p_spec = np.einsum("mij,mj->mi", Rb, self.obj) + tb
        pc = np.einsum("mij,mj->mi", R[self.view_of], p_spec) + t[self.view_of]
        z = np.where(pc[:, 2] > 1e-6, pc[:, 2], 1e-6)
        return distort(pc[:, :2] / z[:, None], dist) * np.array([K[0, 0], K[1, 1]]) + K[:2, 2]

    def residuals(self, v: np.ndarray) -> np.ndarray:
        prior = [v[self.names.index(n)] / s for n, s in WEAK_PRIORS.items() if n in self.names]
        r = self.project(v) - self.xy
        if self.weight is not None:
            r = r * self.weight[self.view_of][:, None]
        return np.concatenate([r.ravel(), prior])

    def subset(self, keep_corner: np.ndarray) -> None:
        self.obj, self.xy = self.obj[keep_corner], self.xy[keep_corner]
        self.view_of, self.side_of = self.view_of[keep_corner], self.side_of[keep_corner]


def _initial(config: ScanConfig, obs: list[Observation], target: CharucoTarget, prob: _BoardProblem) -> np.ndarray:
    """Intrinsics from OpenCV's planar calibration of the EDOF views; the board's pose on the pin from
    those views' board poses through the nominal gimbal."""
    import cv2

    from .geometry import intrinsics

    # One capture per view (its most corners) for OpenCV's start; every capture in the adjustment.
    best: dict[str, Observation] = {}
    for o in obs:
        if o.view not in best or o.detection.count > best[o.view].detection.count:
            best[o.view] = o
    edof = list(best.values())
    w, h = prob.size
    K0 = intrinsics(config.camera)
    objp = [target.corners(o.detection.side)[o.detection.ids].astype(np.float32) for o in edof]
    imgp = [(o.detection.image_xy - 0.5).astype(np.float32) for o in edof]
    flags = cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_ASPECT_RATIO
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(objp, imgp, (w, h), K0.copy(), np.zeros(5), flags=flags)
    K[:2, 2] += 0.5
    d = {n: 0.0 for n in prob.names}
    d["log_focal"] = float(np.log(K[0, 0] / K0[0, 0]))
    d["cx_px"], d["cy_px"] = float(K[0, 2] - w / 2), float(K[1, 2] - h / 2)
    for k, val in zip(("k1", "k2", "p1", "p2", "k3"), dist.ravel()):
        d[k] = float(val)
    pd = config.hardware.geometry.pupil_distance
    d["pupil_ref_mm"] = pd.at(prob.z_ref)
    if "pupil_per_z_mm" in d:
        d["pupil_per_z_mm"] = pd.per_z_mm
    nominal = GimbalModel()
    for s in prob.sides:
        Rs, ts = [], []
        for o, rv, tv in zip(edof, rvecs, tvecs):
            if o.detection.side != s:
                continue
            R, t, _, _ = nominal.arrays(config, np.array([o.position]), prob.size)
            Rbc = _rvec_to_matrix(rv.ravel())
            # p_cam = Rbc p_board + tbc = R (Rb p_board + tb) + t
            Rs.append(R[0].T @ Rbc)
            ts.append(R[0].T @ (tv.ravel() - t[0]))
        U, _, Vt = np.linalg.svd(np.sum(Rs, axis=0))
        Rb = U @ np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))]) @ Vt
        rb = _matrix_to_rvec(Rb)
        tb = np.median(np.array(ts), axis=0)
        for i in range(3):
            d[f"board_{s}_r{i}"], d[f"board_{s}_t{i}"] = float(rb[i]), float(tb[i])
    return np.array([d[n] for n in prob.names])


def _capture_weights(residual: np.ndarray, capture_of: np.ndarray, captures: int,
                     prior_corners: float = 3.0) -> np.ndarray:
    """1 / sigma for each capture, from the scatter of its own corners' residuals (variance components),
    shrunk toward the scan's scatter by ``prior_corners`` corners' worth so that a capture with a few
    corners is not trusted on its luck."""
    sq = np.bincount(capture_of, np.sum(residual**2, axis=1), captures) / 2  # per axis
    n = np.bincount(capture_of, None, captures)
    overall = float(np.sum(sq) / max(np.sum(n), 1))
    var = (sq + prior_corners * overall) / (n + prior_corners)
    return 1.0 / np.sqrt(np.maximum(var, 1e-6))


def calibrate_from_observations(config: ScanConfig, obs: list[Observation],
                                target: CharucoTarget = SYNTHETIC_TARGET) -> CalibrationResult:
    from scipy.optimize import least_squares

    t0 = time.perf_counter()
    notes = []
    fit_backlash = {}
    for i, axis in enumerate(("x", "y")):
        signs = {o.approach[i] for o in obs}
        fit_backlash[axis] = {1, -1} <= signs
        if not fit_backlash[axis]:
            notes.append(f"{axis} backlash: not measured, the scan approached every {axis.upper()} position from "
                         "one side (it is then a constant offset, part of the home angle)")
    rail = len({o.position[2] for o in obs}) > 1
    if not rail:
        notes.append("rail: no raw slice showed the board; the rail's direction and the distance per mm of Z keep "
                     "their configured values")
    prob = _BoardProblem(config, obs, target, fit_backlash, rail)
    v = _initial(config, obs, target, prob)
    scale = np.array([{"log_focal": 1e-3, "pupil_ref_mm": 0.5, "pupil_per_z_mm": 0.01}.get(n, 1e-2) for n in prob.names])
    for f_scale in (5.0, 1.0, 0.3):
        sol = least_squares(prob.residuals, v, loss="soft_l1", f_scale=f_scale, x_scale=scale, method="trf",
                            max_nfev=200)
        v = sol.x
        e = np.hypot(*sol.fun[: 2 * len(prob.xy)].reshape(-1, 2).T)
        keep = e < max(3 * f_scale, 4 * np.median(e))
        prob.subset(keep)
    sol = least_squares(prob.residuals, v, loss="linear", x_scale=scale, method="trf", max_nfev=200)
    v = sol.x
    # Captures differ in how well their corners are measured (0.14-0.35 px RMS on the synthetic board:
    # slant, blur, exposure); weighting each by its own scatter halves the principal point's error.
    for _ in range(2):
        prob.weight = _capture_weights(prob.project(v) - prob.xy, prob.view_of, len(obs))
        sol = least_squares(prob.residuals, v, loss="linear", x_scale=scale, method="trf", max_nfev=200)
        v = sol.x
    r = prob.project(v) - prob.xy
    rms = float(np.sqrt(np.mean(np.sum(r**2, axis=1))))
    rw = sol.fun[: 2 * len(prob.xy)]
    dof = max(rw.size - len(v), 1)
    s2 = float(np.sum(rw**2) / dof)
    try:
        cov = np.linalg.inv(sol.jac.T @ sol.jac) * s2
        sig = np.sqrt(np.clip(np.diag(cov), 0, None))
    except np.linalg.LinAlgError:
        sig = np.full(len(v), np.nan)
    sigma = dict(zip(prob.names, map(float, sig)))
    model, pupil, lash, _ = prob.unpack(v)
    backlash = {a: (float(abs(lash[a])) if fit_backlash[a] else None) for a in ("x", "y")}
    backlash["z"] = None
    notes.append("z backlash: a focus stack approaches every slice from one side; `scant selftest` measures it")
    per_view: dict[str, list[float]] = {}
    e = np.hypot(r[:, 0], r[:, 1])
    for i in np.unique(prob.view_of):
        per_view.setdefault(obs[i].view, []).extend(e[prob.view_of == i].tolist())
    return CalibrationResult(
        model, float(pupil[0]), float(pupil[1]), backlash, sigma, rms, int(len(prob.xy)), len({o.view for o in obs}),
        len(obs), target.to_dict(), {k: float(np.sqrt(np.mean(np.square(x)))) for k, x in per_view.items()},
        notes, time.perf_counter() - t0)


def calibrate_project(root: Path, target: CharucoTarget = SYNTHETIC_TARGET, write_to: list[Path] | None = None,
                      progress=lambda s: None) -> CalibrationResult:
    """Calibrate from a stacked board scan; writes ``calibration/calibration.json`` and the geometry into
    the project's ``scan.yaml`` (and into every config in ``write_to``)."""
    from .project import ProjectPaths, write_json

    from .config import ConfigError

    paths = ProjectPaths(Path(root))
    targets = [paths.config, *map(Path, write_to or [])]
    try:
        board_config = load_config(paths.config)
    except ConfigError as exc:
        raise CalibrationError(str(exc)) from None
    for cfg_path in targets[1:]:  # refused before the work, and before anything is written
        _check_camera(cfg_path, board_config.camera)
    config, obs = collect(paths.root, target, progress=progress, config=board_config)
    progress("adjusting")
    result = calibrate_from_observations(config, obs, target)
    write_json(paths.calibration_json, result.record())
    for cfg_path in targets:
        write_geometry(cfg_path, result)
    return result


# A calibration holds for the camera and lens settings it was made with.
CAMERA_KEYS = ("width_px", "height_px", "sensor_width_mm", "focal_length_mm", "focus_distance_mm")


def _check_camera(config_path: Path, camera) -> None:
    from .config import ConfigError

    try:
        cfg = load_config(config_path)
    except ConfigError as exc:
        raise CalibrationError(str(exc)) from None
    differ = [f"{k} {getattr(cfg.camera, k):g} (board scan: {getattr(camera, k):g})" for k in CAMERA_KEYS
              if getattr(cfg.camera, k) != getattr(camera, k)]
    if differ:
        raise CalibrationError(f"{config_path}: its camera differs from the board scan's ({'; '.join(differ)}); "
                               "a calibration holds only for the camera and lens settings it was made with")


def write_geometry(config_path: Path, result: CalibrationResult) -> None:
    """Put a calibration into a scan.yaml's ``hardware.geometry`` (the rest of the file is kept)."""
    from .config import config_to_dict, save_config, validate_config

    cfg = load_config(config_path)
    doc = config_to_dict(cfg)
    doc["hardware"]["geometry"] = result.geometry()
    save_config(validate_config(doc, str(config_path)), config_path)


__all__ = ["CalibrationError", "CalibrationResult", "approach_signs", "calibrate_from_observations",
           "calibrate_project", "collect", "write_geometry"]
