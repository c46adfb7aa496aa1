"""Inverse kinematics: bone rotations fitted to 3D keypoints by bounded least squares, then smoothed
over the whole recording together with the fit.

Each frame solves for the root's move and rotation and every bone's free
rotation axes (within the joint limits) so that the posed skeleton's joints
land on the observed keypoints. Residuals are the keypoint misfits weighted by
the square root of their confidence (points under ``min_score`` are dropped)
and a light pull toward the constant-velocity prediction from the two previous
frames. That pass is the start for a second over all frames at once
(:func:`smooth_sequence`): the same misfits plus a penalty on each parameter's
third difference in time, so jitter is smoothed against how well each frame
pins a joint, joints are interpolated across frames where their points are
missing, and the first and last frames are not left to a one-sided filter."""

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
    observable: np.ndarray | None = None  # (frames, bones, 3) bool: the points pin this free axis down
    free: np.ndarray | None = None  # (bones, 3) bool: the axis may move (its limits are not one value)

    def unobservable(self) -> list[str]:
        """Free ``<bone>.<axis>`` the keypoints never pin down (in no frame): their angles are the
        smoother's and the limits', not the recording's (a roll about a bone's own axis seen by one
        point on that axis, a bone with no tracked point at or beyond its tail)."""
        if self.observable is None:
            return []
        free = self.free if self.free is not None else np.ones(self.observable.shape[1:], bool)
        never = free & ~self.observable.any(axis=0)
        return [f"{self.motion.names[b]}.{'xyz'[a]}" for b, a in zip(*np.nonzero(never))]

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
        """Parameters (..., k) -> angles (..., bones, 3) and the root's location (..., 3)."""
        x = np.asarray(x, float)
        a = np.broadcast_to(self.fixed, x.shape[:-1] + self.fixed.shape).copy()
        a[..., self.free] = x[..., self.nloc:]
        return a, (x[..., :3] if self.move_root else location)

    def points(self, bones, ends, x, location=None) -> np.ndarray:
        """The posed positions (..., m, 3) of the skeleton points (bone, 0 head / 1 tail) for parameters
        ``x`` (..., parameters); leading dimensions (frames) broadcast."""
        a, loc = self.unpack(x, location)
        _, H, T = self.sk.pose(a, loc)
        return np.where(ends[:, None] == 1, T[..., bones, :], H[..., bones, :])

    def points_jacobian(self, bones, ends, x, location=None) -> tuple[np.ndarray, np.ndarray]:
        """The posed points (..., m, 3) and their derivatives (..., m, 3, parameters)."""
        sk, nloc = self.sk, self.nloc
        cb, ca = self.cols[:, 0], self.cols[:, 1]
        x = np.asarray(x, float)
        a, loc = self.unpack(x, location)
        R, H, T, W = joint_axes(sk, a, loc)
        P = np.where(ends[:, None] == 1, T[..., bones, :], H[..., bones, :])
        J = np.zeros(x.shape[:-1] + (len(bones), 3, x.shape[-1]))
        # d point / d angle = axis x (point - joint head), where the bone moves the point.
        d = np.cross(W[..., cb, ca, :][..., None, :, :], P[..., :, None, :] - H[..., cb, :][..., None, :, :])
        d *= self.moves[bones, ends][:, cb][..., None]  # (..., m, k, 3)
        J[..., nloc:] = np.swapaxes(d, -1, -2)
        if nloc:
            J[..., :3] = sk.rest[sk.root]
        return P, J

    def solve(self, bones, ends, targets, weights, x0, prior, prior_w, location=None, jac: str = "analytic",
              tol: float = 1e-10):
        """The parameters that best fit the targets; ``jac="2-point"`` uses finite differences (benchmarks)."""
        sw = np.sqrt(weights)[:, None]

        def residual(x):
            P = self.points(bones, ends, x, location)
            return np.concatenate([((P - targets) * sw).ravel(), prior_w * (x - prior)])

        def jacobian(x):
            _, Jp = self.points_jacobian(bones, ends, x, location)
            return np.vstack([(Jp * sw[:, :, None]).reshape(-1, len(x)), np.diag(prior_w)])

        eps = 1e-9
        x0 = np.clip(x0, self.lo + eps * np.isfinite(self.lo), self.hi - eps * np.isfinite(self.hi))
        # One BLAS thread: these matrices are tiny, and threaded LAPACK on a shared machine spends
        # 100 times longer waiting for its threads than computing (0.16 s against 1 ms an SVD).
        with threadpool_limits(limits=1, user_api="blas"):
            sol = least_squares(residual, x0, jac=jacobian if jac == "analytic" else jac, bounds=(self.lo, self.hi), method="trf",
                                xtol=tol, ftol=tol, gtol=tol, max_nfev=100)
        return sol.x


