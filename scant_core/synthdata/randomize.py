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
``symmetric`` (a right bone copies its left mirror), ``gait`` (an alternating-tripod walking step
at a random phase) or ``mixed`` (one of the three per individual).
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

# The alternating tripod of a walking insect: these legs swing together, the other three in antiphase.
_TRIPOD_A = ("front_left", "middle_right", "hind_left")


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


def draw_pose(rng: np.random.Generator, bones: list[dict], mode: str) -> dict[str, list[float]]:
    """Per bone ``[forward, up]`` degrees within its limits (``bones``: dicts with name and limits)."""
    if mode not in POSE_MODES or mode == "mixed":
        raise ValueError(f"pose mode {mode!r} is not one of random, symmetric, gait")
    names = {b["name"] for b in bones}
    lims = {b["name"]: b["limits"] for b in bones}
    pose: dict[str, list[float]] = {}
    phase = float(rng.uniform(0, 2 * np.pi))
    for b in bones:
        name, (f0, f1, u0, u1) = b["name"], lims[b["name"]]
        if mode == "symmetric":
            mirror = _mirror_name(name)
            if mirror in pose and mirror in names:
                pose[name] = list(pose[mirror])  # angles are anatomical: the same numbers mirror the motion
                continue
        fwd, up = float(rng.uniform(f0, f1)), float(rng.uniform(u0, u1))
        leg = re.match(r"leg_(\w+?)_(femur|tibia|tarsus)$", name)
        if mode == "gait" and leg:
            psi = phase + (0.0 if leg.group(1) in _TRIPOD_A else np.pi)
            if leg.group(2) == "femur":
                # Stance sweeps the femur back; swing (sin > 0) brings it forward lifted.
                fwd = 0.5 * (f0 + f1) + 0.8 * 0.5 * (f1 - f0) * np.cos(psi)
                up = u0 * 0.2 + max(0.0, np.sin(psi)) * 0.8 * u1
            else:
                fwd, up = 0.3 * fwd, 0.3 * up
        pose[name] = [_clip(fwd, (f0, f1)), _clip(up, (u0, u1))]
    return pose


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
    (probability of camera shake, default 0.2).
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
        individuals.append({"position": [float(p[0]), float(p[1])], "yaw_deg": float(rng.uniform(0, 360)),
                            "scale": float(rng.uniform(0.85, 1.15)), "pose_mode": mode,
                            "pose": draw_pose(rng, rig["bones"], mode), "colour": _draw_colour_jitter(rng)})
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
