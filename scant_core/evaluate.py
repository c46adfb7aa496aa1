"""Scores against the synthetic scanner's ground truth: masks, silhouettes, meshes."""

from __future__ import annotations

import cv2
import numpy as np

# Re-exported: scant evaluate's scores in one namespace.
from .evaluate_cameras import calibration_errors, camera_errors, truth_to_estimate_frame  # noqa: F401

THIN_PREFIXES = ("leg_", "antenna_")


def iou(pred: np.ndarray, truth: np.ndarray) -> float:
    p, t = pred > 0, truth > 0
    union = np.count_nonzero(p | t)
    return float(np.count_nonzero(p & t) / union) if union else 1.0


def _outline(m: np.ndarray) -> np.ndarray:
    m = (m > 0).astype(np.uint8)
    return m & ~cv2.erode(m, cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3)), borderType=cv2.BORDER_REPLICATE)


def boundary_f_score(pred: np.ndarray, truth: np.ndarray, tolerance_px: float = 2.0) -> float:
    """F-measure of outline pixels matched within ``tolerance_px`` (the DAVIS contour score)."""
    bp, bt = _outline(pred), _outline(truth)
    if not bp.any() and not bt.any():
        return 1.0
    if not bp.any() or not bt.any():
        return 0.0
    dist_t = cv2.distanceTransform((bt == 0).astype(np.uint8), cv2.DIST_L2, 5)
    dist_p = cv2.distanceTransform((bp == 0).astype(np.uint8), cv2.DIST_L2, 5)
    precision = float(np.mean(dist_t[bp > 0] <= tolerance_px))
    recall = float(np.mean(dist_p[bt > 0] <= tolerance_px))
    return 2 * precision * recall / (precision + recall) if precision + recall else 0.0


def thin_mask(labels: np.ndarray, label_names: list[str]) -> np.ndarray:
    """Ground-truth pixels on legs and antennae, from ground_truth/labels/<view>.png."""
    thin_ids = [i for i, n in enumerate(label_names) if n.startswith(THIN_PREFIXES)]
    return np.isin(labels, thin_ids)


def recall(pred: np.ndarray, where: np.ndarray) -> float:
    n = np.count_nonzero(where)
    return float(np.count_nonzero((pred > 0) & where) / n) if n else 1.0


def lost_outside_band(pred: np.ndarray, truth: np.ndarray, band_px: int = 2) -> int:
    """Specimen pixels missed farther than ``band_px`` inside the true outline."""
    t = (truth > 0).astype(np.uint8)
    inner = cv2.distanceTransform(t, cv2.DIST_L2, 5) > band_px
    return int(np.count_nonzero(inner & (pred == 0)))


def mask_scores(pred: np.ndarray, truth: np.ndarray, labels: np.ndarray | None = None,
                label_names: list[str] | None = None) -> dict:
    out = {"iou": iou(pred, truth), "boundary_f": boundary_f_score(pred, truth),
           "lost_inside": lost_outside_band(pred, truth)}
    if labels is not None and label_names is not None:
        out["thin_recall"] = recall(pred, thin_mask(labels, label_names) & (truth > 0))
    return out


# ------------------------------------------------------------------ meshes


def silhouette(mesh, camera, samples: int = 2) -> np.ndarray:
    """Where a mesh covers any part of each pixel (``samples`` x ``samples`` rays), as uint8 0/255.

    Ray casts through trimesh (Embree when embreex is installed), the way the
    synthetic camera defines its ground-truth silhouettes (``ground_truth/silhouettes``).
    """
    h, w = camera.height, camera.width
    offs = (np.arange(samples) + 0.5) / samples - 0.5
    rows, cols = np.mgrid[0:h, 0:w]
    hit = np.zeros(h * w, bool)
    origin = camera.center
    for dy in offs:
        for dx in offs:
            d = camera.pixel_rays((rows + dy).ravel().astype(np.float64), (cols + dx).ravel().astype(np.float64))
            todo = ~hit
            hit[todo] = mesh.ray.intersects_any(np.broadcast_to(origin, (int(todo.sum()), 3)), d[todo])
    return (hit.reshape(h, w) * 255).astype(np.uint8)


