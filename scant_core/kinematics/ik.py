"""Inverse kinematics: bone rotations fitted to 3D keypoints, frame by frame, by bounded least squares.

Each frame solves for the root's move and rotation and every bone's free
rotation axes (within the joint limits) so that the posed skeleton's joints
land on the observed keypoints. Residuals are the keypoint misfits weighted by
the square root of their confidence (points under ``min_score`` are dropped)
and a temporal term pulling each angle toward its constant-velocity
prediction from the two previous frames: it smooths jitter and carries a
joint through frames where its points are missing, without biasing a
well-observed joint (its weight is small against millimetre misfits).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from threadpoolctl import threadpool_limits

from .io import KinematicsError, Tracks
from .skeleton import Motion, Skeleton, joint_axes

# Default joint limits (degrees) of a non-root bone: swing about its local X and Z, no twist about its
# own axis (Y). An arthropod's joints are hinges and saddles; a twist would also be invisible to
# keypoints on the bone's axis.
SWING_DEG = 85.0


def default_limits(skeleton: Skeleton, swing_deg: float = SWING_DEG) -> np.ndarray:
    """(bones, 3, 2) lower and upper Euler limits in degrees: the root free, other bones swing only."""
    lim = np.zeros((len(skeleton.names), 3, 2))
    for i, p in enumerate(skeleton.parents):
        if p < 0:
            lim[i] = [[-180.0, 180.0]] * 3
        else:
            lim[i] = [[-swing_deg, swing_deg], [0.0, 0.0], [-swing_deg, swing_deg]]
    return lim


def skeleton_points(skeleton: Skeleton) -> dict[str, tuple[int, int]]:
    """Keypoint names the skeleton answers to -> (bone, 0 head / 1 tail): ``<bone>.head``, ``<bone>.tail``
    and ``<bone>`` (its tail)."""
    out = {}
    for i, n in enumerate(skeleton.names):
        out[f"{n}.head"] = (i, 0)
        out[f"{n}.tail"] = (i, 1)
        out[n] = (i, 1)
    return out


def joint_names(skeleton: Skeleton) -> list[str]:
    """One keypoint name per distinct joint of the rest pose (a child's head at its parent's tail is one joint)."""
    names, seen = [], []
    for i, n in enumerate(skeleton.names):
        for end, p in ((0, skeleton.heads[i]), (1, skeleton.tails[i])):
            if not any(np.linalg.norm(p - q) < 1e-6 for q in seen):
                seen.append(p)
                names.append(f"{n}.{('head', 'tail')[end]}")
    return names


def joint_tracks(skeleton: Skeleton, motion: Motion, parts: list[str] | None = None) -> Tracks:
    """The keypoints a posed skeleton shows (every joint, or ``parts``): synthetic tracks for tests and retargeting."""
    pts = skeleton_points(skeleton)
    if parts is None:
        parts = joint_names(skeleton)
    _, H, T = skeleton.pose(motion.on(skeleton).angles, motion.location)
    P = np.stack([(H, T)[pts[p][1]][:, pts[p][0]] for p in parts], axis=1)
    return Tracks(list(parts), P, np.ones(P.shape[:2]), np.arange(motion.frames, dtype=float))


@dataclass
class Fit:
    """An IK solution: the motion, and each keypoint's misfit (mm) per frame (NaN where not observed)."""

    motion: Motion
    parts: list[str]
    error: np.ndarray  # (frames, parts)
    used: np.ndarray  # (frames, parts) bool: the point was in the fit

    def write_report(self, path) -> None:
        """CSV: frame, then one column per keypoint (mm; empty where the point was missing or dropped)."""
        import csv
        from pathlib import Path

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["frame"] + self.parts)
            for i, row in enumerate(self.error):
                w.writerow([i + 1] + ["" if not u else f"{e:.4f}" for e, u in zip(row, self.used[i])])

    def summary(self) -> dict[str, float]:
        """Per keypoint: the RMS misfit (mm) over the frames it was used in."""
        out = {}
        for j, p in enumerate(self.parts):
            e = self.error[self.used[:, j], j]
            out[p] = float(np.sqrt(np.mean(e ** 2))) if len(e) else float("nan")
        return out


