"""What a synthetic sample looks like, drawn from its seed: poses, individuals, camera, lights, background.

Plain NumPy (no Blender): the render worker (the add-on's helper ``synth_render.py``) calls
:func:`draw_sample` with the sample's seed and the rig's description and builds exactly that scene,
so a sample is reproducible from ``(seed, rig, options)`` alone and its parameters are written
beside it. Units are the model's (mm); angles in degrees.

Joint limits: every bone turns about two anatomical axes, ``forward`` (about the vertical, the
tail moving towards the head end, +x) and ``up`` (about the horizontal axis across the bone, the
tail moving up), each within ``[min, max]`` (asymmetric where the joint is: a femur lifts further
than it drops). The limits live on the rig (the pose bone's custom property ``scant_limits_deg``,
``[forward_min, forward_max, up_min, up_max]``, editable in Blender); :func:`default_limits` fills
in bones that have none. Poses: ``random`` (every bone independently, so left and right differ),
``symmetric`` (a right bone copies its left mirror), ``gait`` (one moment of a walk: a tripod or
wave gait from ``scant_core.kinematics.gait`` at a random phase, its legs' joints solved by inverse
kinematics so that the stance feet stand on the ground) or ``mixed`` (one of the three per individual).

A pose maps each bone to ``[forward, up]`` degrees, or, for a gait, to a rotation vector ``[x, y, z]``
(degrees, about axes in the rig's rest orientation: the bone's turn relative to its parent, as the
walk solved it).
"""

from __future__ import annotations

import colorsys
import hashlib
import re

import numpy as np

from .labels import _mirror_name

POSE_MODES = ("random", "symmetric", "gait", "mixed")

# (pattern on the bone name, [forward_min, forward_max, up_min, up_max]) in degrees; first match wins.
LIMITS_DEG: tuple[tuple[str, tuple[float, float, float, float]], ...] = (
    (r"^thorax$", (0.0, 0.0, 0.0, 0.0)),  # the root: the individual's own yaw places it
    (r"^head$", (-20.0, 20.0, -15.0, 20.0)),
    (r"^abdomen$", (-15.0, 15.0, -20.0, 12.0)),
    (r"femur$", (-30.0, 30.0, -15.0, 30.0)),
    (r"tibia$", (-12.0, 12.0, -30.0, 20.0)),
    (r"tarsus$", (-10.0, 10.0, -25.0, 15.0)),
    (r"scape$", (-25.0, 35.0, -20.0, 35.0)),
    (r"flagellum$", (-25.0, 25.0, -25.0, 25.0)),
    (r"", (-10.0, 10.0, -10.0, 10.0)),  # any other bone: a little play
)

def default_limits(bone: str) -> list[float]:
    """``[forward_min, forward_max, up_min, up_max]`` (degrees) for a bone without limits on the rig."""
    for pattern, lim in LIMITS_DEG:
        if re.search(pattern, bone):
            return list(lim)
    raise AssertionError("the catch-all pattern matches every name")


def sample_seed(seed: int, index: int) -> int:
    """The seed of sample ``index`` of a data set drawn with ``seed`` (independent streams per sample)."""
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1, np.uint32)[0])


def _clip(value: float, lim) -> float:
    return float(min(max(value, lim[0]), lim[1]))


GAIT_KINDS = ("tripod", "wave")
GAIT_FRAMES = 12  # solved frames per gait cycle: the phases a gait pose is drawn from
_GAITS: dict = {}  # (bones, kind) -> GaitCycle: one walk solved per rig and gait per process


