"""Retargeting: a motion recorded on one specimen played on another of the same layout.

Local joint rotations carry over between rigs whose bones share names; what
differs is size. The root's move is scaled by the ratio of the rigs' leg
lengths (a smaller animal covers less ground with the same joint motion), and
keypoint tracks are first fitted on a skeleton with the recorded animal's own
segment lengths (measured from the tracks), so that the joint angles, not the
proportions, are what is transferred.
"""

from __future__ import annotations

import numpy as np

from .io import Tracks
from .ik import skeleton_points
from .skeleton import Motion, Skeleton


def size(skeleton: Skeleton) -> float:
    """The rig's characteristic length: the mean length of its legs (chains from the root named '...leg...'),
    or the sum of all bones for a rig without legs."""
    legs = [c for c in skeleton.children(skeleton.root) if "leg" in skeleton.names[c].lower()]
    if not legs:
        return float(skeleton.lengths.sum())
    return float(np.mean([skeleton.lengths[skeleton.descendants(c)].sum() for c in legs]))


def retarget_motion(motion: Motion, source: Skeleton, target: Skeleton) -> Motion:
    """``motion`` (on ``source``) for ``target``: angles by bone name, the root's move scaled by size."""
    missing = [n for n in motion.names if n not in target.index]
    if missing:
        raise ValueError(f"the target rig has no bone {missing[0]!r}: retargeting needs the same layout")
    scale = size(target) / size(source)
    m = motion.on(target)
    # The root's move is in the root's rest frame: turn it into the world, scale, and back.
    world = motion.location @ source.rest[source.root].T * scale
    return Motion(m.names, m.angles, world @ target.rest[target.root], m.fps)


def lengths_from_tracks(skeleton: Skeleton, tracks: Tracks) -> np.ndarray:
    """Each bone's length as the tracks show it (median over frames); bones the tracks do not span are
    scaled by the median ratio of those they do."""
    pts = skeleton_points(skeleton)
    rest = {}
    for j, p in enumerate(tracks.parts):
        b, e = pts[p]
        rest[j] = (skeleton.heads, skeleton.tails)[e][b]
    # A bone's end is any tracked point at the same place in the rest pose (a joint shared with the
    # parent or a sibling: those stay together in every pose).
    at = {}
    for i in range(len(skeleton.names)):
        for e, q in ((0, skeleton.heads[i]), (1, skeleton.tails[i])):
            j = next((j for j, r in rest.items() if np.linalg.norm(r - q) < 1e-6), None)
            if j is not None:
                at[(i, e)] = np.where((tracks.score[:, j] > 0)[:, None], tracks.points[:, j], np.nan)
    measured = np.full(len(skeleton.names), np.nan)
    for i in range(len(skeleton.names)):
        if (i, 0) in at and (i, 1) in at:
            d = np.linalg.norm(at[(i, 1)] - at[(i, 0)], axis=1)
            if np.isfinite(d).any():
                measured[i] = np.nanmedian(d)
    ok = np.isfinite(measured)
    ratio = np.median(measured[ok] / skeleton.lengths[ok]) if ok.any() else 1.0
    return np.where(ok, measured, skeleton.lengths * ratio)