def smooth_sequence(solver: PoseSolver, bones, ends, targets, weights, X0, smooth_w, iterations: int = 12,
                    order: int = 3):
    """All frames at once: keypoint misfits plus ``smooth_w`` times each parameter's second difference
    in time (a Whittaker smoother coupled to the fit), by damped Gauss-Newton within the joint limits.

    ``targets`` (frames, m, 3), ``weights`` (frames, m) (0: not observed), ``X0`` (frames, parameters)
    from the frame-by-frame pass. Unlike a filter run after the fit, the smoothing term weighs against
    how well each frame pins a joint: a joint whose point is missing in a frame is interpolated from
    both sides of the gap, and the first and last frames are not left to a one-sided filter.
    """
    from scipy import sparse

    F, nx = X0.shape
    sw = np.sqrt(weights)[..., None]
    targets = np.where(weights[..., None] > 0, np.nan_to_num(targets), 0.0)
    coef = {1: [-1.0, 1.0], 2: [1.0, -2.0, 1.0], 3: [-1.0, 3.0, -3.0, 1.0]}[order]
    D = sparse.diags(coef, list(range(len(coef))), shape=(F - len(coef) + 1, F))
    S = sparse.kron((D.T @ D).tocsr(), sparse.diags(np.asarray(smooth_w, float) ** 2)).tocsr()
    lo, hi = solver.lo, solver.hi

    def misfits(X):
        return (solver.points(bones, ends, X) - targets) * sw

    def cost(X, r):
        return float((r ** 2).sum() + X.ravel() @ (S @ X.ravel()))

    X = np.clip(X0, lo, hi)
    r = misfits(X)
    c = cost(X, r)
    mu = 1e-3
    with threadpool_limits(limits=1, user_api="blas"):
        for _ in range(iterations):
            _, J = solver.points_jacobian(bones, ends, X)
            Jw = (J * sw[..., None]).reshape(F, -1, nx)
            blocks = np.einsum("fmi,fmj->fij", Jw, Jw)
            grad = np.einsum("fmi,fm->fi", Jw, r.reshape(F, -1))
            H = sparse.block_diag(list(blocks), format="csr") + S
            g = grad.ravel() + S @ X.ravel()
            while True:
                step = _solve_banded(H + sparse.diags(mu * (H.diagonal() + 1e-9)), -g, order * nx).reshape(F, nx)
                Xn = np.clip(X + step, lo, hi)
                rn = misfits(Xn)
                cn = cost(Xn, rn)
                if cn <= c or mu > 1e6:
                    break
                mu *= 10
            if cn > c:
                break
            done = c - cn <= 1e-10 * max(c, 1e-12)
            X, r, c, mu = Xn, rn, cn, max(mu / 10, 1e-9)
            if done:
                break
    return X


def _solve_banded(A, b, bandwidth: int) -> np.ndarray:
    """Solve A x = b for a symmetric positive definite sparse A whose entries lie within ``bandwidth`` of
    the diagonal (frames in order: a frame couples to its neighbours only): banded Cholesky, linear in
    the number of frames, where a general sparse LU spent half a second on 36 frames."""
    from scipy.linalg import solveh_banded

    A = A.tocoo()
    A.sum_duplicates()
    upper = A.row <= A.col
    ab = np.zeros((bandwidth + 1, A.shape[0]))
    ab[bandwidth + A.row[upper] - A.col[upper], A.col[upper]] = A.data[upper]
    return solveh_banded(ab, b, check_finite=False)