def _align_root(skeleton, bo, eo, target, x, lo, hi):
    """A start for the first frame: the rest pose moved rigidly onto the observations (Kabsch), so a
    recording in another frame or heading does not start the solver in a wrong basin."""
    if len(target) < 3:
        return x
    _, H, T = skeleton.pose(np.zeros((len(skeleton.names), 3)))
    P = np.where(eo[:, None] == 1, T[bo], H[bo])
    pc, tc = P.mean(0), target.mean(0)
    U, _, Vt = np.linalg.svd((P - pc).T @ (target - tc))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    t = tc - R @ pc
    r = skeleton.root
    rest, head = skeleton.rest[r], skeleton.heads[r]
    x = x.copy()
    x[:3] = rest.T @ (t + R @ head - head)
    # The root's three angles are its first free columns (it is first in the skeleton's order).
    from .skeleton import matrix_to_euler_xyz

    x[3:6] = matrix_to_euler_xyz(rest.T @ R @ rest)
    return np.clip(x, lo, hi)


class PoseSolver:
    """Bounded least squares for one pose: the root's move and the free Euler axes of the bones.

    Targets are skeleton points (bone, 0 head / 1 tail) with positions and weights; a prior pulls the
    parameters toward given values with per-parameter weights. The Jacobian is analytic: a point
    moving with a bone turns about that bone's head on each of its axes.
    """

    def __init__(self, skeleton: Skeleton, limits_rad: np.ndarray, move_root: bool = True):
        self.sk = skeleton
        n = len(skeleton.names)
        self.free = limits_rad[..., 1] - limits_rad[..., 0] > 1e-9
        self.fixed = np.where(self.free, 0.0, limits_rad[..., 0])
        self.move_root = move_root
        self.nloc = 3 if move_root else 0
        self.lo = np.concatenate([np.full(self.nloc, -np.inf), limits_rad[..., 0][self.free]])
        self.hi = np.concatenate([np.full(self.nloc, np.inf), limits_rad[..., 1][self.free]])
        self.cols = np.argwhere(self.free)  # (bone, axis) of each angle parameter
        # Which bones move a point that rides on bone b: b's ancestors, and b itself for its tail.
        self.moves = np.zeros((n, 2, n), bool)
        for b in range(n):
            j = b
            while j >= 0:
                self.moves[b, 1, j] = True
                if j != b:
                    self.moves[b, 0, j] = True
                j = skeleton.parents[j]

    def unpack(self, x, location=None):
        a = self.fixed.copy()
        a[self.free] = x[self.nloc:]
        return a, (x[:3] if self.move_root else location)

    def solve(self, bones, ends, targets, weights, x0, prior, prior_w, location=None, jac: str = "analytic"):
        """The parameters that best fit the targets; ``jac="2-point"`` uses finite differences (benchmarks)."""
        sk, nloc = self.sk, self.nloc
        sw = np.sqrt(weights)[:, None]
        cb, ca = self.cols[:, 0], self.cols[:, 1]

        def points(R, H, T):
            return np.where(ends[:, None] == 1, T[bones], H[bones])

        def residual(x):
            a, loc = self.unpack(x, location)
            P = points(*sk.pose(a, loc))
            return np.concatenate([((P - targets) * sw).ravel(), prior_w * (x - prior)])

        def jacobian(x):
            a, loc = self.unpack(x, location)
            R, H, T, W = joint_axes(sk, a, loc)
            P = points(R, H, T)
            m = len(bones)
            J = np.zeros((3 * m + len(x), len(x)))
            # d point / d angle = axis x (point - joint head), where the bone moves the point.
            d = np.cross(W[cb, ca][None, :, :], (P[:, None, :] - H[cb][None, :, :]))  # (m, k, 3)
            d *= self.moves[bones, ends][:, cb][..., None]
            J[:3 * m, nloc:] = (d * sw[:, None, :]).transpose(0, 2, 1).reshape(3 * m, -1)
            if nloc:
                J[:3 * m, :3] = np.tile(sk.rest[sk.root], (m, 1)) * np.repeat(sw, 3, axis=0)
            J[3 * m:] = np.diag(prior_w)
            return J

        eps = 1e-9
        x0 = np.clip(x0, self.lo + eps * np.isfinite(self.lo), self.hi - eps * np.isfinite(self.hi))
        # One BLAS thread: these matrices are tiny, and threaded LAPACK on a shared machine spends
        # 100 times longer waiting for its threads than computing (0.16 s against 1 ms an SVD).
        with threadpool_limits(limits=1, user_api="blas"):
            sol = least_squares(residual, x0, jac=jacobian if jac == "analytic" else jac, bounds=(self.lo, self.hi), method="trf",
                                xtol=1e-10, ftol=1e-10, gtol=1e-10, max_nfev=100)
        return sol.x


