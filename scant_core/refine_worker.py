"""The pycolmap half of pose refinement, run as its own process (``python -m scant_core.refine_worker JOB``).

pycolmap imported before cv2/Pillow breaks every later PNG write in that
process (platform-notes), so it never shares a process with the rest of
scant: this script imports cv2 and Pillow first, does SIFT inside the masks,
matches only the listed pairs (gimbal neighbours), triangulates from the
prior poses and writes the tracks to an .npz for refine.py.
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap; see above)
import numpy as np
import PIL.Image  # noqa: F401

import pycolmap  # noqa: E402


def colmap_camera_model(cam: dict) -> tuple[str, list[float]]:
    """COLMAP's model and parameters for a camera dict (``PinholeCamera.to_dict``): a calibrated lens's
    distortion goes to COLMAP too, so its matching and triangulation see the same camera refine.py does."""
    K = np.array(cam["K"])
    params = [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]
    k1, k2, p1, p2, k3 = (list(cam.get("dist") or []) + [0.0] * 5)[:5]
    if not any((k1, k2, p1, p2, k3)):
        return "PINHOLE", params
    if k3 == 0:
        return "OPENCV", params + [k1, k2, p1, p2]
    return "FULL_OPENCV", params + [k1, k2, p1, p2, k3, 0.0, 0.0, 0.0]  # OpenCV's five terms, k4..k6 = 0


def _write_model(folder: Path, camera_id: int, cam: dict, images: list[dict], ids: dict[str, int]) -> None:
    from scipy.spatial.transform import Rotation

    folder.mkdir(parents=True, exist_ok=True)
    model, params = colmap_camera_model(cam)
    (folder / "cameras.txt").write_text(
        f"{camera_id} {model} {cam['width']} {cam['height']} " + " ".join(repr(float(v)) for v in params) + "\n")
    lines = []
    for im in images:
        x, y, z, w = Rotation.from_matrix(np.array(im["R"])).as_quat()
        t = im["t"]
        lines += [f"{ids[im['name']]} {w!r} {x!r} {y!r} {z!r} {t[0]!r} {t[1]!r} {t[2]!r} {camera_id} {im['name']}", ""]
    (folder / "images.txt").write_text("\n".join(lines) + "\n")
    (folder / "points3D.txt").write_text("")


def run(job: dict) -> dict:
    work = Path(job["workdir"])
    image_dir, mask_dir, db = work / "images", work / "masks", work / "database.db"
    image_dir.mkdir(parents=True, exist_ok=True)
    mask_dir.mkdir(parents=True, exist_ok=True)
    finish = _match_tracks if job.get("tracks") == "matches" else _triangulate
    if job.get("triangulate_only") and db.exists():
        return finish(job, work, image_dir, db) if finish is _triangulate else finish(job, db)
    if db.exists():
        db.unlink()
    names = []
    for im in job["images"]:
        img = cv2.imread(im["image"], cv2.IMREAD_UNCHANGED)
        if img is None:
            raise SystemExit(f"{im['image']}: unreadable image")
        if img.dtype != np.uint8:
            img = (img.astype(np.float32) / 257.0 + 0.5).astype(np.uint8)
        cv2.imwrite(str(image_dir / im["name"]), img)
        mask = cv2.imread(im["mask"], cv2.IMREAD_GRAYSCALE)
        if mask is None:
            raise SystemExit(f"{im['mask']}: unreadable mask")
        keep = np.where(mask > 127, 255, 0).astype(np.uint8)
        k = int(job.get("mask_erode_px", 0))
        if k > 0:  # no features on the outline: there a descriptor straddles the occluding contour
            keep = cv2.erode(keep, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * k + 1, 2 * k + 1)))
        cv2.imwrite(str(mask_dir / f"{im['name']}.png"), keep)
        names.append(im["name"])
    model, params = colmap_camera_model(job["camera"])
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = model
    reader.camera_params = ",".join(repr(float(v)) for v in params)
    reader.mask_path = str(mask_dir)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = job.get("threads", 2)
    extraction.sift.max_num_features = job.get("max_features", 4000)
    pycolmap.extract_features(db, image_dir, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader, extraction_options=extraction,
                              device=pycolmap.Device.cpu)
    pairs = work / "pairs.txt"
    pairs.write_text("".join(f"{a} {b}\n" for a, b in job["pairs"]))
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = job.get("threads", 2)
    pycolmap.match_image_pairs(db, matching_options=matching,
                               pairing_options=pycolmap.ImportedPairingOptions(match_list_path=pairs),
                               device=pycolmap.Device.cpu)
    return _triangulate(job, work, image_dir, db) if finish is _triangulate else finish(job, db)


def _match_tracks(job: dict, db: Path) -> dict:
    """Tracks from the verified two-view matches alone (no poses): every pair's inlier matches joined
    by union-find, tracks seen twice in one image dropped. What self-calibration needs when the
    prior poses are too far off for triangulation to keep the tracks."""
    index = {im["name"]: k for k, im in enumerate(job["images"])}
    with pycolmap.Database.open(db) as d:
        images = {im.image_id: im.name for im in d.read_all_images()}
        keypoints = {i: np.asarray(d.read_keypoints(i))[:, :2] for i in images}
        pair_ids, geoms = d.read_two_view_geometries()
    parent: dict = {}

    def find(a):
        while parent.setdefault(a, a) != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for pid, g in zip(pair_ids, geoms):
        i1, i2 = pycolmap.pair_id_to_image_pair(pid)
        for a, b in np.asarray(g.inlier_matches).reshape(-1, 2):
            ra, rb = find((i1, int(a))), find((i2, int(b)))
            if ra != rb:
                parent[ra] = rb
    tracks: dict = {}
    for node in list(parent):
        tracks.setdefault(find(node), []).append(node)
    obs_point, obs_image, obs_xy = [], [], []
    n = 0
    for members in tracks.values():
        imgs = [m[0] for m in members]
        if len(members) < 2 or len(set(imgs)) != len(imgs):
            continue
        for image_id, kp in members:
            obs_point.append(n)
            obs_image.append(index[images[image_id]])
            obs_xy.append(keypoints[image_id][kp])
        n += 1
    np.savez(job["output"], points=np.zeros((n, 3)), obs_point=np.array(obs_point, np.int64),
             obs_image=np.array(obs_image, np.int64), obs_xy=np.array(obs_xy, np.float64).reshape(-1, 2))
    return {"points": n, "observations": len(obs_point), "pairs": len(job["pairs"])}


def _triangulate(job: dict, work: Path, image_dir: Path, db: Path) -> dict:
    """Points from the job's poses and the database's matches; tracks to the job's output file."""
    cam = job["camera"]
    with pycolmap.Database.open(db) as d:
        ids = {im.name: im.image_id for im in d.read_all_images()}
        camera_id = d.read_all_cameras()[0].camera_id
        n_keypoints = {name: d.num_keypoints_for_image(i) for name, i in ids.items()}
    _write_model(work / "prior", camera_id, cam, job["images"], ids)
    prior = pycolmap.Reconstruction(work / "prior")
    out_dir = work / "triangulated"
    if out_dir.exists():
        shutil.rmtree(out_dir)
    out_dir.mkdir()
    rec = pycolmap.triangulate_points(prior, db, image_dir, out_dir)
    index = {im["name"]: k for k, im in enumerate(job["images"])}
    by_id = {i: index[name] for name, i in ids.items()}
    points, obs_point, obs_image, obs_xy = [], [], [], []
    for p_idx, (pid, p) in enumerate(rec.points3D.items()):
        points.append(p.xyz)
        for el in p.track.elements:
            image = rec.images[el.image_id]
            obs_point.append(p_idx)
            obs_image.append(by_id[el.image_id])
            obs_xy.append(image.points2D[el.point2D_idx].xy)
    np.savez(job["output"], points=np.array(points, np.float64).reshape(-1, 3), obs_point=np.array(obs_point, np.int64),
             obs_image=np.array(obs_image, np.int64), obs_xy=np.array(obs_xy, np.float64).reshape(-1, 2))
    return {"points": len(points), "observations": len(obs_point), "keypoints": n_keypoints,
            "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error()), "pairs": len(job["pairs"])}


if __name__ == "__main__":
    job = json.loads(Path(sys.argv[1]).read_text())
    print(json.dumps(run(job)))
