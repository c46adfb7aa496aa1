"""Keypoints of a rig: every bone's head, and the tail of every bone without children.

A bone whose head coincides with its parent's head (the abdomen on the thorax) shares that
keypoint; a bone that starts at its parent's tail (a tibia at the knee) names the joint. The
skeleton joins each bone's head keypoint to its tail keypoint (the child's head or its own tip).
For visibility, a keypoint counts as seen where the first surface on the ray from the camera
belongs to one of the bones meeting at it (``joint_bones``), within ``tolerance`` of it.
"""

from __future__ import annotations

import numpy as np

from .labels import Category


def rig_keypoints(bones: list[dict], eps: float = 1e-4) -> dict:
    """``bones``: dicts with name, parent (or None), head, tail (rest, any frame), in parent-first order.

    Returns ``keypoints`` (list of {name, bone, end: 'head'|'tail'}), ``skeleton`` (pairs of keypoint
    names) and ``joint_bones`` (keypoint name -> bone names meeting there).
    """
    by = {b["name"]: b for b in bones}
    children: dict[str, list[str]] = {b["name"]: [] for b in bones}
    for b in bones:
        if b.get("parent"):
            children[b["parent"]].append(b["name"])
    head_kp: dict[str, str] = {}
    keypoints: list[dict] = []
    joint: dict[str, list[str]] = {}

    def close(a, c):
        return float(np.linalg.norm(np.asarray(a, float) - np.asarray(c, float))) < eps

    for b in bones:
        name, parent = b["name"], b.get("parent")
        shared = parent and close(b["head"], by[parent]["head"])
        if shared:
            head_kp[name] = head_kp[parent]
            joint[head_kp[name]].append(name)
            continue
        head_kp[name] = name
        keypoints.append({"name": name, "bone": name, "end": "head"})
        joint[name] = [name] + ([parent] if parent else [])
        if parent:  # siblings at the same joint (rare) are found when they are added
            for other in children[parent]:
                if other != name and other in head_kp and close(by[other]["head"], b["head"]):
                    joint[name].append(other)
    skeleton = []
    for b in bones:
        name = b["name"]
        at_tail = [c for c in children[name] if close(by[c]["head"], b["tail"])]
        if at_tail:
            tail = head_kp[at_tail[0]]
        elif not children[name]:
            tail = f"{name}_tip"
            keypoints.append({"name": tail, "bone": name, "end": "tail"})
            joint[tail] = [name]
        else:
            continue  # a bone whose children start elsewhere ends in no keypoint
        if tail != head_kp[name]:
            skeleton.append((head_kp[name], tail))
    return {"keypoints": keypoints, "skeleton": skeleton,
            "joint_bones": {k: sorted(set(v)) for k, v in joint.items()}}


def with_landmarks(rig: dict, landmarks: list[dict]) -> dict:
    """``rig`` (from :func:`rig_keypoints`) with named landmarks added as keypoints after the joints.

    ``landmarks``: dicts with name, bone (the bone carrying it) and object (the empty in the prepared
    .blend). A landmark is seen where the first surface on the ray from the camera is its own
    individual's, at the landmark (it lies on the surface; the bone of the face there does not
    matter: a landmark at a joint sits on either segment). A name that a joint already has gets a
    ``landmark_`` prefix; the skeleton does not join landmarks."""
    out = {"keypoints": list(rig["keypoints"]), "skeleton": list(rig["skeleton"]),
           "joint_bones": dict(rig["joint_bones"])}
    taken = {k["name"] for k in out["keypoints"]}
    for lm in landmarks:
        name = lm["name"] if lm["name"] not in taken else f"landmark_{lm['name']}"
        if name in taken:
            raise ValueError(f"landmark {lm['name']!r} is placed twice on the specimen (remove one and save)")
        taken.add(name)
        out["keypoints"].append({"name": name, "bone": lm["bone"], "end": "landmark", "object": lm["object"]})
        out["joint_bones"][name] = [lm["bone"]]
    return out


def category_for(name: str, rig: dict) -> Category:
    """The ``Category`` of a rig described by :func:`rig_keypoints`. Left/right keypoints swap with
    their mirror by name; a sided one without a mirror (a one-sided rig) maps to itself."""
    from .labels import _mirror_name

    names = tuple(k["name"] for k in rig["keypoints"])
    pairs = tuple((a, _mirror_name(a)) for a in names if _mirror_name(a) in names and a < _mirror_name(a))
    return Category(name, names, tuple(tuple(p) for p in rig["skeleton"]), flip_pairs=pairs)