def observable_axes(solver: PoseSolver, bones, ends, x, tol: float = 1e-3) -> np.ndarray:
    """Which parameters the points pin down at ``x``: those with no share in the Jacobian's null space
    (a roll about a bone's own axis seen by a point on that axis, a bone with no point beyond it)."""
    if len(bones) == 0:
        return np.zeros(len(x), bool)
    _, J = solver.points_jacobian(bones, ends, x)
    J = J.reshape(-1, len(x))
    _, s, Vt = np.linalg.svd(J, full_matrices=True)
    s = np.concatenate([s, np.zeros(len(x) - len(s))]) if len(s) < len(x) else s
    null = Vt[s < tol * max(s.max(), 1e-12)]
    return (null ** 2).sum(axis=0) < 0.5


def fit_keypoints(skeleton: Skeleton, tracks: Tracks, fps: float, limits: np.ndarray | None = None,
                  min_score: float = 0.5, smoothing: float = 0.5, smooth_mm: float = 10.0, order: int = 3,
                  source: str = "keypoints") -> Fit:
    """Fit ``skeleton``'s joint rotations and root move to ``tracks`` (already at the scene's rate).

    Two passes. Frame by frame, bounded least squares from the previous frame's solution with a
    light pull (``smoothing``, mm of misfit per radian) toward its constant-velocity prediction: a
    start near the answer for every frame. Then all frames at once (:func:`smooth_sequence`): the
    misfits plus ``smooth_mm`` (mm per radian, per mm for the root's move) times every parameter's
    third difference between frames (``order``). Keypoint noise is independent from frame to frame,
    motion is not: at the default the term passes a distal segment's motions slower than about fps / 8
    and roughly halves its angle noise; 0 skips the pass (docs/animation.md has the measurements).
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
    used = (tracks.score >= min_score) & ~np.isnan(tracks.points).any(axis=2)
    weights = np.where(used, np.clip(tracks.score, 0, None), 0.0)
    X = np.zeros((frames, nparam))
    x_prev = np.clip(np.zeros(nparam), lo, hi)
    x_prev2 = None
    for f in range(frames):
        ok = used[f]
        target = tracks.points[f][ok]
        bo, eo = bone_of[ok], end_of[ok]
        pred = x_prev if x_prev2 is None else x_prev + (x_prev - x_prev2)
        pred = np.clip(pred, lo, hi)
        prior_w = np.full(nparam, smoothing)
        prior_w[:3] = smoothing * 0.1  # the root's move has no rest to return to: damp it lightly
        if f == 0:
            prior_w *= 0.01  # the first frame has no past to lean on
            if skeleton.root == 0 and free[0].all():
                pred = _align_root(skeleton, bo, eo, target, pred, lo, hi)
        # With the sequence pass to follow, this is a start: a looser tolerance saves half its time.
        x = solver.solve(bo, eo, target, weights[f][ok], pred, pred, prior_w, tol=1e-6 if smooth_mm else 1e-10)
        x_prev2, x_prev = (x_prev.copy() if f > 0 else x.copy()), x.copy()
        X[f] = x
    if smooth_mm and frames > order:
        X = smooth_sequence(solver, bone_of, end_of, tracks.points, weights, X, np.full(nparam, float(smooth_mm)),
                            order=order)
    angles = np.empty((frames, n, 3))
    location = np.empty((frames, 3))
    observable = np.zeros((frames, n, 3), bool)
    for f in range(frames):
        angles[f], location[f] = solver.unpack(X[f])
        ok = used[f]
        seen = observable_axes(solver, bone_of[ok], end_of[ok], X[f])[solver.nloc:]
        observable[f][free] = seen
    _, H, T = skeleton.pose(angles, location)
    P = np.where(end_of[None, :, None] == 1, T[:, bone_of], H[:, bone_of])
    error = np.where(np.isnan(tracks.points).any(axis=2), np.nan, np.linalg.norm(P - tracks.points, axis=2))
    return Fit(Motion(list(skeleton.names), angles, location, fps), list(tracks.parts), error, used, observable, free)
