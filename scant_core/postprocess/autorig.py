"""Automatic rigging from the reconstructed mesh alone: body, legs, antennae and wings from its shape.

No ground truth is read here. The mesh is voxelised (inside by ray parity) and split by local
thickness (a distance transform): the body is what a ball of a fraction of the body's own radius
can reach (a morphological opening); the rest are limbs, wings and the pin. Wings are thin voxels
whose neighbourhood is flat (local second moments). Limbs are found as centre lines: the longest
shortest paths out of the body through the voxels, each step dearer near the surface (TEASAR, Sato
et al. 2000). Thinning the thin voxels (scikit-image's 3D skeletonize) was tried first and fails on
the pipeline's models, where a knee that touches a wing, or a visual-hull fin, joins limbs into one
tree. A centre line is cut into straight pieces where its direction (and thickness) changes:
three bones for a leg, two for an antenna. The body's main axis is its principal axis; the head is
the end the limbs crowd towards, neck and waist the narrowest cross-sections either side of the
legs. Bones are named as :func:`scant_core.postprocess.rig.skeleton_from_joints` names them
(``leg_front_left_femur``, ``antenna_right_scape``, ``thorax``...), so binding, posing and measuring
work as with joints from the ground truth. Every face takes the part of the voxel it lies in.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from .autorig_voxels import (Branch, breakpoints, components, deepest_narrowing, extend_over_gaps,
                             knee_along_tibia, opening, plate_voxels, smooth_path, trace_limbs, tube_owner,
                             voxelise)
from .autorig_surfaces import reassign_by_nearest_surface
from .rig import Bone

LEG_SEGMENTS = ("femur", "tibia", "tarsus")
ANTENNA_SEGMENTS = ("scape", "flagellum")
POSITIONS = ("front", "middle", "hind")
BODY = ("head", "thorax", "abdomen")


class AutoRigError(ValueError):
    """The mesh cannot be rigged (empty, or no body to hang appendages on)."""


@dataclass
class AutoRig:
    """What :func:`auto_rig` found: bones, each face's part, and a line per part."""

    bones: list[Bone]
    part_names: list[str]  # parts: body bones, leg/antenna segments, wing_left/right, pin
    face_part: np.ndarray  # (F,) index into part_names for every face of the input mesh
    vertex_bone: np.ndarray  # (V,) index into bones for every vertex (rigid binding)
    part_bone: dict[str, str]  # part -> the bone that carries it
    axis: dict  # body frame: origin, forward, dorsal, left (unit vectors), length_mm
    branches: list[Branch]
    pitch_mm: float
    extrapolated: list[str] = field(default_factory=list)  # tips lengthened by symmetry (no model there)

    @property
    def legs(self) -> int:
        return sum(b.kind == "leg" for b in self.branches)

    @property
    def antennae(self) -> int:
        return sum(b.kind == "antenna" for b in self.branches)

    def report(self, area: np.ndarray | None = None) -> list[dict]:
        """One row per part: its bone, faces (and area when ``area`` per face is given), length."""
        rows = []
        lengths = {b.name: float(np.linalg.norm(np.subtract(b.tail, b.head))) for b in self.bones}
        for i, name in enumerate(self.part_names):
            sel = self.face_part == i
            row = {"part": name, "bone": self.part_bone[name], "faces": int(sel.sum()),
                   "bone_length_mm": lengths.get(name)}
            if area is not None:
                row["area_mm2"] = float(area[sel].sum())
            rows.append(row)
        return rows

    def to_json(self, area: np.ndarray | None = None) -> dict:
        """``model/rig.json``: parts with their faces' labels, bones with head and tail in mm."""
        return {
            "format": "scant rig 1",
            "source": "auto_rig (the reconstructed mesh's shape; no ground truth)",
            "pitch_mm": self.pitch_mm,
            "legs": self.legs,
            "antennae": self.antennae,
            "axis": {k: (np.asarray(v).tolist() if not isinstance(v, float) else v) for k, v in self.axis.items()},
            "extrapolated": list(self.extrapolated),
            "bones": [{"name": b.name, "head": list(map(float, b.head)), "tail": list(map(float, b.tail)),
                       "parent": b.parent} for b in self.bones],
            "parts": self.report(area),
            "part_names": self.part_names,
            "face_part": self.face_part.astype(int).tolist(),
        }


