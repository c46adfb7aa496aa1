"""A skeleton's forward kinematics in numpy, with Blender's bone conventions.

Each bone has a rest frame (its Y axis along head -> tail, X and Z from the
roll, as Blender's ``vec_roll_to_mat3`` makes them) and a local rotation, an
Euler XYZ triple in that frame (Blender's ``rotation_euler`` in mode 'XYZ':
R = Rz Ry Rx). A bone's posed frame is its parent's posed frame times the rest
offset between them times its own rotation, exactly as Blender poses an
armature, so angles found here play back unchanged on a Blender rig. The root
may also move: its ``location`` is in the root's rest frame (Blender's pose
location), in the armature's units (mm here).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def rest_matrix(head, tail, roll: float = 0.0) -> np.ndarray:
    """A bone's rest rotation (columns: its X, Y, Z axes) from head, tail and roll, as Blender computes it."""
    nor = np.asarray(tail, float) - np.asarray(head, float)
    n = np.linalg.norm(nor)
    if n < 1e-12:
        raise ValueError("a bone of zero length has no direction")
    x, y, z = nor / n
    theta, theta_alt = 1.0 + y, x * x + z * z
    if theta > 6.1e-3 or theta_alt > (2.5e-4) ** 2:
        if theta <= 6.1e-3:  # Blender's series for bones pointing almost along -Y
            theta = 0.5 * theta_alt + 0.125 * theta_alt * theta_alt
        b = np.array([[1 - x * x / theta, x, -x * z / theta],
                      [-x, y, -z],
                      [-x * z / theta, z, 1 - z * z / theta]])
    else:
        b = np.diag([-1.0, -1.0, 1.0])
    if roll:
        b = axis_angle(nor / n, roll) @ b
    return b