class GaitCycle:
    """One cycle of a walk of a rig (``bones``: dicts with name, parent, head, tail, limits; parents first).

    The joint limits the walk is solved within (``limits_deg``: bones x (X, Y, Z) x (min, max), Euler
    XYZ in each bone's rest frame, roll 0) come from the rig's: a bone's X turn (about its across axis)
    within the smaller of its ``up`` bounds, its Z turn (about its other axis, near the vertical for a
    leg's sideways bones) within the smaller of its ``forward`` bounds, no twist; symmetric because the
    axes' signs differ by side."""

    def __init__(self, bones: list[dict], kind: str, angles=None):
        from ..kinematics.gait import walk
        from ..kinematics.skeleton import Skeleton

        index = {b["name"]: i for i, b in enumerate(bones)}
        self.skeleton = Skeleton([b["name"] for b in bones], [index[b["parent"]] if b.get("parent") else -1
                                                              for b in bones],
                                 [b["head"] for b in bones], [b["tail"] for b in bones])
        lim = np.zeros((len(bones), 3, 2))
        for i, b in enumerate(bones):
            f0, f1, u0, u1 = b["limits"]
            up, fwd = min(abs(u0), abs(u1)), min(abs(f0), abs(f1))
            lim[i] = [[-up, up], [0.0, 0.0], [-fwd, fwd]]
        self.limits_deg = lim
        self.kind = kind
        if angles is None:  # one cycle at 1 Hz sampled GAIT_FRAMES times, plus its closing frame
            g = walk(self.skeleton, kind, fps=GAIT_FRAMES, frames=GAIT_FRAMES + 1, frequency=1.0, limits=lim)
            angles = g.motion.angles
        self.angles = np.asarray(angles, float)  # (frames, bones, 3) radians, Euler XYZ in each bone's rest frame

    def euler_deg(self, phase: float) -> np.ndarray:
        """(bones, 3) Euler XYZ degrees at the solved frame nearest ``phase`` (0..1) of the cycle. (Not
        interpolated: angles between two solutions can put a stance foot a few percent of a leg below
        the ground.)"""
        k = int(round((float(phase) % 1.0) * GAIT_FRAMES)) % GAIT_FRAMES
        return np.degrees(self.angles[k])

    def pose(self, phase: float) -> dict[str, list[float]]:
        """Per bone the rotation vector (degrees, rest orientation) of its turn at ``phase``."""
        from ..kinematics.skeleton import euler_xyz

        out = {}
        for i, (name, e) in enumerate(zip(self.skeleton.names, np.radians(self.euler_deg(phase)))):
            rest = self.skeleton.rest[i]
            W = rest @ euler_xyz(e) @ rest.T  # the local turn seen in the rest orientation
            # The rotation vector: sin(angle) times the axis from the skew part, the cosine from the trace
            # (atan2 of both: exact for the small turns a walk has, where arccos of the trace is not).
            v = 0.5 * np.array([W[2, 1] - W[1, 2], W[0, 2] - W[2, 0], W[1, 0] - W[0, 1]])
            sin = float(np.linalg.norm(v))
            if sin < 1e-12:
                out[name] = [0.0, 0.0, 0.0]
                continue
            angle = float(np.arctan2(sin, 0.5 * (np.trace(W) - 1.0)))
            out[name] = [float(x) for x in np.degrees(angle) * v / sin]
        return out


def gait_cycle(bones: list[dict], kind: str, solved: dict | None = None) -> GaitCycle | None:
    """The cached walk of this rig (None where the rig has no legs to walk on). ``solved``: kind ->
    the cycle's angles as :func:`solve_gaits` stored them with the prepared rig (solving a walk takes
    seconds: once per model, not once per process)."""
    if solved and kind in solved:
        return GaitCycle(bones, kind, solved[kind]) if solved[kind] is not None else None
    key = (kind, tuple((b["name"], b.get("parent"), tuple(np.round(b["head"], 6)), tuple(np.round(b["tail"], 6)),
                        tuple(b["limits"])) for b in bones))
    if key not in _GAITS:
        try:
            _GAITS[key] = GaitCycle(bones, kind)
        except ValueError:  # no legs (bones below the root named ...leg...)
            _GAITS[key] = None
    return _GAITS[key]


def solve_gaits(bones: list[dict]) -> dict:
    """Kind -> one cycle's joint angles (JSON-ready lists; None for a rig without legs), for the rig's description."""
    out = {}
    for kind in GAIT_KINDS:
        cycle = gait_cycle(bones, kind)
        out[kind] = None if cycle is None else np.round(cycle.angles, 6).tolist()
    return out


def draw_pose(rng: np.random.Generator, bones: list[dict], mode: str) -> dict[str, list[float]]:
    """Per bone ``[forward, up]`` degrees within its limits (``bones``: dicts with name and limits)."""
    if mode not in ("random", "symmetric"):
        raise ValueError(f"pose mode {mode!r} is not one of random, symmetric (a gait: draw_gait)")
    names = {b["name"] for b in bones}
    lims = {b["name"]: b["limits"] for b in bones}
    pose: dict[str, list[float]] = {}
    for b in bones:
        name, (f0, f1, u0, u1) = b["name"], lims[b["name"]]
        if mode == "symmetric":
            mirror = _mirror_name(name)
            if mirror in pose and mirror in names:
                pose[name] = list(pose[mirror])  # angles are anatomical: the same numbers mirror the motion
                continue
        fwd, up = float(rng.uniform(f0, f1)), float(rng.uniform(u0, u1))
        pose[name] = [_clip(fwd, (f0, f1)), _clip(up, (u0, u1))]
    return pose


def draw_gait(rng: np.random.Generator, bones: list[dict], solved: dict | None = None) -> tuple[dict, dict] | None:
    """A moment of a walk: ``({kind, phase}, pose)``, or None where the rig cannot walk."""
    kind = str(rng.choice(GAIT_KINDS))
    phase = int(rng.integers(GAIT_FRAMES)) / GAIT_FRAMES  # a solved frame of the cycle
    cycle = gait_cycle(bones, kind, solved)
    if cycle is None:
        return None
    return {"kind": kind, "phase": phase}, cycle.pose(phase)