def fit_keypoints(skeleton: Skeleton, tracks: Tracks, fps: float, limits: np.ndarray | None = None,
                  min_score: float = 0.5, smoothing: float = 0.5, filter_frames: int = 7,
                  source: str = "keypoints") -> Fit:
    """Fit ``skeleton``'s joint rotations and root move to ``tracks`` (already at the scene's rate), frame by frame.

    ``smoothing``: the temporal term's weight, mm of misfit per radian off the prediction.
    ``filter_frames``: afterwards, a cubic Savitzky-Golay filter this many frames wide (odd; 0: none)
    on the angles and the root's move: keypoint noise is independent from frame to frame, motion is
    not, so this halves the angle noise while passing motions slower than about fps/8.
    """
    pts = skeleton_points(skeleton)
    unknown = [p for p in tracks.parts if p not in pts]
    if unknown:
        raise KinematicsError(f"{source}: keypoint {unknown[0]!r} names no joint of the rig (use <bone>.head or "
                              f"<bone>.tail, e.g. {skeleton.names[-1]}.tail, or a mapping file)")
    n = len(skeleton.names)
    lim = np.radians(default_limits(skeleton) if limits is None else np.asarray(limits, float))
    solver = PoseSolver(skeleton, lim)
    free, lo, hi = solver.free, solver.lo, solver.hi
    nparam = len(lo)
    bone_of = np.array([pts[p][0] for p in tracks.parts])
    end_of = np.array([pts[p][1] for p in tracks.parts])
    frames = len(tracks.points)
    angles = np.zeros((frames, n, 3))
    location = np.zeros((frames, 3))
    used = np.zeros((frames, len(tracks.parts)), bool)
    x_prev = np.clip(np.zeros(nparam), lo, hi)
    x_prev2 = None
    for f in range(frames):
        obs = tracks.points[f]
        ok = (tracks.score[f] >= min_score) & ~np.isnan(obs).any(axis=1)
        used[f] = ok
        target = obs[ok]
        bo, eo = bone_of[ok], end_of[ok]
        pred = x_prev if x_prev2 is None else x_prev + (x_prev - x_prev2)
        pred = np.clip(pred, lo, hi)
        prior_w = np.full(nparam, smoothing)
        prior_w[:3] = smoothing * 0.1  # the root's move has no rest to return to: damp it lightly
        if f == 0:
            prior_w *= 0.01  # the first frame has no past to lean on
            if skeleton.root == 0 and free[0].all():
                pred = _align_root(skeleton, bo, eo, target, pred, lo, hi)
        x = solver.solve(bo, eo, target, np.clip(tracks.score[f][ok], 0, None), pred, pred, prior_w)
        x_prev2, x_prev = (x_prev.copy() if f > 0 else x.copy()), x.copy()
        a, loc = solver.unpack(x)
        angles[f], location[f] = a, loc
    if filter_frames and filter_frames > 3 and frames >= filter_frames:
        from scipy.signal import savgol_filter

        w = filter_frames | 1
        angles = np.where(free, savgol_filter(np.unwrap(angles, axis=0), w, 3, axis=0, mode="interp"), angles)
        angles = np.clip(angles, lim[..., 0], lim[..., 1])
        location = savgol_filter(location, w, 3, axis=0, mode="interp")
    _, H, T = skeleton.pose(angles, location)
    P = np.where(end_of[None, :, None] == 1, T[:, bone_of], H[:, bone_of])
    error = np.where(np.isnan(tracks.points).any(axis=2), np.nan, np.linalg.norm(P - tracks.points, axis=2))
    return Fit(Motion(list(skeleton.names), angles, location, fps), list(tracks.parts), error, used)