# --------------------------------------------------------------------------- voxels


def auto_rig(vertices: np.ndarray, faces: np.ndarray, pitch_mm: float | None = None,
             body_fraction: float = 0.3) -> AutoRig:
    """Rig a reconstructed arthropod from its shape: bones, each face's part and each vertex's bone.

    ``pitch_mm``: the voxel size (default: the mesh's longest extent / 280). ``body_fraction``: the
    ball that defines the body, as a fraction of the body's thickest radius (thin parts are those it
    cannot enter)."""
    return assign_parts(trace_skeleton(vertices, faces, pitch_mm, body_fraction), vertices, faces)


def trace_skeleton(vertices: np.ndarray, faces: np.ndarray, pitch_mm: float | None = None,
                   body_fraction: float = 0.3) -> "Skeleton":
    """The first stage of :func:`auto_rig`: voxels, body frame, limbs and bones (no face labelled)."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    if len(v) < 4 or len(f) < 4:
        raise AutoRigError("the mesh is empty: nothing to rig")
    extent = float(np.ptp(v, axis=0).max())
    h = float(pitch_mm or extent / 280.0)
    solid, origin = voxelise(v, f, h)

    def mm(ijk):
        return origin + np.asarray(ijk, float) * h

    edt = ndimage.distance_transform_edt(solid) * h
    r_body = body_fraction * float(edt.max())
    body = opening(edt / h, r_body / h) & solid
    lab, n = ndimage.label(body)
    if n == 0:
        raise AutoRigError("no body found: the mesh has no part thicker than its appendages")
    sizes = ndimage.sum(body, lab, index=np.arange(1, n + 1))
    body = lab == (int(np.argmax(sizes)) + 1)
    # The opening leaves a rind of voxels on a lumpy surface; taken with the body, it no longer
    # joins one limb to the next.
    body = ndimage.binary_dilation(body, iterations=2) & solid
    thin = solid & ~body
    # The body frame: principal axis of the body's voxels.
    bv = np.argwhere(body)
    bp = mm(bv)
    centre = bp.mean(axis=0)
    _, _, vt = np.linalg.svd(bp - centre, full_matrices=False)
    forward = vt[0]
    tb = (bp - centre) @ forward

    # Wings: thin voxels whose neighbourhood spreads in two directions (a plate), not one (a tube).
    # Taken out first, they no longer join the legs whose knees reach up to them.
    w = max(3, int(round(1.2 * r_body / h)))  # the window: wider than a leg, narrower than a wing
    plate = plate_voxels(thin, w)
    # A plate's rim sees half a plate; grow the plates over it (a leg that touches one is cut
    # there and joined again below).
    plate = ndimage.binary_dilation(plate, iterations=max(1, w // 2), mask=thin)
    pl, pn = ndimage.label(plate, structure=np.ones((3, 3, 3)))
    if pn:
        psize = ndimage.sum(plate, pl, index=np.arange(1, pn + 1))
        # A wing, not a flat patch of the surface: at least (4 % of the extent)^2 counted one voxel thick.
        big = np.flatnonzero(psize * h ** 2 >= (0.04 * extent) ** 2) + 1
        plate = np.isin(pl, big)
    # Three passes: the first finds the body's ends, neck and waist; the second traces the limbs
    # again to the head and thorax only (legs and antennae start there; a hind leg whose knee touches
    # a wing would otherwise run down the wing to the abdomen); the third as the second with the
    # abdomen dear to cross, kept unless it finds fewer limbs.
    forward0, tb0 = forward, tb
    sources, avoid = body, None
    for trace in range(3):
        forward, tb = forward0, tb0
        branches: list[Branch] = []
        for vox in components(plate):
            branches.append(Branch("plate", mm(vox[:1]), np.zeros(1), vox))
        branches += trace_limbs(solid, body, sources, plate, edt, h, mm, min_len=0.12 * float(np.ptp(tb)),
                                avoid=avoid)

        # Pin: a straight branch along the mounting axis (the specimen frame's Z through the origin).
        for b in branches:
            if b.kind == "limb" and len(b.path) > 2:
                d = b.path[-1] - b.path[0]
                along_z = abs(d[2]) / (np.linalg.norm(d) + 1e-9) > 0.95
                near_axis = np.median(np.linalg.norm(b.path[:, :2], axis=1)) < max(1.0, 0.05 * extent)
                if along_z and near_axis:
                    b.kind = "pin"

        # Limbs: the long branches; spikes and bumps of the reconstruction are much shorter than a leg.
        limbs = sorted([b for b in branches if b.kind == "limb"], key=lambda b: -b.length_mm)
        if limbs:
            typical = float(np.median([b.length_mm for b in limbs[:8]]))
            for b in limbs:
                if b.length_mm < 0.5 * typical:
                    b.kind = "crumb"
            limbs = [b for b in limbs if b.kind == "limb"]
        base_t = np.array([(b.path[0] - centre) @ forward for b in limbs]) if limbs else np.zeros(0)
        # Head end: the branches crowd towards it (six legs on the thorax, antennae on the head); the
        # abdomen reaches far beyond them the other way.
        if len(base_t):
            ref = float(np.median(base_t))
            if (tb.max() - ref) > (ref - tb.min()):
                forward, tb, base_t = -forward, -tb, -base_t
        dorsal = _dorsal(centre, forward)
        left = np.cross(dorsal, forward)
        left /= np.linalg.norm(left)

        # Antennae: the (at most two) limbs that start on the head, beyond the neck: the deepest
        # narrowing of the body between the middle of the limbs and the head end.
        nb = max(16, int((tb.max() - tb.min()) / h))
        hist, edges = np.histogram(tb, bins=nb)
        prof = ndimage.uniform_filter1d(hist.astype(float), 3)
        mids = 0.5 * (edges[:-1] + edges[1:])
        first_neck = deepest_narrowing(prof, mids, float(np.median(base_t)) if len(base_t) else 0.0, tb.max())
        order = np.argsort(-base_t)
        antennae = [limbs[i] for i in order[:2] if base_t[i] > first_neck - 2 * h]
        legs = [b for b in limbs if all(b is not a for a in antennae)]
        legs = sorted(legs, key=lambda b: -b.length_mm)  # the six longest of the rest are the legs
        for b in legs[6:]:
            b.kind = "crumb"
        legs = legs[:6]
        for b in antennae:
            b.kind = "antenna"
        for b in legs:
            b.kind = "leg"

        # Neck and waist: the narrowest body cross-sections between the legs and each end.
        leg_t = np.array([(b.path[0] - centre) @ forward for b in legs]) if legs else np.array([0.0])
        # A leg traced through a wing can leave the body far back: the middle of the legs, not the
        # hindmost, bounds the waist.
        mid_t = float(np.median(leg_t))
        neck_t = deepest_narrowing(prof, mids, mid_t, tb.max())
        waist_t = deepest_narrowing(prof, mids, tb.min(), min(mid_t, neck_t - 2 * h))

        # Limbs found, as named below: at most three legs a side.
        on_left = sum((b.path[-1] - centre) @ left > 0 for b in legs)
        found = min(3, on_left) + min(3, len(legs) - on_left) + len(antennae)
        if trace == 0:
            front = np.zeros(solid.shape, bool)
            front[tuple(bv[tb > waist_t].T)] = True
            sources = body & front if front.any() else body
            abdomen = body & ~front if front.any() else None
        elif trace == 1:
            kept = (found, branches, legs, antennae, forward, tb, dorsal, left, neck_t, waist_t)
            if abdomen is None:
                break
            avoid = abdomen
        elif found < kept[0]:
            # Kept off the abdomen, the paths lost limbs (a visual-hull-like model that fuses the
            # hind legs with the abdomen): the pass that crossed it freely stands.
            _, branches, legs, antennae, forward, tb, dorsal, left, neck_t, waist_t = kept

    def axis_point(t):
        sel = np.abs(tb - t) < 1.5 * h
        return bp[sel].mean(axis=0) if sel.any() else centre + t * forward

    neck, waist = axis_point(neck_t), axis_point(waist_t)
    head_sel, abd_sel = tb > neck_t, tb < waist_t
    head_c = bp[head_sel].mean(axis=0) if head_sel.any() else neck + forward * h
    abd_c = bp[abd_sel].mean(axis=0) if abd_sel.any() else waist - forward * h
    bones = [Bone("thorax", tuple(waist), tuple(neck)),
             Bone("head", tuple(neck), tuple(2 * head_c - neck), "thorax"),
             Bone("abdomen", tuple(waist), tuple(2 * abd_c - waist), "thorax")]

    # Names by side and position; joints where direction or thickness changes.
    def side(b):
        return "left" if (b.path[-1] - centre) @ left > 0 else "right"

    for s in ("left", "right"):
        mine = sorted([b for b in legs if side(b) == s], key=lambda b: -((b.path[0] - centre) @ forward))
        for k, b in enumerate(mine[:3]):
            b.name = f"leg_{POSITIONS[k if len(mine) == 3 else _position(b, legs, centre, forward)]}_{s}"
        for b in mine[3:]:
            b.kind = "crumb"
    used = set()
    for b in legs:
        if b.name in used:  # two legs on one side at one position: keep the first
            b.kind, b.name = "crumb", ""
        used.add(b.name)
    ant = sorted(antennae, key=lambda b: -((b.path[-1] - centre) @ left))
    for k, b in enumerate(ant):
        b.name = f"antenna_{'left' if len(ant) == 2 and k == 0 or len(ant) == 1 and side(b) == 'left' else 'right'}"

    # Pieces of the model apart from the body (a tarsus broken by a gap in the reconstruction)
    # continue the limb whose tip points at them.
    sl, _ = ndimage.label(solid, structure=np.ones((3, 3, 3)))
    main = np.bincount(sl[tuple(bv.T)]).argmax()
    pieces = [p for p in components((sl > 0) & (sl != main)) if len(p) >= 3]
    for b in sorted([b for b in branches if b.kind in ("leg", "antenna")], key=lambda b: -b.length_mm):
        extend_over_gaps(b, pieces, mm, h, reach_mm=0.08 * float(np.ptp(tb)))

    seg_radius: dict[str, float] = {}
    for b in [b for b in branches if b.kind in ("leg", "antenna")]:
        segs = LEG_SEGMENTS if b.kind == "leg" else ANTENNA_SEGMENTS
        parent = "thorax" if b.kind == "leg" else "head"
        path = smooth_path(b.path)
        cuts = breakpoints(path, b.radius, len(segs))
        pts = [path[c] for c in cuts]
        # The centre line ends at the tip's last voxel and starts where the limb leaves the body.
        # A leg leaves it at a slant, and the body's opening swallows its root along the side:
        # the coxa joint lies further in, about 1.5 ball radii (measured on synthetic specimens).
        if b.kind == "leg":
            pts[1] = knee_along_tibia(path, b.radius, cuts, solid, origin, h)
            u = pts[1] - pts[0]
            pts[0] = pts[0] - 1.5 * r_body * u / (np.linalg.norm(u) + 1e-12)
        b.joints = pts
        # Each segment's own thickness, for the tube it claims below: a low quantile of the centre
        # line's depth, since where a limb is fused with a wing or the body the depth there is theirs.
        for k, seg in enumerate(segs):
            seg_radius[f"{b.name}_{seg}"] = float(np.quantile(b.radius[cuts[k]:cuts[k + 1] + 1], 0.3))
        for k, seg in enumerate(segs):
            bones.append(Bone(f"{b.name}_{seg}", tuple(pts[k]), tuple(pts[k + 1]),
                              parent if k == 0 else f"{b.name}_{segs[k - 1]}"))

    extrapolated = _complete_tips_by_symmetry(bones)
    sk = Skeleton(solid=solid, origin=origin, h=h, r_body=r_body, body_voxels=bv, tb=tb, centre=centre,
                  forward=forward, dorsal=dorsal, left=left, neck_t=neck_t, waist_t=waist_t, bones=bones,
                  branches=branches, seg_radius=seg_radius, extrapolated=extrapolated)
    return sk


@dataclass
class Skeleton:
    """What the first stage of :func:`auto_rig` found (voxels, body frame, bones), before any face is
    given a part: :func:`assign_parts` does that."""

    solid: np.ndarray
    origin: np.ndarray
    h: float
    r_body: float
    body_voxels: np.ndarray  # (B, 3) voxel indices of the body
    tb: np.ndarray  # (B,) the body voxels along the axis (mm from centre, head positive)
    centre: np.ndarray
    forward: np.ndarray
    dorsal: np.ndarray
    left: np.ndarray
    neck_t: float
    waist_t: float
    bones: list[Bone]
    branches: list[Branch]
    seg_radius: dict[str, float]
    extrapolated: list[str]

    def mm(self, ijk):
        return self.origin + np.asarray(ijk, float) * self.h


def assign_parts(sk: Skeleton, vertices: np.ndarray, faces: np.ndarray) -> AutoRig:
    """Every face's part and every vertex's bone for the bones of ``sk``."""
    v, f = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    solid, origin, h, r_body, bv, tb = sk.solid, sk.origin, sk.h, sk.r_body, sk.body_voxels, sk.tb
    centre, forward, dorsal, left, neck_t, waist_t = sk.centre, sk.forward, sk.dorsal, sk.left, sk.neck_t, sk.waist_t
    bones, branches, seg_radius, extrapolated = sk.bones, sk.branches, sk.seg_radius, sk.extrapolated
    mm = sk.mm

    # Every voxel's part: body by the neck and waist planes, branches by their nearest segment.
    part_names = list(BODY)
    part_bone = {p: p for p in BODY}
    vox_part = -np.ones(solid.shape, np.int32)
    bt = np.where(tb > neck_t, 0, np.where(tb < waist_t, 2, 1))
    vox_part[tuple(bv.T)] = bt
    seg_points, seg_ids = [], []  # skeleton samples of every bone, for the leftovers
    for bn in bones:
        a, c = np.asarray(bn.head), np.asarray(bn.tail)
        m = max(2, int(np.linalg.norm(c - a) / h))
        seg_points.append(a + np.linspace(0, 1, m)[:, None] * (c - a))
        if bn.name not in part_names:
            part_names.append(bn.name)
            part_bone[bn.name] = bn.name
        seg_ids.append(np.full(m, part_names.index(bn.name)))
    seg_points, seg_ids = np.vstack(seg_points), np.concatenate(seg_ids)
    from scipy.spatial import cKDTree

    tree = cKDTree(seg_points)
    for b in branches:
        if b.kind in ("leg", "antenna"):
            own = np.isin(seg_ids, [part_names.index(bn.name) for bn in bones if bn.name.startswith(b.name + "_")])
            _, j = cKDTree(seg_points[own]).query(mm(b.voxels))
            vox_part[tuple(b.voxels.T)] = seg_ids[own][j]
        elif b.kind in ("plate", "pin"):
            if b.kind == "plate":
                name = f"wing_{'left' if (mm(b.voxels).mean(axis=0) - centre) @ left > 0 else 'right'}"
            else:
                name = "pin"
            if name not in part_names:
                part_names.append(name)
                part_bone[name] = "thorax"  # wings and the pin move with the thorax
            vox_part[tuple(b.voxels.T)] = part_names.index(name)
        else:  # crumbs and loose pieces: the nearest bone's part
            _, j = tree.query(mm(b.voxels))
            vox_part[tuple(b.voxels.T)] = seg_ids[j]

    # Each limb segment as a tube about its bone (the segment's radius and a voxel and a half for the
    # surface voxels): a limb that touches a wing or lies along the body is such a tube inside the
    # plate or body voxels, so the voxels within a tube are that segment's, whatever label they had
    # (the head's excepted: a scape's root there is too short to tell). A limb's voxels more than two
    # voxels outside all its tubes are what its centre line dragged along (a wing's edge, a
    # reconstruction's fin between femur and wing): they are left to the nearest part below.
    limb_bones = [bn for bn in bones if bn.name in seg_radius]
    if limb_bones:
        heads, tails = np.array([bn.head for bn in limb_bones]), np.array([bn.tail for bn in limb_bones])
        radii = np.array([seg_radius[bn.name] + 1.5 * h for bn in limb_bones])
        limb_ids = np.array([part_names.index(bn.name) for bn in limb_bones])
        cand = np.argwhere(np.isin(vox_part, limb_ids))
        outside = tube_owner(mm(cand), heads, tails, radii + 2 * h) < 0
        vox_part[tuple(cand[outside].T)] = -1
        cand = np.argwhere((vox_part >= 0) & (vox_part != part_names.index("head")))
        k = tube_owner(mm(cand), heads, tails, radii)
        hit = k >= 0
        vox_part[tuple(cand[hit].T)] = limb_ids[k[hit]]
        # Plate voxels about a leg are mostly not wing: where a hind knee reaches up to a wing, the
        # reconstruction spans a fin between femur, tibia, wing and abdomen (a plate to the moments,
        # often a plate component of its own that holds no true wing at all). Within a body-ball
        # radius of a leg's tube they are left to the nearest labelled voxel, so that such a fin is
        # split between the leg's tube and the wing or body beyond it, as the nearest surface splits
        # it (the tests' model's hind femora 0.39 / 0.38 -> 0.59 / 0.47 by this alone).
        wing_ids = [i for i, name in enumerate(part_names) if name.startswith("wing_")]
        on_leg = np.array([bn.name.startswith("leg_") for bn in limb_bones])
        if wing_ids and on_leg.any():
            cand = np.argwhere(np.isin(vox_part, wing_ids))
            near_leg = tube_owner(mm(cand), heads[on_leg], tails[on_leg], radii[on_leg] + r_body) >= 0
            vox_part[tuple(cand[near_leg].T)] = -1

    # Faces and vertices take the part of the nearest labelled voxel.
    labelled = np.argwhere(vox_part >= 0)
    near_tree = cKDTree(labelled)

    def lookup(p):
        _, k = near_tree.query((p - origin) / h)
        return vox_part[tuple(labelled[k].T)]

    face_part, vertex_part = lookup(v[f].mean(axis=1)), lookup(v)
    # Then each face and vertex to the part whose estimated true surface is nearest (limb tubes of
    # their faces' radius, the body's cross-section ellipses away from the fins, the wings' height
    # fields): a fin the reconstruction spans between a femur and the abdomen, or below the wings,
    # is solid to the voxels above, and its faces had taken the body's part.
    body_mask = np.zeros(solid.shape, bool)
    body_mask[tuple(bv.T)] = True
    edge = np.argwhere(body_mask & ~ndimage.binary_erosion(body_mask))
    face_part, vertex_part = reassign_by_nearest_surface(
        [v[f].mean(axis=1), v], [face_part, vertex_part], part_names=part_names,
        limb_bones=[bn for bn in bones if bn.name in seg_radius], body_edge=mm(edge),
        plates=[mm(b.voxels) for b in branches if b.kind == "plate"], centre=centre, forward=forward, left=left,
        dorsal=dorsal, neck_t=neck_t, waist_t=waist_t, h=h, r_body=r_body)
    bone_index = {bn.name: i for i, bn in enumerate(bones)}
    vertex_bone = np.array([bone_index[part_bone[part_names[p]]] for p in vertex_part], np.int64)
    axis = {"origin": centre, "forward": forward, "dorsal": dorsal, "left": left,
            "length_mm": float(tb.max() - tb.min())}
    return AutoRig(bones, part_names, face_part.astype(np.int64), vertex_bone, part_bone, axis, branches, h,
                   extrapolated)


def _complete_tips_by_symmetry(bones: list[Bone], shorter: float = 0.85) -> list[str]:
    """Lengthen a tarsus or flagellum that the reconstruction cut short to its mirror partner's length.

    The last segments are 0.04 to 0.06 mm thick at the tip: the reconstruction often breaks or loses
    their ends, and a centre line can only end where the model does. An insect is bilaterally
    symmetric, so where one side's last segment is shorter than ``shorter`` times the other side's,
    its tail is moved along its own direction to the partner's length; only where the two limbs
    reach as far to that segment (femur and tibia together, or the scape) to the same ratio, since a
    limb traced wrongly on one side (a tibia cut short, a tip run into a spike) is no mirror to copy.
    Nothing but the model is read (no assumed proportions); the bones so lengthened are returned
    (``rig.json``'s ``extrapolated``), and where both sides lost their tips, neither is changed."""
    index = {b.name: i for i, b in enumerate(bones)}

    def length_of(name):
        b = bones[index[name]]
        return float(np.linalg.norm(np.subtract(b.tail, b.head)))

    out = []
    for name in list(index):
        if not (name.endswith(("_tarsus", "_flagellum")) and "_left_" in name):
            continue
        mate = name.replace("_left_", "_right_")
        if mate not in index:
            continue
        stem = name.rsplit("_", 1)[0]
        others = [f"{stem}_{seg}" for seg in (("femur", "tibia") if name.endswith("_tarsus") else ("scape",))]
        if not all(o in index and o.replace("_left_", "_right_") in index for o in others):
            continue
        reach = [sum(length_of(o) for o in others), sum(length_of(o.replace("_left_", "_right_")) for o in others)]
        if min(reach) < shorter * max(reach):
            continue
        pair = [bones[index[name]], bones[index[mate]]]
        length = [float(np.linalg.norm(np.subtract(b.tail, b.head))) for b in pair]
        k = int(np.argmin(length))
        if length[k] < shorter * length[1 - k] and length[k] > 1e-9:
            b = pair[k]
            u = np.subtract(b.tail, b.head) / length[k]
            bones[index[b.name]] = Bone(b.name, b.head, tuple(np.asarray(b.head) + length[1 - k] * u), b.parent)
            out.append(b.name)
    return out


def _dorsal(centre: np.ndarray, forward: np.ndarray) -> np.ndarray:
    """Up: the scanner's +Z square to the body axis (the pin enters a pinned insect's back from above).

    The legs' tips would say so too, but only once the legs are known, and which branches are legs
    is what the frame helps decide."""
    up = np.array([0.0, 0.0, 1.0])
    up = up - (up @ forward) * forward
    if np.linalg.norm(up) < 1e-6:  # a body axis along the pin: any square direction
        up = np.array([1.0, 0.0, 0.0]) - forward[0] * forward
    return up / np.linalg.norm(up)


def _position(b: Branch, legs: list[Branch], centre: np.ndarray, forward: np.ndarray) -> int:
    """Front, middle or hind for a leg on a side with fewer than three: by thirds of the legs' span."""
    t = np.array([(x.path[0] - centre) @ forward for x in legs])
    mine = (b.path[0] - centre) @ forward
    span = t.max() - t.min()
    if span < 1e-9:
        return 1
    q = (t.max() - mine) / span
    return 0 if q < 1 / 3 else (1 if q < 2 / 3 else 2)


def load_model(path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and faces of a model file, in file order (``rig.json``'s face labels index them)."""
    import trimesh

    m = trimesh.load(path, process=False, force="mesh")
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)
