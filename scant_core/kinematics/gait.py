"""Procedural walking for a six-legged rig when no recording exists: alternating tripod and wave gaits.

The body moves forward at a steady ``stride × frequency``; each foot is
planted on the ground plane (the lowest rest foot) for ``duty`` of its cycle
and swings forward along a raised half-sine for the rest. A foot's place is
chosen so that mid-stance finds it where the rest pose holds it, relative to
the body, and the leg's joints are solved by inverse kinematics to reach it.
Tripod: front and hind legs of one side with the middle leg of the other
swing together, half a cycle from the other three (duty 0.5). Wave: one leg
at a time, back to front along each side, the sides half a cycle apart (duty
5/6).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .ik import PoseSolver, default_limits
from .skeleton import Motion, Skeleton

UP = np.array([0.0, 0.0, 1.0])


@dataclass
class Leg:
    bones: list[int]  # root's child first, the foot's bone last
    side: int  # 0 left, 1 right
    rank: int  # 0 the front leg of its side


@dataclass
class Gait:
    motion: Motion
    legs: list[Leg]
    feet: np.ndarray  # (frames, legs, 3): where each foot was placed
    stance: np.ndarray  # (frames, legs) bool
    ground_z: float
    stride: float
    cycles: float
    leg_length: float


def find_legs(skeleton: Skeleton) -> tuple[list[Leg], np.ndarray, np.ndarray]:
    """The legs (chains from the root whose first bone's name holds 'leg'), the forward and left directions."""
    r = skeleton.root
    fwd = skeleton.tails[r] - skeleton.heads[r]
    fwd = fwd - (fwd @ UP) * UP
    fwd /= np.linalg.norm(fwd)
    left = np.cross(UP, fwd)
    chains = []
    for c in skeleton.children(r):
        if "leg" not in skeleton.names[c].lower():
            continue
        chain = [c]
        while skeleton.children(chain[-1]):
            chain.append(skeleton.children(chain[-1])[0])
        chains.append(chain)
    if len(chains) < 2:
        raise ValueError("the rig has no legs to walk on (bones below the root named '...leg...')")
    legs = []
    for side in (0, 1):
        mine = [ch for ch in chains if ((skeleton.heads[ch[0]] - skeleton.heads[r]) @ left > 0) == (side == 0)]
        mine.sort(key=lambda ch: -(skeleton.heads[ch[0]] @ fwd))
        legs += [Leg(ch, side, k) for k, ch in enumerate(mine)]
    return legs, fwd, left


def phases(legs: list[Leg], kind: str) -> np.ndarray:
    per_side = max(lg.rank for lg in legs) + 1
    if kind == "tripod":
        return np.array([0.5 * ((lg.rank + lg.side) % 2) for lg in legs])
    if kind == "wave":
        return np.array([0.5 * lg.side + (per_side - 1 - lg.rank) / (2 * per_side) for lg in legs])
    raise ValueError(f"gait {kind!r}: choose tripod or wave")


def _swing(p):
    """Progress (0 -> 1) and lift (0 -> 1 -> 0) through a swing, from its phase 0..1."""
    return 0.5 - 0.5 * np.cos(np.pi * p), np.sin(np.pi * p)


def walk(skeleton: Skeleton, kind: str = "tripod", fps: float = 24.0, frames: int | None = None,
         cycles: float = 2.0, frequency: float = 1.0, stride: float | None = None, duty: float | None = None,
         lift: float | None = None, limits: np.ndarray | None = None) -> Gait:
    """A walk of ``cycles`` gait cycles (or ``frames`` frames) at ``frequency`` Hz; ``stride``: mm per cycle
    (default 0.35 leg lengths); ``lift``: swing height (default 0.12 leg lengths)."""
    legs, fwd, _ = find_legs(skeleton)
    duty = {"tripod": 0.5, "wave": 5 / 6}.get(kind, 0.5) if duty is None else float(duty)
    if not 0.0 < duty < 1.0:
        raise ValueError(f"duty factor {duty}: must lie between 0 and 1 (the fraction of a cycle a foot is down)")
    if frequency <= 0:
        raise ValueError(f"gait frequency {frequency} Hz: must be positive")
    phi = phases(legs, kind)
    leg_len = float(np.mean([skeleton.lengths[lg.bones].sum() for lg in legs]))
    stride = 0.35 * leg_len if stride is None else float(stride)
    lift = 0.12 * leg_len if lift is None else float(lift)
    n = frames if frames else int(round(cycles * fps / frequency)) + 1
    t = np.arange(n) / fps
    cycles = (n - 1) / fps * frequency
    nb = len(skeleton.names)
    zero = np.zeros((nb, 3))
    _, H0, T0 = skeleton.pose(zero)
    rest_feet = np.array([T0[lg.bones[-1]] for lg in legs])
    ground = float(rest_feet[:, 2].min())
    body = np.outer(stride * frequency * t, fwd)  # the body's steady forward move
    lim = np.radians(default_limits(skeleton) if limits is None else limits)
    r = skeleton.root
    angles = np.zeros((n, nb, 3))
    feet = np.zeros((n, len(legs), 3))
    stance = np.zeros((n, len(legs)), bool)
    location = body @ skeleton.rest[r]  # world move -> the root's rest frame (row vectors: R^T d)
    for k, lg in enumerate(legs):
        u = frequency * t + phi[k]
        cyc, ph = np.floor(u), u - np.floor(u)
        down = ph < duty
        prog, up = _swing(np.clip((ph - duty) / (1 - duty), 0, 1))
        along = stride * (cyc + np.where(down, 0.0, prog)) + stride * (duty / 2 - phi[k])
        base = rest_feet[k] - (rest_feet[k] @ UP) * UP + ground * UP
        feet[:, k] = base + np.outer(along, fwd) + np.outer(np.where(down, 0.0, lift * up), UP)
        stance[:, k] = down
    # The legs' joints by IK, frame by frame from the last frame's solution; only leg bones move, and a
    # small pull toward the last frame keeps the redundant joints (six angles for three coordinates) steady.
    leg_bones = sorted(b for lg in legs for b in lg.bones)
    only_legs = np.zeros_like(lim)
    only_legs[leg_bones] = lim[leg_bones]
    solver = PoseSolver(skeleton, only_legs, move_root=False)
    foot_bones = np.array([lg.bones[-1] for lg in legs])
    tails = np.ones(len(legs), int)
    x = np.clip(np.zeros(len(solver.lo)), solver.lo, solver.hi)
    for f in range(n):
        x = solver.solve(foot_bones, tails, feet[f], np.ones(len(legs)), x, x, np.full(len(x), 0.01), location[f])
        angles[f] = solver.unpack(x, location[f])[0]
    motion = Motion(list(skeleton.names), angles, location, fps)
    return Gait(motion, legs, feet, stance, ground, stride, cycles, leg_len)