def axis_angle(axis, angle: float) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def euler_xyz(angles) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of Euler XYZ angles (..., 3) in radians: R = Rz @ Ry @ Rx (Blender's 'XYZ')."""
    a = np.asarray(angles, float)
    cx, cy, cz = np.cos(a[..., 0]), np.cos(a[..., 1]), np.cos(a[..., 2])
    sx, sy, sz = np.sin(a[..., 0]), np.sin(a[..., 1]), np.sin(a[..., 2])
    R = np.empty(a.shape[:-1] + (3, 3))
    R[..., 0, 0] = cy * cz
    R[..., 0, 1] = sx * sy * cz - cx * sz
    R[..., 0, 2] = cx * sy * cz + sx * sz
    R[..., 1, 0] = cy * sz
    R[..., 1, 1] = sx * sy * sz + cx * cz
    R[..., 1, 2] = cx * sy * sz - sx * cz
    R[..., 2, 0] = -sy
    R[..., 2, 1] = sx * cy
    R[..., 2, 2] = cx * cy
    return R


def matrix_to_euler_xyz(R) -> np.ndarray:
    """Euler XYZ angles (radians) of rotation matrices: the inverse of :func:`euler_xyz`."""
    R = np.asarray(R, float)
    y = np.arcsin(np.clip(-R[..., 2, 0], -1.0, 1.0))
    x = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    z = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    return np.stack([x, y, z], axis=-1)


@dataclass
class Skeleton:
    """Bones in parent-before-child order with rest heads, tails and frames (armature coordinates)."""

    names: list[str]
    parents: np.ndarray  # index of each bone's parent, -1 for a root
    heads: np.ndarray  # (n, 3)
    tails: np.ndarray  # (n, 3)
    rest: np.ndarray = field(default=None)  # (n, 3, 3) rest rotations; roll 0 when not given

    def __post_init__(self):
        self.parents = np.asarray(self.parents, int)
        self.heads = np.asarray(self.heads, float).reshape(-1, 3)
        self.tails = np.asarray(self.tails, float).reshape(-1, 3)
        if self.rest is None:
            self.rest = np.stack([rest_matrix(h, t) for h, t in zip(self.heads, self.tails)])
        self.rest = np.asarray(self.rest, float)
        for i, p in enumerate(self.parents):
            if p >= i:
                raise ValueError(f"bone {self.names[i]!r} comes before its parent: order bones parent first")
        self.index = {n: i for i, n in enumerate(self.names)}
        # Rest offsets parent -> child: rotation and the child's head in the parent's rest frame.
        self._offset_R = np.empty_like(self.rest)
        self._offset_t = np.zeros((len(self.names), 3))
        for i, p in enumerate(self.parents):
            if p < 0:
                self._offset_R[i] = self.rest[i]
            else:
                self._offset_R[i] = self.rest[p].T @ self.rest[i]
                self._offset_t[i] = self.rest[p].T @ (self.heads[i] - self.heads[p])

    @classmethod
    def from_bones(cls, bones) -> "Skeleton":
        """From ``scant_core.postprocess.rig.Bone`` records (any order)."""
        by = {b.name: b for b in bones}
        order, seen = [], set()

        def visit(b):
            if b.name in seen:
                return
            if b.parent:
                if b.parent not in by:
                    raise ValueError(f"bone {b.name!r} names a parent {b.parent!r} that is not in the skeleton")
                visit(by[b.parent])
            seen.add(b.name)
            order.append(b)

        for b in bones:
            visit(b)
        idx = {b.name: i for i, b in enumerate(order)}
        return cls([b.name for b in order], [idx[b.parent] if b.parent else -1 for b in order],
                   [b.head for b in order], [b.tail for b in order])

    @property
    def lengths(self) -> np.ndarray:
        return np.linalg.norm(self.tails - self.heads, axis=1)

    @property
    def root(self) -> int:
        return int(np.flatnonzero(self.parents < 0)[0])

    def children(self, i: int) -> list[int]:
        return np.flatnonzero(self.parents == i).tolist()

    def descendants(self, i: int) -> list[int]:
        out, stack = [], [i]
        while stack:
            j = stack.pop()
            out.append(j)
            stack += self.children(j)
        return sorted(out)

    def pose(self, angles, root_location=None):
        """Posed frames of every bone: rotations (..., n, 3, 3), heads (..., n, 3), tails (..., n, 3).

        ``angles`` (..., n, 3) are local Euler XYZ rotations in radians; ``root_location`` (..., 3)
        moves the root in its rest frame. Leading dimensions (frames) broadcast.
        """
        a = np.asarray(angles, float)
        local = euler_xyz(a)
        lead = a.shape[:-2]
        n = len(self.names)
        R = np.empty(lead + (n, 3, 3))
        H = np.empty(lead + (n, 3))
        loc = np.zeros(lead + (3,)) if root_location is None else np.asarray(root_location, float)
        for i, p in enumerate(self.parents):
            if p < 0:
                R[..., i, :, :] = self.rest[i] @ local[..., i, :, :]
                H[..., i, :] = self.heads[i] + loc @ self.rest[i].T
            else:
                Rp = R[..., p, :, :]
                R[..., i, :, :] = Rp @ self._offset_R[i] @ local[..., i, :, :]
                H[..., i, :] = H[..., p, :] + Rp @ self._offset_t[i]
        T = H + R[..., :, :, 1] * self.lengths[:, None]
        return R, H, T

    def scaled(self, lengths) -> "Skeleton":
        """The same layout and rest directions with other segment lengths (children keep their attachment:
        at the parent's tail when they started there, else at the same fraction along the parent)."""
        lengths = np.asarray(lengths, float)
        heads, tails = self.heads.copy(), self.tails.copy()
        d = (self.tails - self.heads) / self.lengths[:, None]
        for i, p in enumerate(self.parents):
            if p >= 0:
                # The child's head in the parent's frame, scaled by the parent's length change.
                off = self.heads[i] - self.heads[p]
                heads[i] = heads[p] + off * (lengths[p] / self.lengths[p])
            tails[i] = heads[i] + d[i] * lengths[i]
        return Skeleton(list(self.names), self.parents.copy(), heads, tails, self.rest.copy())


@dataclass
class Motion:
    """Joint angles over frames: ``angles`` (frames, bones, 3) Euler XYZ radians, root ``location`` (frames, 3)."""

    names: list[str]
    angles: np.ndarray
    location: np.ndarray
    fps: float

    def __post_init__(self):
        self.angles = np.asarray(self.angles, float)
        self.location = np.asarray(self.location, float).reshape(len(self.angles), 3)

    @property
    def frames(self) -> int:
        return len(self.angles)

    def on(self, skeleton: Skeleton) -> "Motion":
        """The same motion with its bones in ``skeleton``'s order (bones it lacks keep their rest pose)."""
        a = np.zeros((self.frames, len(skeleton.names), 3))
        for j, n in enumerate(self.names):
            if n in skeleton.index:
                a[:, skeleton.index[n]] = self.angles[:, j]
        return Motion(list(skeleton.names), a, self.location.copy(), self.fps)


def joint_axes(skeleton: Skeleton, angles, root_location=None):
    """A pose and, for every bone, the world axes its three Euler angles turn about.

    Returns (R, H, T, W): posed rotations, heads, tails and W (..., n, 3, 3) with W[..., i, k] the axis
    of angle k of bone i, so that a point moving with bone i changes by W[i, k] x (p - H[i]) per radian.
    Leading dimensions (frames) broadcast, as in :meth:`Skeleton.pose`.
    """
    a = np.asarray(angles, float)
    R, H, T = skeleton.pose(a, root_location)
    # The frame each bone's rotation acts in: its rest frame under the root, else the parent's posed
    # frame times the rest offset.
    A = np.empty(R.shape)
    for i, p in enumerate(skeleton.parents):
        A[..., i, :, :] = skeleton.rest[i] if p < 0 else R[..., p, :, :] @ skeleton._offset_R[i]
    cy, sy = np.cos(a[..., 1]), np.sin(a[..., 1])
    cz, sz = np.cos(a[..., 2]), np.sin(a[..., 2])
    # L = Rz Ry Rx: x turns about Rz Ry e_x, y about Rz e_y, z about e_z (all then carried by A).
    local = np.stack([np.stack([cz * cy, sz * cy, -sy], -1),
                      np.stack([-sz, cz, np.zeros_like(cz)], -1),
                      np.broadcast_to([0.0, 0.0, 1.0], cz.shape + (3,))], -2)  # (..., n, 3 axes, 3)
    W = np.einsum("...ij,...kj->...ki", A, local)
    return R, H, T, W