def surface_distances(points: np.ndarray, mesh, candidates: int = 8, density: float = 400.0) -> np.ndarray:
    """Distance from each point to the nearest point on a mesh's surface (not its vertices).

    The mesh is sampled densely (``density`` points per square unit, at least
    one per face); the faces of each point's ``candidates`` nearest samples are
    searched exactly with point-to-triangle distances. Far faster than an
    R-tree query per point on meshes of 10⁵-10⁶ faces, and exact whenever the
    closest face is among the candidates (dense sampling makes that the rule).
    """
    import trimesh
    from scipy.spatial import cKDTree

    n = int(min(4_000_000, max(len(mesh.faces) * 2, density * mesh.area)))
    samples, face = trimesh.sample.sample_surface(mesh, n, seed=1)
    centroids = mesh.triangles_center
    pts = np.concatenate([samples, centroids])
    face = np.concatenate([face, np.arange(len(mesh.faces))])
    _, nn = cKDTree(pts).query(points, k=candidates, workers=-1)
    cand = face[nn]  # (N, k)
    tri = mesh.triangles[cand.ravel()]
    closest = trimesh.triangles.closest_point(tri, np.repeat(points, candidates, axis=0))
    d = np.linalg.norm(closest - np.repeat(points, candidates, axis=0), axis=1).reshape(-1, candidates)
    return d.min(axis=1)


def mesh_scores(pred, truth, tau_mm: float, samples: int = 50_000, seed: int = 0,
                truth_labels: np.ndarray | None = None, label_names: list[str] | None = None,
                exclude: tuple[str, ...] = ("pin",)) -> dict:
    """Accuracy, completeness, Chamfer distance and F-score at ``tau_mm`` (point-to-surface).

    Accuracy: mean distance from points sampled on the prediction to the true
    surface; completeness the other way (DTU). F-score as Tanks and Temples,
    at one threshold. With per-face labels of the truth, the completeness of
    thin structures (legs, antennae) is reported per label prefix too, and the
    ``exclude`` labels (the mounting pin, which the frame cuts and the add-on
    removes) are left out: their true surface from completeness, and predicted
    points nearest to them from accuracy.
    """
    import trimesh

    rng = np.random.default_rng(seed)
    full = truth
    if truth_labels is not None and label_names is not None and exclude:
        drop = np.isin(np.asarray(truth_labels), [label_names.index(n) for n in exclude if n in label_names])
        if drop.any():
            truth = trimesh.Trimesh(full.vertices, full.faces[~drop], process=False)
            truth_labels = np.asarray(truth_labels)[~drop]
    p_pts, _ = trimesh.sample.sample_surface(pred, samples, seed=int(rng.integers(1 << 31)))
    t_pts, t_face = trimesh.sample.sample_surface(truth, samples, seed=int(rng.integers(1 << 31)))
    d_pt = surface_distances(p_pts, truth)
    if truth is not full:
        d_pt = d_pt[~(surface_distances(p_pts, full) < d_pt - 1e-6)]  # nearest to the pin: not scored
    d_tp = surface_distances(t_pts, pred)
    precision = float(np.mean(d_pt < tau_mm))
    recall_ = float(np.mean(d_tp < tau_mm))
    out = {
        "tau_mm": tau_mm, "accuracy_mm": float(d_pt.mean()), "completeness_mm": float(d_tp.mean()),
        "chamfer_mm": float((d_pt.mean() + d_tp.mean()) / 2.0), "precision": precision, "recall": recall_,
        "f_score": 2 * precision * recall_ / (precision + recall_) if precision + recall_ else 0.0,
        "accuracy_p90_mm": float(np.percentile(d_pt, 90)), "completeness_p90_mm": float(np.percentile(d_tp, 90)),
        "area_mm2": float(pred.area), "true_area_mm2": float(truth.area),
        "area_error": float(pred.area / truth.area - 1.0),
    }
    if pred.is_watertight and full.is_volume:
        # Volume includes the pin stub on both sides (a closed surface cannot leave it out).
        out.update(volume_mm3=float(pred.volume), true_volume_mm3=float(full.volume),
                   volume_error=float(pred.volume / full.volume - 1.0))
    if truth_labels is not None and label_names is not None:
        point_labels = np.asarray(truth_labels)[t_face]
        parts = {}
        for i, name in enumerate(label_names):
            if name.startswith(THIN_PREFIXES) and np.any(point_labels == i):
                parts[name] = float(np.mean(d_tp[point_labels == i] < tau_mm))
        out["thin_completeness"] = parts
        out["thin_completeness_min"] = min(parts.values()) if parts else None
    return out


