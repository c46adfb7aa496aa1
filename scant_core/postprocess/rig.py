"""Skeletons for rigid-segment rigging: bones from joint positions, one bone per vertex.

An arthropod's cuticle does not bend within a segment, so each vertex belongs
to exactly one bone with full weight: posing then moves every segment as a
rigid body, which is what straightening a curled abdomen or spreading a leg
for measurement needs. Joints come from the user (an armature placed in
Blender) or, for the synthetic specimen and only when asked for by name (the
add-on's ``use_ground_truth``: benchmarks and tests), from ``ground_truth/specimen.json``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Bone:
    name: str
    head: tuple[float, float, float]
    tail: tuple[float, float, float]
    parent: str | None = None


# Which bone each synthetic segment label moves with.
def bone_for_label(label: str) -> str | None:
    if label == "pin":
        return None
    if label.startswith("wing_"):
        return "thorax"  # wings are carried by the thorax (no bone of their own)
    return label


def skeleton_from_joints(joints: dict) -> list[Bone]:
    """The synthetic arthropod's skeleton: thorax root, head, abdomen, three bones per leg, two per antenna."""
    b = {k: np.asarray(v, float) for k, v in joints["body"].items()}
    bones = [
        Bone("thorax", tuple(b["waist"]), tuple(b["neck"])),
        Bone("head", tuple(b["neck"]), tuple(2 * b["head"] - b["neck"]), "thorax"),
        Bone("abdomen", tuple(b["waist"]), tuple(2 * b["abdomen"] - b["waist"]), "thorax"),
    ]
    for name, j in joints.items():
        if name.startswith("leg_"):
            bones += [Bone(f"{name}_femur", tuple(j["base"]), tuple(j["knee"]), "thorax"),
                      Bone(f"{name}_tibia", tuple(j["knee"]), tuple(j["ankle"]), f"{name}_femur"),
                      Bone(f"{name}_tarsus", tuple(j["ankle"]), tuple(j["tip"]), f"{name}_tibia")]
        elif name.startswith("antenna_"):
            bones += [Bone(f"{name}_scape", tuple(j["base"]), tuple(j["elbow"]), "head"),
                      Bone(f"{name}_flagellum", tuple(j["elbow"]), tuple(j["tip"]), f"{name}_scape")]
    return bones


def labels_from_truth(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, labels: np.ndarray,
                      names: list[str]) -> list[str]:
    """The segment label of the nearest true surface for each point (synthetic scans)."""
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    _, _, tri = trimesh.proximity.closest_point(mesh, np.asarray(points, float))
    return [names[i] for i in np.asarray(labels)[tri]]


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    t = np.clip(((p - a) @ ab) / max(ab @ ab, 1e-12), 0.0, 1.0)
    return np.linalg.norm(p - (a + np.outer(t, ab)), axis=1)


def assign_bones(points: np.ndarray, bones: list[Bone], labels: list[str] | None = None) -> np.ndarray:
    """Index into ``bones`` for every point: by segment label when known, else the nearest bone.

    Points whose label has no bone (the pin) get -1.
    """
    p = np.asarray(points, float)
    index = {bn.name: i for i, bn in enumerate(bones)}
    if labels is not None:
        return np.array([index.get(bone_for_label(lb) or "", -1) for lb in labels], dtype=np.int64)
    d = np.stack([_segment_distance(p, np.asarray(bn.head), np.asarray(bn.tail)) for bn in bones], axis=1)
    return d.argmin(axis=1)
