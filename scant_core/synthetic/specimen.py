"""Procedural specimens with known geometry: an arthropod and a gauge-block scene.

Everything is in the specimen frame (mm): the mounting pin runs along +Z
through the rotation centre (the origin); the arthropod's body axis is +X
(head forward), dorsal side +Z, left +Y. Each face carries a segment label.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh

from .texture import fractal_noise, value_noise


@dataclass(frozen=True)
class Material:
    color: tuple[float, float, float]  # linear albedo
    contrast: float = 0.45  # texture modulation depth
    frequency: float = 0.6  # base texture frequency (1/mm)
    veins: float = 0.0  # dark vein lines (wings)
    micro: float = 0.35  # microsculpture: fine granules about 0.1 mm across
    specular: float = 0.0
    smooth: bool = True  # interpolate vertex normals (curved parts); False: flat faces (slabs, blocks)
    pattern: object | None = None  # a printed image (board.PrintedPattern): its albedo instead of the noise


@dataclass
class Specimen:
    """A labelled triangle mesh plus the materials that colour it."""

    vertices: np.ndarray  # (V, 3) float64, mm
    faces: np.ndarray  # (F, 3) int64
    labels: np.ndarray  # (F,) int, index into label_names
    label_names: list[str]
    materials: list[Material]  # one per label
    seed: int = 0
    info: dict = field(default_factory=dict)

    @property
    def mesh(self) -> trimesh.Trimesh:
        return trimesh.Trimesh(self.vertices, self.faces, process=False)

    def vertex_normals(self) -> np.ndarray:
        return np.asarray(self.mesh.vertex_normals)

    def albedo(self, points: np.ndarray, labels: np.ndarray) -> np.ndarray:
        """Linear RGB albedo (N, 3) at surface points with their face labels."""
        out = np.empty((len(points), 3), dtype=np.float32)
        mats = self.materials
        printed = np.array([m.pattern is not None for m in mats], bool)
        for li in np.unique(labels[printed[labels]]):
            sel = labels == li
            out[sel] = np.asarray(mats[li].color, np.float32)[None, :] * mats[li].pattern.sample(points[sel])[:, None]
        idx = np.flatnonzero(~printed[labels])
        if not len(idx):
            return out
        # Every noise material in one pass, its constants one per point: a label's points get the same
        # bits as in a pass of their own (the same operations, element for element; every constant
        # made as the per-label arithmetic made it, e.g. 1 - veins in double before the float32
        # product), with far fewer array operations on the many small labels of an outline.
        p, lab = points[idx], labels[idx]

        def per_point(value, dtype):
            return np.array([value(m, li) for li, m in enumerate(mats)], dtype)[lab]

        seed = per_point(lambda m, li: self.seed * 7919 + li * 31, np.int64)
        freq = per_point(lambda m, li: m.frequency, np.float64)
        n = fractal_noise(p, freq, 5, seed, gain=0.75)
        shade = 1.0 + per_point(lambda m, li: m.contrast, np.float32) * (2.0 * n - 1.0)
        micro = per_point(lambda m, li: m.micro > 0, bool)
        if micro.any():
            # Cuticle microsculpture: detail at a few pixels, what focus and matching need.
            m = value_noise(p[micro], 7.0, seed[micro] + 9000)
            amount = per_point(lambda m, li: m.micro, np.float32)[micro]
            shade[micro] = shade[micro] * (1.0 + amount * (2.0 * m - 1.0) * 2.0)
        plain = per_point(lambda m, li: m.specular == 0, bool)
        if plain.any():
            # Spots at a coarser scale give distinct, matchable features.
            spots = value_noise(p[plain], freq[plain] * 0.7, seed[plain] + 5000)
            shade[plain] *= np.where(spots > 0.62, 0.55, 1.0)  # float64 factors, as per label
        veined = per_point(lambda m, li: m.veins > 0, bool)
        if veined.any():
            # Veins: thin dark lines where a low-frequency noise crosses level sets.
            vn = fractal_noise(p[veined], 0.5, 2, self.seed + 77)
            line = np.abs(((vn * 9.0) % 1.0) - 0.5) < 0.06
            dark = per_point(lambda m, li: 1.0 - m.veins, np.float32)[veined]
            shade[veined] = np.where(line, shade[veined] * dark, shade[veined])
        out[idx] = np.clip(per_point(lambda m, li: m.color, np.float32) * shade[:, None], 0.0, 1.0)
        return out

    def label_of(self, name: str) -> int:
        return self.label_names.index(name)

    def solid(self, exclude: tuple[str, ...] = ()) -> trimesh.Trimesh:
        """One watertight surface: the boolean union of the parts (less ``exclude``), via manifold3d.

        The specimen is built from overlapping closed parts (the pin runs
        through the thorax, legs enter the body); a scan reconstructs their
        union, so this is the ideal reconstruction to test post-processing on.
        """
        keep = ~np.isin(self.labels, [self.label_of(n) for n in exclude if n in self.label_names])
        whole = trimesh.Trimesh(self.vertices, self.faces[keep], process=False)
        whole.merge_vertices()  # a gauge block's top and sides are separate labelled parts of one box
        parts = whole.split(only_watertight=False)
        return trimesh.boolean.union(list(parts), engine="manifold")


# --------------------------------------------------------------------------- primitives


def _ellipsoid(center, radii, subdivisions=4, ring_mod=None) -> trimesh.Trimesh:
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    v = np.asarray(m.vertices) * np.asarray(radii)
    if ring_mod is not None:
        v = ring_mod(v)
    return trimesh.Trimesh(v + np.asarray(center), m.faces, process=False)


def _frames(path: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Parallel-transport frames along a polyline (no twisting of the tube)."""
    tang = np.gradient(path, axis=0)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    ref = np.array([0.0, 0.0, 1.0]) if abs(tang[0, 2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    n = np.cross(tang[0], ref)
    n /= np.linalg.norm(n)
    normals = [n]
    for i in range(1, len(path)):
        n = n - np.dot(n, tang[i]) * tang[i]
        n /= np.linalg.norm(n)
        normals.append(n)
    normals = np.array(normals)
    binormals = np.cross(tang, normals)
    return normals, binormals


def tube_face_segments(n_points: int, sides: int, samples_per_segment: int) -> np.ndarray:
    """Segment index of every face of :func:`tapered_tube` on a :func:`_polyline` path."""
    bands = np.repeat(np.arange(n_points - 1) // samples_per_segment, 2 * sides)
    last = (n_points - 2) // samples_per_segment
    caps = np.tile([0, last], sides)
    return np.concatenate([bands, caps])


def tapered_tube(path: np.ndarray, radii: np.ndarray, sides: int = 10) -> trimesh.Trimesh:
    """A closed tube along ``path`` (N, 3) with radius per point (N,)."""
    path = np.asarray(path, float)
    radii = np.asarray(radii, float)
    nrm, bin_ = _frames(path)
    ang = np.linspace(0.0, 2 * np.pi, sides, endpoint=False)
    ring = np.cos(ang)[None, :, None] * nrm[:, None, :] + np.sin(ang)[None, :, None] * bin_[:, None, :]
    verts = (path[:, None, :] + radii[:, None, None] * ring).reshape(-1, 3)
    faces = []
    n = len(path)
    for i in range(n - 1):
        for j in range(sides):
            a = i * sides + j
            b = i * sides + (j + 1) % sides
            c = (i + 1) * sides + j
            d = (i + 1) * sides + (j + 1) % sides
            faces += [[a, c, b], [b, c, d]]
    start = len(verts)
    verts = np.vstack([verts, path[0], path[-1]])
    for j in range(sides):
        faces.append([start, j, (j + 1) % sides])
        faces.append([start + 1, (n - 1) * sides + (j + 1) % sides, (n - 1) * sides + j])
    mesh = trimesh.Trimesh(verts, np.array(faces), process=False)
    mesh.fix_normals()
    return mesh


def _polyline(points: list, samples_per_segment: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Densely sampled polyline through joint points; also the arc parameter 0..1."""
    pts = [np.asarray(points[0], float)]
    for a, b in zip(points[:-1], points[1:]):
        a, b = np.asarray(a, float), np.asarray(b, float)
        for k in range(1, samples_per_segment + 1):
            pts.append(a + (b - a) * k / samples_per_segment)
    pts = np.array(pts)
    seg = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))]
    return pts, seg / seg[-1]


def _slab(outline_xy: np.ndarray, thickness: float) -> trimesh.Trimesh:
    """Extrude a convex 2D outline into a thin closed slab in its local XY plane."""
    n = len(outline_xy)
    top = np.c_[outline_xy, np.full(n, thickness / 2)]
    bot = np.c_[outline_xy, np.full(n, -thickness / 2)]
    verts = np.vstack([top, bot, [[*outline_xy.mean(0), thickness / 2]], [[*outline_xy.mean(0), -thickness / 2]]])
    ct, cb = 2 * n, 2 * n + 1
    faces = []
    for i in range(n):
        j = (i + 1) % n
        faces += [[ct, i, j], [cb, n + j, n + i], [i, n + i, j], [j, n + i, n + j]]
    mesh = trimesh.Trimesh(verts, np.array(faces), process=False)
    mesh.fix_normals()
    return mesh


def _assemble(parts: list[tuple], label_names: list[str]):
    """Concatenate parts; a part's label is a name, or (names, per-face index into names)."""
    verts, faces, labels, offset = [], [], [], 0
    for name, m in parts:
        verts.append(np.asarray(m.vertices))
        faces.append(np.asarray(m.faces) + offset)
        if isinstance(name, str):
            labels.append(np.full(len(m.faces), label_names.index(name), dtype=np.int32))
        else:
            names, per_face = name
            lut = np.array([label_names.index(n) for n in names], dtype=np.int32)
            labels.append(lut[per_face])
        offset += len(m.vertices)
    return np.vstack(verts), np.vstack(faces), np.concatenate(labels)


# --------------------------------------------------------------------------- arthropod

LEGS = [f"leg_{pos}_{side}" for pos in ("front", "middle", "hind") for side in ("left", "right")]
LEG_SEGMENTS = ("femur", "tibia", "tarsus")
ANTENNA_SEGMENTS = ("scape", "flagellum")
ARTHROPOD_LABELS = (
    ["head", "thorax", "abdomen"]
    + [f"{leg}_{seg}" for leg in LEGS for seg in LEG_SEGMENTS]
    + [f"antenna_{side}_{seg}" for side in ("left", "right") for seg in ANTENNA_SEGMENTS]
    + ["wing_left", "wing_right", "pin"]
)


def make_arthropod(length_mm: float = 20.0, seed: int = 0, wings: bool = True) -> Specimen:
    """A procedural insect: head, thorax, abdomen, six jointed legs, antennae, wings, pin.

    Proportions are jittered by ``seed``. Tarsi taper to about 0.04 mm
    diameter (1 to 2 px at the default 1024 px wide, 13.1 mm sensor set-up).
    Legs are labelled per segment (femur, tibia, tarsus), antennae per scape
    and flagellum, and ``info["joints"]`` holds every joint position: the
    ground truth for rigging.
    """
    rng = np.random.default_rng(seed)
    s = length_mm / 0.89  # the body below spans 0.89 units head to tail

    def j(x, rel=0.08):
        return x * (1.0 + rel * rng.uniform(-1, 1))

    parts: list[tuple[str, trimesh.Trimesh]] = []
    thorax_r = np.array([j(0.14), j(0.085), j(0.08)]) * s
    thorax_c = np.zeros(3)
    head_r = np.array([j(0.08), j(0.075), j(0.065)]) * s
    head_c = np.array([thorax_r[0] + 0.85 * head_r[0], 0.0, 0.02 * s])
    abd_r = np.array([j(0.26), j(0.12), j(0.10)]) * s
    abd_c = np.array([-(thorax_r[0] + 0.85 * abd_r[0]), 0.0, -0.02 * s])
    n_rings = 6

    def abdomen_rings(v):
        # Segment rings: radial modulation along the body axis.
        t = v[:, 0] / abd_r[0]
        k = 1.0 + 0.035 * np.cos(np.pi * n_rings * t)
        return v * np.c_[np.ones(len(v)), k, k]

    parts.append(("thorax", _ellipsoid(thorax_c, thorax_r, 4)))
    parts.append(("head", _ellipsoid(head_c, head_r, 4)))
    parts.append(("abdomen", _ellipsoid(abd_c, abd_r, 4, ring_mod=abdomen_rings)))
    joints: dict[str, dict[str, list[float]]] = {
        "body": {
            "head": head_c.tolist(), "thorax": thorax_c.tolist(), "abdomen": abd_c.tolist(),
            "neck": [thorax_r[0], 0.0, 0.01 * s], "waist": [-thorax_r[0], 0.0, -0.01 * s],
        }
    }

    # Legs: coxa on the thorax side, femur up and out, tibia down, tarsus along the ground.
    leg_specs = [("front", 0.09, 35.0), ("middle", 0.0, 95.0), ("hind", -0.09, 145.0)]
    for pos, dx, heading in leg_specs:
        for side, sgn in (("left", 1.0), ("right", -1.0)):
            h = np.radians(j(heading, 0.06))
            out = np.array([np.cos(h), sgn * np.sin(h), 0.0])
            base = np.array([dx * s, sgn * 0.7 * thorax_r[1], -0.45 * thorax_r[2]])
            fem, tib, tar = j(0.26) * s, j(0.28) * s, j(0.22) * s
            knee = base + out * fem * 0.75 + np.array([0, 0, 0.55 * fem])
            ankle = knee + out * tib * 0.6 + np.array([0, 0, -0.8 * tib])
            tip = ankle + out * tar * 0.97 + np.array([0, 0, -0.1 * tar])
            path, u = _polyline([base, knee, ankle, tip], 10)
            # Radius per segment: femur 0.3 mm -> tibia 0.17 mm -> tarsus 0.03 -> 0.02 mm.
            r = np.interp(u, [0, 0.33, 0.34, 0.66, 0.67, 1.0], [0.32, 0.24, 0.19, 0.13, 0.03, 0.02])
            leg = f"leg_{pos}_{side}"
            segs = ([f"{leg}_{g}" for g in LEG_SEGMENTS], tube_face_segments(len(path), 8, 10))
            parts.append((segs, tapered_tube(path, r * (length_mm / 20.0) ** 0.5, 8)))
            joints[leg] = {"base": base.tolist(), "knee": knee.tolist(), "ankle": ankle.tolist(),
                           "tip": tip.tolist()}

    # Geniculate antennae from the front of the head.
    for side, sgn in (("left", 1.0), ("right", -1.0)):
        a0 = head_c + np.array([0.7 * head_r[0], sgn * 0.4 * head_r[1], 0.4 * head_r[2]])
        elbow = a0 + np.array([0.08, sgn * 0.10, 0.16]) * s * j(1.0)
        tip = elbow + np.array([0.22, sgn * 0.12, -0.02]) * s * j(1.0)
        path, u = _polyline([a0, elbow, tip], 12)
        r = np.interp(u, [0, 0.5, 0.95, 1.0], [0.11, 0.07, 0.06, 0.045]) * (length_mm / 20.0) ** 0.5
        segs = ([f"antenna_{side}_{g}" for g in ANTENNA_SEGMENTS], tube_face_segments(len(path), 8, 12))
        parts.append((segs, tapered_tube(path, r, 8)))
        joints[f"antenna_{side}"] = {"base": a0.tolist(), "elbow": elbow.tolist(), "tip": tip.tolist()}

    if wings:
        wl, ww = 0.55 * s, 0.16 * s
        t = np.linspace(0, 2 * np.pi, 40, endpoint=False)
        outline = np.c_[-wl / 2 * (1 + np.cos(t)), ww / 2 * np.sin(t)]  # root at x=0
        for side, sgn in (("left", 1.0), ("right", -1.0)):
            wing = _slab(outline, 0.03)
            tf = trimesh.transformations
            # The wing runs back (-X) from its root: turned towards its own side (+Y on the left),
            # spread sideways, its outer edge up. (Until 2026-12-22 both signs were flipped: each wing
            # crossed over to the other side and the two passed through each other on the midline.)
            rot = tf.rotation_matrix(np.radians(-sgn * 18.0), [0, 0, 1])  # spread sideways
            tilt = tf.rotation_matrix(np.radians(sgn * 12.0), [1, 0, 0])  # tip up at the sides
            wing.apply_transform(tilt @ rot)
            wing.apply_translation([0.02 * s, sgn * 0.35 * thorax_r[1], thorax_r[2] * 0.92])
            parts.append((f"wing_{side}", wing))

    # Pin: through the thorax along the yaw axis, head above, shaft down into the holder.
    pin_r = 0.25 * (length_mm / 20.0) ** 0.5
    top = thorax_r[2] + 2.5
    pin = trimesh.creation.cylinder(radius=pin_r, segment=[[0, 0, -28.0], [0, 0, top]], sections=16)
    pin_head = trimesh.creation.icosphere(subdivisions=2, radius=pin_r * 2.2).apply_translation([0, 0, top])
    parts.append(("pin", trimesh.util.concatenate([pin, pin_head])))

    used = {n for name, _ in parts for n in ([name] if isinstance(name, str) else name[0])}
    labels = [n for n in ARTHROPOD_LABELS if n in used]
    verts, faces, lab = _assemble(parts, labels)
    base = {
        "head": (0.30, 0.14, 0.06), "thorax": (0.36, 0.19, 0.08), "abdomen": (0.26, 0.13, 0.06),
        "leg": (0.42, 0.26, 0.10), "antenna": (0.20, 0.11, 0.05), "wing": (0.62, 0.60, 0.55),
        "pin": (0.55, 0.55, 0.58),
    }
    materials = []
    for name in labels:
        key = name.split("_")[0]
        if key == "wing":
            materials.append(Material(base[key], contrast=0.15, frequency=1.2, veins=0.7, micro=0.15, smooth=False))
        elif key == "pin":
            materials.append(Material(base[key], contrast=0.05, frequency=2.0, specular=0.5, micro=0.0))
        else:
            materials.append(Material(base[key], contrast=0.65, frequency=1.0 if key in ("leg", "antenna") else 0.7))
    return Specimen(verts, faces, lab, labels, materials, seed=seed,
                    info={"kind": "arthropod", "length_mm": length_mm, "wings": wings, "seed": seed,
                          "joints": joints})


# --------------------------------------------------------------------------- gauge blocks

GAUGE_STEPS_MM = (0.5, 0.1, 0.05)


def make_gauge_blocks(seed: int = 0, steps_mm: tuple[float, ...] = GAUGE_STEPS_MM) -> Specimen:
    """A reference block and a step block on a pin, for measurement checks.

    The step block's treads rise by ``steps_mm`` in turn (0.5, 0.1, 0.05 mm);
    each tread's top face carries its own label, so measured step heights can
    be compared with the truth.
    """
    tread_w, depth, base_h = 2.0, 4.0, 2.0
    parts: list[tuple[str, trimesh.Trimesh]] = []
    names = ["reference_block", "step_block_body"] + [f"tread_{i}" for i in range(len(steps_mm) + 1)] + ["pin"]
    ref = trimesh.creation.box(extents=[4.0, depth, 3.0]).apply_translation([-5.5, 0, 1.5])
    parts.append(("reference_block", ref))
    heights = base_h + np.r_[0.0, np.cumsum(steps_mm)]
    x0 = -1.5
    for i, h in enumerate(heights):
        box = trimesh.creation.box(extents=[tread_w, depth, h]).apply_translation([x0 + tread_w * (i + 0.5), 0, h / 2])
        top = box.face_normals[:, 2] > 0.9
        body = trimesh.Trimesh(box.vertices, box.faces[~top], process=False)
        tread = trimesh.Trimesh(box.vertices, box.faces[top], process=False)
        parts.append(("step_block_body", body))
        parts.append((f"tread_{i}", tread))
    # Blocks sit on a plate carried by the pin; centre the scene on the rotation axis.
    plate = trimesh.creation.box(extents=[14.0, 6.0, 0.6]).apply_translation([0.0, 0, -0.3])
    parts.append(("step_block_body", plate))
    pin = trimesh.creation.cylinder(radius=0.3, segment=[[0, 0, -25.0], [0, 0, -0.6]], sections=16)
    parts.append(("pin", pin))
    verts, faces, lab = _assemble(parts, names)
    verts = verts - np.array([0.0, 0.0, 1.5])  # centre the blocks' height on the origin
    speckle = (0.6, 0.58, 0.55)
    materials = [Material(speckle, contrast=0.7, frequency=1.5, smooth=False) for _ in names[:-1]] + [
        Material((0.55, 0.55, 0.58), contrast=0.05, frequency=2.0)
    ]
    return Specimen(verts, faces, lab, names, materials, seed=seed,
                    info={"kind": "gauge_blocks", "steps_mm": list(steps_mm), "tread_heights_mm": heights.tolist()})


def make_scene(kind: str, length_mm: float = 20.0, seed: int = 0, wings: bool = True) -> Specimen:
    if kind == "arthropod":
        return make_arthropod(length_mm, seed, wings)
    if kind == "gauge_blocks":
        return make_gauge_blocks(seed)
    if kind == "charuco":
        from .board import make_charuco_scene

        return make_charuco_scene(seed)
    raise ValueError(f"unknown synthetic scene {kind!r} (allowed: arthropod, gauge_blocks, charuco)")