# ------------------------------------------------------------------ a project against its ground truth


def _calibration_against_truth(paths, config) -> dict | None:
    """The project's scanner model (its scan.yaml's calibration, else an accepted self-calibration) against the truth."""
    import json

    from .selfcal import GimbalModel

    if not paths.gt_scanner.exists():
        return None
    truth = json.loads(paths.gt_scanner.read_text())
    geometry = config.hardware.geometry
    if geometry.model is not None:
        out = calibration_errors(GimbalModel(**geometry.model.parameters),
                                 (geometry.pupil_distance.at_z0_mm, geometry.pupil_distance.per_z_mm), truth, config)
        cal = json.loads(paths.calibration_json.read_text()) if paths.calibration_json.exists() else {}
        lash = geometry.model.backlash
        for a in ("x", "y"):
            if lash.get(a) is not None:
                out[f"backlash_{a}_error"] = float(lash[a] - truth["backlash"][a])
        return {"source": "scan.yaml (scant calibrate)", **out, **({"reprojection_px": cal["reprojection_px"]} if cal else {})}
    if paths.selfcal_json.exists():
        sc = json.loads(paths.selfcal_json.read_text())
        if sc.get("accepted"):
            pd = sc.get("pupil_distance_mm")  # where the distance came from the focus stacks (--refine)
            pupil = None if pd is None else (pd["at_z0_mm"], pd["per_z_mm"])
            return {"source": "cameras/selfcal.json", **calibration_errors(GimbalModel(**sc["model"]), pupil, truth, config)}
    return None


def texture_error(vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray, texture: np.ndarray, views: list,
                  samples: int = 12000, seed: int = 1, min_cos: float = 0.5, inset_px: float = 3.0) -> dict:
    """Colour error of a textured mesh against all-in-focus images, in 8-bit levels (0-255).

    ``views``: (camera, RGB image, mask) per view. On ``samples`` points spread over the surface by
    area, a view scores a point it sees head-on (cos > ``min_cos``), ``inset_px`` inside its mask and
    not hidden by the mesh itself: the texture's colour there (through the UVs) against the image's
    pixel (bilinear). Shading in the images depends on the view, so even a perfect texture is not 0.
    """
    import trimesh

    from .reconstruct.texture_sampling import sample_texture

    v, f = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    mesh = trimesh.Trimesh(v, f, process=False)
    rng = np.random.default_rng(seed)
    fi = rng.choice(len(f), samples, p=mesh.area_faces / mesh.area)
    bary = rng.dirichlet([1.0, 1.0, 1.0], samples)
    P = np.einsum("nk,nkj->nj", bary, v[f[fi]])
    N = mesh.face_normals[fi]
    if trimesh.Trimesh(v, f).volume < 0:  # inward winding (merged, so the seams do not matter)
        N = -N
    col = sample_texture(texture, np.einsum("nk,nkj->nj", bary, np.asarray(uv, np.float64)[f[fi]]))
    errs = []
    for cam, image, mask in views:
        d = cam.center - P
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        px, z = cam.project(P)
        ok = (np.einsum("ij,ij->i", N, d) > min_cos) & (z > 0)
        ok &= (px[:, 0] > 2) & (px[:, 1] > 2) & (px[:, 0] < cam.width - 2) & (px[:, 1] < cam.height - 2)
        inner = cv2.distanceTransform((np.asarray(mask) > 0).astype(np.uint8), cv2.DIST_L2, 3)
        ii = np.flatnonzero(ok)
        ii = ii[inner[px[ii, 1].astype(int), px[ii, 0].astype(int)] >= inset_px]
        ii = ii[~mesh.ray.intersects_any(P[ii] + 1e-3 * N[ii], d[ii])]
        img = image.astype(np.float32) / (257.0 if image.dtype == np.uint16 else 1.0)
        ref = cv2.remap(img[..., :3], (px[ii, 0] - 0.5).astype(np.float32)[:, None],
                        (px[ii, 1] - 0.5).astype(np.float32)[:, None], cv2.INTER_LINEAR)[:, 0]
        errs.append(np.abs(col[ii] - ref).mean(axis=1))
    e = np.concatenate(errs) if errs else np.zeros(0)
    return {"colour_error_mean": float(e.mean()) if len(e) else None,
            "colour_error_median": float(np.median(e)) if len(e) else None, "samples": int(len(e)),
            "views": len(views)}