def _draw_colour_jitter(rng) -> dict:
    # Hue shift in turns, saturation and value factors, and contrast (Blender's Bright/Contrast node).
    return {"hue": float(rng.uniform(-0.04, 0.04)), "saturation": float(rng.uniform(0.7, 1.3)),
            "value": float(rng.uniform(0.75, 1.3)), "contrast": float(rng.uniform(-0.15, 0.3))}


def _place(rng, n: int, length: float) -> list[np.ndarray]:
    """Positions on the ground: the first at the origin, the others 0.85-1.4 body lengths from a
    placed one and at least 0.8 from every other (legs may touch; seen from the side they overlap)."""
    pts = [np.zeros(2)]
    for _ in range(200):
        if len(pts) == n:
            break
        base = pts[int(rng.integers(len(pts)))]
        a, r = rng.uniform(0, 2 * np.pi), rng.uniform(0.85, 1.4) * length
        p = base + r * np.array([np.cos(a), np.sin(a)])
        if min(np.linalg.norm(p - q) for q in pts) >= 0.8 * length:
            pts.append(p)
    return pts


def draw_sample(seed: int, rig: dict, options: dict | None = None) -> dict:
    """All the drawn parameters of one sample (JSON-ready).

    ``rig``: ``length_mm`` (the specimen's length) and ``bones`` (name, limits). ``options``:
    ``max_individuals`` (default 3), ``pose_mode`` (default ``mixed``), ``backgrounds`` (image or
    HDRI paths, sorted), ``dof`` (probability of depth of field, default 0.3), ``motion_blur``
    (probability of camera shake, default 0.2), ``animal_motion`` (probability that an individual
    moves while the shutter is open, default 0.15) and ``animal_motion_max`` (the farthest it moves
    then, in body lengths, default 0.03).
    """
    o = {"max_individuals": 3, "pose_mode": "mixed", "backgrounds": [], "dof": 0.3, **(options or {})}
    if o["pose_mode"] not in POSE_MODES:
        raise ValueError(f"pose mode {o['pose_mode']!r} is not one of {', '.join(POSE_MODES)}")
    rng = np.random.default_rng(int(seed))
    L = float(rig["length_mm"])
    n = int(rng.integers(1, int(o["max_individuals"]) + 1))
    spots = _place(rng, n, L)
    individuals = []
    for p in spots:
        mode = o["pose_mode"] if o["pose_mode"] != "mixed" else str(rng.choice(["random", "symmetric", "gait"]))
        position, yaw, scale = [float(p[0]), float(p[1])], float(rng.uniform(0, 360)), float(rng.uniform(0.85, 1.15))
        gait = draw_gait(rng, rig["bones"], rig.get("gaits")) if mode == "gait" else None
        if mode == "gait" and gait is None:
            mode = "random"  # a rig without legs (bones below the root named ...leg...) cannot walk
        pose = gait[1] if gait else draw_pose(rng, rig["bones"], mode)
        individuals.append({"position": position, "yaw_deg": yaw, "scale": scale, "pose_mode": mode,
                            "gait": gait[0] if gait else None, "pose": pose, "colour": _draw_colour_jitter(rng)})
    centre = np.mean(spots, axis=0)
    extent = 2 * max(np.linalg.norm(p - centre) for p in spots) + 1.4 * L
    lens = float(rng.uniform(35, 105))
    fill = float(rng.uniform(0.45, 0.9))  # the group's extent over the frame's width
    camera = {"azimuth_deg": float(rng.uniform(0, 360)), "elevation_deg": float(rng.uniform(15, 75)),
              "roll_deg": float(rng.uniform(-10, 10)), "lens_mm": lens, "sensor_mm": 36.0,
              "distance_mm": float(extent * lens / (36.0 * fill)),
              "target": [float(centre[0] + rng.normal(0, 0.1 * L)), float(centre[1] + rng.normal(0, 0.1 * L)),
                         float(rng.uniform(0.1, 0.3) * L)],
              "dof_fstop": float(rng.uniform(4, 16)) if rng.random() < float(o["dof"]) else None}
    sun_el, sun_az = float(rng.uniform(25, 85)), float(rng.uniform(0, 360))
    warm = float(rng.uniform(-0.1, 0.1))
    lights = {"sun": {"elevation_deg": sun_el, "azimuth_deg": sun_az, "strength": float(rng.uniform(1.5, 5.0)),
                      "colour": [1.0 + warm, 1.0, 1.0 - warm], "angle_deg": float(rng.uniform(0.5, 10))},
              "area": ({"elevation_deg": float(rng.uniform(30, 80)), "azimuth_deg": float(rng.uniform(0, 360)),
                        "distance_mm": float(rng.uniform(2, 4) * L), "size_mm": float(rng.uniform(1, 3) * L),
                        "power_w": float(rng.uniform(0.5, 3.0)) * L * L * 1e-3}
                       if rng.random() < 0.6 else None),
              "ambient": float(rng.uniform(0.1, 0.6))}
    backgrounds = list(o["backgrounds"])
    if backgrounds and rng.random() < 0.75:
        path = backgrounds[int(rng.integers(len(backgrounds)))]
        hdri = str(path).lower().endswith((".hdr", ".exr"))
        background = {"kind": "hdri" if hdri else "image", "path": str(path),
                      "rotation_deg": float(rng.uniform(0, 360)), "strength": float(rng.uniform(0.5, 1.5)),
                      "tile_mm": float(rng.uniform(2, 8) * L)}
    else:
        hue = float(rng.choice([0.07, 0.1, 0.25, 0.6]) + rng.normal(0, 0.02))
        background = {"kind": "procedural", "hue": hue % 1.0, "saturation": float(rng.uniform(0.1, 0.6)),
                      "value": float(rng.uniform(0.15, 0.7)), "noise_scale": float(rng.uniform(0.02, 0.2)) / L * 20,
                      "contrast": float(rng.uniform(0.2, 0.9))}
    clutter = []
    for _ in range(int(rng.integers(0, 9))):
        kind, size = str(rng.choice(["pebble", "twig"])), float(rng.uniform(0.1, 0.5) * L)
        # Outside the group (a twig is four sizes long): clutter occludes from the side, never pierces.
        a = rng.uniform(0, 2 * np.pi)
        r = extent / 2 + (2.0 if kind == "twig" else 1.0) * size + rng.uniform(0.0, 1.5) * L
        hsv = (float(rng.uniform(0.04, 0.16)), float(rng.uniform(0.2, 0.7)), float(rng.uniform(0.08, 0.55)))
        clutter.append({"kind": kind, "position": [float(centre[0] + r * np.cos(a)), float(centre[1] + r * np.sin(a))],
                        "size_mm": size, "yaw_deg": float(rng.uniform(0, 360)),
                        "colour": [float(c) for c in colorsys.hsv_to_rgb(*hsv)]})
    noise = float(rng.uniform(0.0, 4.0))
    # Camera shake in a fifth of the samples: the camera moves this far (mm, a direction in the image
    # plane) while the shutter is open; the labels are at the exposure's middle.
    shake = None
    if rng.random() < float(o.get("motion_blur", 0.2)):
        a = float(rng.uniform(0, 2 * np.pi))
        shake = {"shift_mm": float(rng.uniform(0.001, 0.004) * camera["distance_mm"]),
                 "angle_deg": float(np.degrees(a))}
    # Animal motion: an individual walking forward (its heading, a little off) while the shutter is
    # open, a few hundredths of a body length (an insect at 3 lengths/s under a 1/100 s shutter). Drawn
    # from its own stream, so that turning it on or off leaves every other parameter of the sample as it is.
    moving = np.random.default_rng([int(seed), 2])
    for ind in individuals:
        ind["motion"] = None
        if moving.random() < float(o.get("animal_motion", 0.15)):
            ind["motion"] = {"shift_mm": float(moving.uniform(0.1, 1.0) * float(o.get("animal_motion_max", 0.03)) * L),
                             "heading_deg": float(ind["yaw_deg"] + moving.normal(0.0, 15.0))}
    return {"seed": int(seed), "individuals": individuals, "camera": camera, "lights": lights,
            "background": background, "clutter": clutter, "noise_sigma": noise, "motion_blur": shake}


def merge_override(params: dict, override: dict | None) -> dict:
    """``params`` with ``override``'s keys replaced (``camera`` merged key by key; ``individuals`` the
    override's list, each merged over a drawn individual): for constructed scenes (one individual
    exactly behind another)."""
    if not override:
        return params
    out = dict(params)
    for key, value in override.items():
        if key == "camera":
            out[key] = {**params[key], **value}
        elif key == "individuals":
            drawn = params["individuals"]  # each entry merged over the drawn one (the first for extra ones)
            out[key] = [{**drawn[min(i, len(drawn) - 1)], **v} for i, v in enumerate(value)]
        else:
            out[key] = value
    return out


def inputs_digest(*parts) -> str:
    """A short content hash of JSON-ready parts (the done record's key)."""
    import json

    h = hashlib.sha256()
    for p in parts:
        h.update(json.dumps(p, sort_keys=True, default=str).encode())
    return h.hexdigest()[:16]