def _texture_against_truth(paths) -> dict | None:
    """The model's texture (baked by `scant reconstruct` from the project's own EDOFs and masks, with the
    estimated cameras) against the true all-in-focus images, seen through those same cameras."""
    import trimesh

    from .poses import load_cameras_json
    from .project import read_image

    obj, png = paths.model_file("obj"), paths.model_file("png")
    if not (obj.exists() and png.exists() and paths.cameras_json.exists()):
        return None
    m = trimesh.load(obj, process=False, force="mesh")
    uv = getattr(m.visual, "uv", None)
    if uv is None:
        return None
    cameras = {n: c for n, c in load_cameras_json(paths.cameras_json).items()
               if paths.gt_edof(n).exists() and paths.gt_silhouette(n).exists()}
    if not cameras:
        return None
    # The silhouette, as the texture scores before 2026-12-22 read it (points 3 px inside it).
    views = [(cam, read_image(paths.gt_edof(n)), cv2.imread(str(paths.gt_silhouette(n)), cv2.IMREAD_GRAYSCALE) > 127)
             for n, cam in cameras.items()]
    out = texture_error(np.asarray(m.vertices), np.asarray(m.faces), np.asarray(uv), read_image(png)[..., :3], views)
    out["against"] = paths.relative(paths.gt_edof(next(iter(cameras))).parent)  # ground_truth/edof
    return out


def _masks_against_truth(paths) -> dict | None:
    """IoU and boundary F of the masking stage's masks against the true ones (coverage >= 1/2)."""
    scores = []
    for p in paths.masks():
        truth = cv2.imread(str(paths.gt_mask(p.stem)), cv2.IMREAD_GRAYSCALE)
        pred = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if pred is not None and truth is not None and pred.shape == truth.shape:
            scores.append((iou(pred > 127, truth > 127), boundary_f_score(pred > 127, truth > 127)))
    if not scores:
        return None
    a = np.array(scores)
    return {"views": len(a), "iou_mean": float(a[:, 0].mean()), "iou_worst": float(a[:, 0].min()),
            "boundary_f_mean": float(a[:, 1].mean())}


def evaluate_project(root, tau_fraction: float = 0.005) -> dict:
    """Masks, cameras, model and texture of a synthetic project against ground_truth/; writes
    model/evaluation.json. The only reader of the ground truth besides benchmarks and tests: every
    stage scored here read the project's own inputs."""
    import json
    from pathlib import Path

    import trimesh

    from .meshio import read_labelled_ply
    from .poses import load_cameras_json
    from .project import ProjectError, ProjectPaths, write_json

    paths = ProjectPaths(Path(root))
    if not paths.gt_mesh.exists():
        raise ProjectError(f"{paths.ground_truth}: no ground truth (only synthetic scans have one)")
    out: dict = {}
    if (masks := _masks_against_truth(paths)) is not None:
        out["masks"] = masks
    cams = paths.cameras_json
    if cams.exists():
        scanner = json.loads(paths.gt_scanner.read_text()) if paths.gt_scanner.exists() else 0.0
        out["cameras"] = camera_errors(load_cameras_json(cams), load_cameras_json(paths.gt_cameras), scanner)
    from .config import load_config

    if (cal := _calibration_against_truth(paths, load_config(paths.config))) is not None:
        out["calibration"] = cal
    model = paths.model_file("ply")
    if model.exists():
        v, f, labels, names = read_labelled_ply(paths.gt_mesh)
        if "cameras" in out:
            # The truth in the model's frame: the same change of frame the cameras were scored through.
            frame = out["cameras"]["truth_to_estimate"]
            v = v @ np.array(frame["R"]).T + np.array(frame["t"])
        truth = trimesh.Trimesh(v, f, process=False)
        loaded = trimesh.load(model, process=False, force="mesh")
        merged = trimesh.Trimesh(loaded.vertices, loaded.faces, process=True)  # copies at one position joined
        # Closed as written? The clean-up splits a vertex where two sheets of the surface touch (a
        # pinch); merging those copies back makes edges with four faces, and a closed, consistently
        # oriented model was scored open (no volume). Connectivity stays the merged mesh's.
        pred = trimesh.Trimesh(loaded.vertices, loaded.faces, process=False)
        if not (pred.is_watertight and pred.is_winding_consistent):
            pred = merged
        info = json.loads(paths.gt_specimen.read_text())
        length = float(info.get("length_mm") or truth.extents.max())
        out["mesh"] = mesh_scores(pred, truth, tau_fraction * length, truth_labels=labels, label_names=names)
        out["mesh"]["specimen_length_mm"] = length
        out["mesh"]["watertight"] = bool(pred.is_watertight)
        apps = appendage_scores(merged, v, f, labels, names, out["mesh"]["tau_mm"], info.get("joints"))
        out["mesh"]["appendages"] = apps
        out["mesh"]["appendages_connected"] = all(a["connected"] for a in apps.values()) if apps else None
        if info.get("kind") == "gauge_blocks":
            out["gauge_steps"] = gauge_steps(pred, truth, labels, names, info["steps_mm"])
        if (tex := _texture_against_truth(paths)) is not None:
            out["texture"] = tex
        from .evaluate_rig import rig_against_truth  # model/rig.json of `scant rig`, where there is one

        if (rig := rig_against_truth(paths.model_dir, v, f, labels, names, info, length,
                                     out.get("cameras", {}).get("truth_to_estimate"))) is not None:
            out["rig"] = rig
    if not out:
        raise ProjectError(f"{paths.root}: nothing to evaluate yet; run `scant process`, `scant poses` and "
                           "`scant reconstruct`")
    write_json(paths.evaluation_json, out)
    return out


def gauge_steps(pred, truth, truth_labels: np.ndarray, label_names: list[str], steps_mm: list[float],
                margin_mm: float = 0.3, samples: int = 200_000, seed: int = 0) -> list[dict]:
    """Step heights of the gauge-block scene measured on a mesh by plane fits on the tread tops.

    Each tread's footprint comes from the true scene (its labelled top face),
    shrunk by ``margin_mm`` so that edge rounding does not count; surface points
    of ``pred`` over it, facing up, within 0.5 mm of the tread's height, are
    fitted with parallel planes (one shared normal, an offset per tread:
    ``postprocess.measure.measure_steps``, which the Blender add-on's gauge
    table uses too). A step is the distance between neighbouring planes.
    """
    import trimesh

    from .postprocess.measure import gauge_regions_from_truth, measure_steps, region_points

    pts, face = trimesh.sample.sample_surface(pred, samples, seed=seed)
    regions = gauge_regions_from_truth(truth.vertices, truth.faces, truth_labels, label_names, margin_mm)
    tops = [region_points(pts, pred.face_normals[face], r) for r in regions]
    out = []
    for r in measure_steps(tops, list(steps_mm)):
        if r.mean_mm is None:
            out.append({"step": r.step, "true_mm": r.nominal_mm, "measured_mm": None, "error_um": None})
            continue
        out.append({"step": r.step, "true_mm": r.nominal_mm, "measured_mm": r.mean_mm, "error_um": r.error_um,
                    "relative_error": r.relative_error, "std_um": 1000 * r.std_mm,
                    "plane_rms_um": 1000 * r.plane_rms_mm, "points": r.points})
    return out


# ------------------------------------------------------------------ appendages (legs, antennae) whole


def _axis_projection(points: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """Arc length (from the first point) of each point's nearest point on the polyline ``axis``."""
    a, b = axis[:-1], axis[1:]
    ab = b - a
    seg = np.linalg.norm(ab, axis=1)
    cum = np.r_[0.0, np.cumsum(seg)]
    ap = points[:, None, :] - a[None]
    t = np.clip(np.einsum("nsk,sk->ns", ap, ab) / np.maximum(seg ** 2, 1e-12), 0.0, 1.0)
    d = np.linalg.norm(ap - t[..., None] * ab[None], axis=2)
    k = d.argmin(axis=1)
    return cum[k] + t[np.arange(len(points)), k] * seg[k]


def _principal_axis(points: np.ndarray, towards: np.ndarray) -> np.ndarray:
    """Two-point axis along a part's principal direction, its first end the one nearer ``towards``."""
    c = points.mean(axis=0)
    u = np.linalg.svd(points - c, full_matrices=False)[2][0]
    s = (points - c) @ u
    ends = np.array([c + s.min() * u, c + s.max() * u])
    return ends if np.linalg.norm(ends[0] - towards) <= np.linalg.norm(ends[1] - towards) else ends[::-1]


def appendage_scores(pred, truth_vertices: np.ndarray, truth_faces: np.ndarray, truth_labels: np.ndarray,
                     label_names: list[str], tau_mm: float, joints: dict | None = None,
                     connect_factor: float = 3.0, exclude: tuple[str, ...] = ("pin",)) -> dict:
    """Per leg and antenna of the truth: is the model's part of it one piece with the body, how long
    is it, and how far from the base does it reach without a gap.

    An appendage is a joint chain of ``joints`` (``specimen.json``: ``leg_front_left`` with base, knee,
    ankle, tip) whose name prefixes labels starting with ``THIN_PREFIXES``; without joints, every such
    label on its own, its axis its true vertices' principal axis (base end nearer the body). The
    body is every other label except wings and ``exclude``. With d = ``connect_factor`` x tau:

    - the model's part of an appendage is every model face with a vertex within d of its true
      surface; the model's body part every face with a vertex within d of the true body;
    - ``connected``: the model restricted to both parts, split into edge-connected pieces; the
      body's piece is the one holding most of the body part's area. Connected when the body's
      piece covers some of its axis more than d beyond where the axis leaves the true body, and
      no other piece covers a stretch of it the body's piece does not (a leg cut in two, or
      missing, is not connected);
    - ``length_error``: the farthest model vertex of the appendage's part (all pieces), projected
      on the true axis, over the true axis length, minus 1 (a model longer than the truth by more
      than d is not credited: its overshoot counts in accuracy);
    - ``reach``: the axis cut in bins of d; a bin is covered where a face of the body's piece
      spans it (its vertices' projections), or where the axis runs inside the true body (the
      buried base); the covered run from the base to the first empty bin, as a fraction of the
      length.
    """
    import trimesh

    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    labels = np.asarray(truth_labels)
    tv, tf = np.asarray(truth_vertices, np.float64), np.asarray(truth_faces, np.int64)
    d_conn = connect_factor * tau_mm
    thin = [i for i, n in enumerate(label_names) if n.startswith(THIN_PREFIXES)]
    body = [i for i, n in enumerate(label_names)
            if i not in thin and n not in exclude and not n.startswith("wing")]
    if not thin or not body:
        return {}
    groups: dict[str, tuple[list[int], np.ndarray | None]] = {}
    for key, chain in (joints or {}).items():
        if key.startswith(THIN_PREFIXES) and isinstance(chain, dict):
            ids = [i for i in thin if label_names[i] == key or label_names[i].startswith(key + "_")]
            if ids:
                groups[key] = (ids, np.array(list(chain.values()), np.float64))
    grouped = {i for ids, _ in groups.values() for i in ids}
    for i in thin:
        if i not in grouped:
            groups[label_names[i]] = ([i], None)

    def part(ids):
        return trimesh.Trimesh(tv, tf[np.isin(labels, ids)], process=True)

    body_mesh = part(body)
    body_parts = [part([i]) for i in body]
    pv, pf = np.asarray(pred.vertices), np.asarray(pred.faces)

    def near(mesh):
        lo, hi = mesh.bounds[0] - d_conn, mesh.bounds[1] + d_conn
        cand = np.flatnonzero(np.all((pv >= lo) & (pv <= hi), axis=1))
        hit = np.zeros(len(pv), bool)
        if len(cand):
            hit[cand] = surface_distances(pv[cand], mesh) < d_conn
        return hit[pf].any(axis=1)

    near_body = near(body_mesh)
    adj = np.asarray(pred.face_adjacency)
    area = np.asarray(pred.area_faces)
    out = {}
    for name, (ids, axis) in groups.items():
        tm = part(ids)
        if axis is None:
            axis = _principal_axis(np.asarray(tm.vertices), body_mesh.centroid)
        length = float(np.sum(np.linalg.norm(np.diff(axis, axis=0), axis=1)))
        near_app = near(tm)
        keep = near_app | near_body
        idx = np.flatnonzero(keep)
        res = {"connected": False, "length_error": -1.0, "reach": 0.0, "true_length_mm": length,
               "length_mm": 0.0}
        nbins = max(1, int(np.ceil(length / d_conn)))
        # The buried base: axis samples inside a closed true body part count as covered.
        s_axis = np.linspace(0.0, length, 4 * nbins + 1)
        cum = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(axis, axis=0), axis=1))]
        samples = np.stack([np.interp(s_axis, cum, axis[:, k]) for k in range(3)], axis=1)
        inside = np.zeros(len(samples), bool)
        for bp in body_parts:
            if bp.is_watertight:
                inside |= bp.contains(samples)
        buried = np.zeros(nbins, bool)
        buried[np.minimum((s_axis[inside] / d_conn).astype(int), nbins - 1)] = True
        if near_app.any():
            pos = np.full(len(pf), -1)
            pos[idx] = np.arange(len(idx))
            e = adj[keep[adj].all(axis=1)]
            g = coo_matrix((np.ones(len(e)), (pos[e[:, 0]], pos[e[:, 1]])), shape=(len(idx), len(idx)))
            _, comp = connected_components(g, directed=False)
            body_comp = np.bincount(comp, weights=area[idx] * near_body[idx]).argmax()
            app_faces = idx[near_app[idx]]
            app_comp = comp[near_app[idx]]
            s = _axis_projection(pv[pf[app_faces]].reshape(-1, 3), axis).reshape(-1, 3)
            lo = np.minimum((s.min(axis=1) / d_conn).astype(int), nbins - 1)
            hi = np.minimum((s.max(axis=1) / d_conn).astype(int), nbins - 1)

            def cover(sel):
                c = np.zeros(nbins + 1, int)
                np.add.at(c, lo[sel], 1)
                np.add.at(c, hi[sel] + 1, -1)
                return np.cumsum(c)[:nbins] > 0

            mine = app_comp == body_comp
            covered = cover(mine) | buried
            others = cover(~mine) & ~covered
            near_vert = np.unique(pf[app_faces])
            # Vertices (not whole faces) within d of the true part: how far the model's part goes.
            lo_b, hi_b = tm.bounds[0] - d_conn, tm.bounds[1] + d_conn
            nv = near_vert[np.all((pv[near_vert] >= lo_b) & (pv[near_vert] <= hi_b), axis=1)]
            nv = nv[surface_distances(pv[nv], tm) < d_conn] if len(nv) else nv
            measured = float(_axis_projection(pv[nv], axis).max()) if len(nv) else 0.0
            run = int(np.argmin(covered)) if not covered.all() else nbins
            # Some of the body's piece must stand out of the body, by more than d beyond the buried base.
            base_run = int(np.argmin(buried)) if not buried.all() else nbins
            outside = cover(mine)[min(nbins, base_run + 1):].any()
            res.update(connected=bool(outside and not others.any()),
                       length_error=measured / length - 1.0, length_mm=measured,
                       reach=min(1.0, run * d_conn / length))
        out[name] = res
    return out
