"""Synthetic training data rendered by Blender (issue 21): exact labels, formats, reproducibility, resume.

One small specimen (the synthetic arthropod's ground-truth mesh and rig, written as a project
folder), rendered with Cycles at 256 x 192 (not square: a swapped width and height shows) with few
samples. The labels are checked against what Blender itself says: the posed bones read back from
the saved scene and projected by Blender's own camera (``world_to_camera_view``), and the instance-ID
render.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from scant_core.synthdata.generate import SynthError, SynthOptions, generate
from scant_core.synthdata.randomize import default_limits, draw_pose, draw_sample
from scant_core.synthdata.rigkeys import rig_keypoints

W, H = 256, 192
L = 20.0


def _project(tmp: Path) -> Path:
    from scant_core.meshio import write_labelled_ply
    from scant_core.synthetic.specimen import make_arthropod

    sp = make_arthropod(L, seed=0, wings=False)
    gt = tmp / "specimen" / "ground_truth"
    gt.mkdir(parents=True)
    write_labelled_ply(gt / "specimen.ply", sp.vertices, sp.faces, sp.labels, sp.label_names)
    (gt / "specimen.json").write_text(json.dumps({"labels": sp.label_names, **sp.info}))
    return gt.parent


# The constructed occlusion: B at the origin, A one body length nearer a camera that looks along -x
# from just above the ground; both broadside, so A's body hides B's thorax.
OCCLUSION = {"individuals": [{"position": [0.0, 0.0], "yaw_deg": 90.0, "scale": 1.0},
                             {"position": [1.1 * L, 0.0], "yaw_deg": 90.0, "scale": 1.0}],
             "camera": {"azimuth_deg": 0.0, "elevation_deg": 3.0, "roll_deg": 0.0, "lens_mm": 50.0,
                        "distance_mm": 5 * L, "target": [0.0, 0.0, 3.0], "dof_fstop": None},
             "clutter": []}


# Motion blur on the second sample, so that the same-bytes check covers it too: camera shake, and the
# first of two individuals walking while the shutter is open (the second stands still).
MOVE = {"shift_mm": 0.5, "heading_deg": 30.0}
BLUR = {"motion_blur": {"shift_mm": 0.4, "angle_deg": 30.0},
        "individuals": [{"position": [0.0, 0.0], "yaw_deg": 30.0, "scale": 1.0, "motion": MOVE},
                        {"position": [1.5 * L, 0.6 * L], "yaw_deg": 200.0, "scale": 1.0, "motion": None}],
        "camera": {"azimuth_deg": 60.0, "elevation_deg": 45.0, "roll_deg": 0.0, "lens_mm": 50.0,
                   "distance_mm": 5 * L, "target": [0.75 * L, 0.3 * L, 3.0], "dof_fstop": None}}


def _options(out: Path, **kw) -> SynthOptions:
    base = dict(n=3, out=out, width=W, height=H, seed=7, engine="cycles", samples=4, per_task=3, threads=2,
                mesh="truth", val_every=3, sheet=4)
    base.update(kw)
    return SynthOptions(**base)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("synth")
    model = _project(tmp)
    out = tmp / "data"
    result = generate([model], _options(out, overrides={"s000001": BLUR, "s000002": OCCLUSION}, keep_blend=("s000000", "s000001"),
                                        passes=("depth", "normal")))
    assert not result.failed, result.failed
    return model, out, result


def _records(out: Path) -> dict[str, dict]:
    return {p.stem: json.loads(p.read_text()) for p in sorted((out / "samples").glob("s*.json"))}


READBACK = r"""
import json, sys
import bpy
from bpy_extras.object_utils import world_to_camera_view
blend, meta = sys.argv[1], json.load(open(sys.argv[2]))
bpy.ops.wm.open_mainfile(filepath=blend)
sc = bpy.context.scene
W, H = sc.render.resolution_x, sc.render.resolution_y
out = {}
for arm in bpy.data.objects:
    if arm.type == "ARMATURE" and "scant_individual" in arm:
        pts, px = [], []
        for kp in meta["keypoints"]:
            pb = arm.pose.bones[kp["bone"]]
            p = arm.matrix_world @ (pb.head if kp["end"] == "head" else pb.tail)
            u = world_to_camera_view(sc, sc.camera, p)
            pts.append(list(p))
            px.append([u.x * W, (1 - u.y) * H])
        out[int(arm["scant_individual"])] = {"points": pts, "pixels": px}
print(json.dumps(out))
"""


def _readback(out: Path, name: str, script: str = READBACK) -> dict:
    meta = next((out / "models").glob("*-*[0-9a-f].json"))
    read = subprocess.run([sys.executable, "-c", script, str(out / "samples" / f"{name}.blend"), str(meta)],
                          capture_output=True, text=True, timeout=120)
    assert read.returncode == 0, read.stderr[-2000:]
    return json.loads(read.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("name", ["s000000", "s000001"])
def test_keypoints_are_the_posed_bones_projected_by_blenders_camera(run, name):
    """Every labelled keypoint within 0.5 px of its bone's head (or leaf tail) in the posed rig read
    back from the saved scene and projected by Blender's own camera; the 3D keypoint is that point.
    s000001 is motion-blurred (camera and an individual moving): its labels are the shutter's middle."""
    model, out, _ = run
    rec = _records(out)[name]
    blender = _readback(out, name)
    assert len(blender) == len(rec["instances"]) >= 1
    labelled = 0
    for inst in rec["instances"]:
        b = blender[str(inst["id"])]
        np.testing.assert_allclose(inst["keypoints_3d"], b["points"], atol=1e-4)
        vis = np.array(inst["visibility"])
        err = np.linalg.norm(np.array(inst["keypoints"]) - np.array(b["pixels"]), axis=1)[vis > 0]
        assert err.max() < 0.5, err.max()
        labelled += len(err)
    assert labelled > 20


MOTION = r"""
import json, sys
import bpy
bpy.ops.wm.open_mainfile(filepath=sys.argv[1])
sc = bpy.context.scene
out = {"blur": sc.render.use_motion_blur, "shutter": sc.render.motion_blur_shutter, "frame": sc.frame_current,
       "bodies": {}}
for sub in (0.5, 1.0, 1.5):  # the shutter opens half a frame before the labelled frame and closes half after
    sc.frame_set(int(sub), subframe=sub - int(sub))
    for o in bpy.data.objects:
        if o.name.startswith("scant_individual_"):
            out["bodies"].setdefault(o.name, []).append(list(o.matrix_world.translation))
print(json.dumps(out))
"""


def test_moving_individual_is_blurred_across_the_shutter(run):
    """The walking individual's body moves MOVE's shift along its heading while the shutter is open
    (frames 0.5 to 1.5, motion blur on) and is where its labels put it at the middle; the other stands
    still; both motions are recorded with the sample."""
    _, out, _ = run
    rec = _records(out)["s000001"]
    moving, still = rec["params"]["individuals"]
    assert moving["motion"] == MOVE and still["motion"] is None
    got = _readback(out, "s000001", MOTION)
    assert got["blur"] and got["shutter"] == 1.0 and got["frame"] == 1
    h = np.radians(MOVE["heading_deg"])
    first, second = (np.array(got["bodies"][f"scant_individual_{k}"]) for k in (1, 2))
    np.testing.assert_allclose(first[2] - first[0], MOVE["shift_mm"] * np.array([np.cos(h), np.sin(h), 0.0]),
                               atol=1e-5)
    np.testing.assert_allclose(first[1], 0.5 * (first[0] + first[2]), atol=1e-5)  # the middle: the labels' pose
    np.testing.assert_allclose(first[1], 0.0, atol=1e-6)
    np.testing.assert_allclose(second, 0.0, atol=1e-6)


RAYCAST = r"""
import json, sys
import bpy
import numpy as np
from mathutils import Vector
from mathutils.bvhtree import BVHTree
blend, rec = sys.argv[1], json.load(open(sys.argv[2]))
bpy.ops.wm.open_mainfile(filepath=blend)
trees = []
for o in bpy.data.objects:
    if o.type == "MESH" and not o.hide_render:
        M = o.matrix_world
        trees.append((BVHTree.FromPolygons([M @ v.co for v in o.data.vertices],
                                           [tuple(p.vertices) for p in o.data.polygons]), o.pass_index))
K, R, t = (np.array(rec["camera"][k]) for k in ("K", "R", "t"))
C = -R.T @ t
W, H = rec["width"], rec["height"]
ids, z, nrm = np.zeros((H, W), int), np.zeros((H, W)), np.zeros((H, W, 3))
for r in range(H):
    for c in range(W):
        d = R.T @ np.linalg.solve(K, [c + 0.5, r + 0.5, 1.0])
        best = None
        for tree, who in trees:
            hit = tree.ray_cast(Vector(C), Vector(d / np.linalg.norm(d)))
            if hit[0] is not None and (best is None or hit[3] < best[0]):
                best = (hit[3], who, hit[0], hit[1])
        if best:
            ids[r, c] = best[1]
            z[r, c] = (R @ np.array(best[2]) + t)[2]
            nrm[r, c] = best[3]
passes = {}
for kind in ("depth", "normal"):
    img = bpy.data.images.load(sys.argv[3] + "/" + rec["passes"][kind])
    px = np.array(img.pixels[:]).reshape(H, W, img.channels)[::-1]  # Blender's rows run bottom-up
    passes[kind] = px[..., 0] if kind == "depth" else px[..., :3]
np.savez(sys.argv[4], ids=ids, z=z, normal=nrm, depth_pass=passes["depth"], normal_pass=passes["normal"])
"""


def test_id_render_is_what_rays_through_the_pixel_centres_hit(run, tmp_path):
    """The masks are exact and the camera labels agree with the renderer: rays through every pixel
    centre, built from the sample's K, R, t alone and cast against the posed meshes saved with the
    scene, hit the individual the ID render shows there (all but pixels an outline passes within a
    hair of); and the body's seen joints lie on their own individual's pixels."""
    import cv2

    _, out, _ = run
    rec = _records(out)["s000000"]
    read = subprocess.run([sys.executable, "-c", RAYCAST, str(out / "samples" / "s000000.blend"),
                           str(out / "samples" / "s000000.json"), str(out / "samples"), str(tmp_path / "cast.npz")],
                          capture_output=True, text=True, timeout=300)
    assert read.returncode == 0, read.stderr[-2000:]
    got = np.load(tmp_path / "cast.npz")
    cast = got["ids"]
    ids = cv2.imread(str(out / "samples" / rec["ids"]), cv2.IMREAD_UNCHANGED)
    assert ids.shape == cast.shape == (H, W)
    assert (ids > 0).sum() > 500
    assert np.mean(cast == ids) > 0.999, np.mean(cast == ids)
    # The depth pass is the camera-frame z of the same hits; the normal pass their (smooth) normal.
    hit = (got["z"] > 0) & (got["depth_pass"] > 0)
    assert hit.mean() > 0.5
    rel = np.abs(got["depth_pass"][hit] - got["z"][hit]) / got["z"][hit]
    assert np.quantile(rel, 0.99) < 1e-5, np.quantile(rel, 0.99)
    dots = np.sum(got["normal_pass"][hit] * got["normal"][hit], axis=1)
    assert np.median(dots) > 0.99 and np.mean(dots > 0.9) > 0.95
    for inst in rec["instances"]:
        for name, (x, y), v in zip(rec["keypoint_names"], inst["keypoints"], inst["visibility"]):
            if v == 2 and name in ("thorax", "head"):
                assert ids[int(y), int(x)] == inst["id"], name


def test_keypoint_hidden_behind_another_individual_is_occluded(run):
    """In the constructed scene every keypoint of the individual behind that falls well inside the
    front one's pixels in the ID render (its 3 x 3 neighbourhood all the front one's) is marked
    hidden, and there are at least three; the front one's keypoints are seen on its own pixels. (Which
    keypoints these are depends on the drawn poses, which the scene leaves as drawn.)"""
    _, out, _ = run
    rec = _records(out)["s000002"]
    assert rec["params"]["camera"]["azimuth_deg"] == 0.0  # the constructed scene was used
    import cv2

    ids = cv2.imread(str(out / "samples" / rec["ids"]), cv2.IMREAD_UNCHANGED)
    behind, front = rec["instances"][0], rec["instances"][1]

    def inside(x, y, who):
        r, c = int(y), int(x)
        return 1 <= r < H - 1 and 1 <= c < W - 1 and bool((ids[r - 1:r + 2, c - 1:c + 2] == who).all())

    under = [v for (x, y), v in zip(behind["keypoints"], behind["visibility"]) if v and inside(x, y, front["id"])]
    assert len(under) >= 3 and all(v == 1 for v in under), under  # in the frame, hidden
    seen_front = [v for (x, y), v in zip(front["keypoints"], front["visibility"]) if inside(x, y, front["id"])]
    assert seen_front.count(2) >= 5


def test_coco_masks_boxes_and_areas_match_the_id_render(run):
    import cv2
    from pycocotools.coco import COCO

    _, out, _ = run
    recs = _records(out)
    n_ann = 0
    for split in ("train", "val"):
        coco = COCO(str(out / "coco" / "annotations" / f"instances_{split}.json"))
        cat = coco.loadCats(coco.getCatIds())[0]
        assert len(cat["keypoints"]) == len(recs["s000000"]["keypoint_names"]) and cat["skeleton"]
        for img in coco.loadImgs(coco.getImgIds()):
            name = Path(img["file_name"]).stem
            ids = cv2.imread(str(out / "samples" / recs[name]["ids"]), cv2.IMREAD_UNCHANGED)
            assert (img["width"], img["height"]) == (W, H)
            anns = coco.loadAnns(coco.getAnnIds(imgIds=img["id"]))
            assert len(anns) == len(np.unique(ids)) - 1
            for ann, inst in zip(anns, recs[name]["instances"]):
                mask = coco.annToMask(ann).astype(bool)
                assert np.array_equal(mask, ids == inst["id"])
                assert ann["area"] == mask.sum()
                rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
                assert ann["bbox"] == [cols[0], rows[0], cols[-1] + 1 - cols[0], rows[-1] + 1 - rows[0]]
                n_ann += 1
    assert n_ann >= 4


def test_yolo_and_dlc_files(run):
    _, out, _ = run
    for task in ("detect", "segment", "pose"):
        labels = list((out / "yolo" / task / "labels").rglob("*.txt"))
        assert len(labels) == 3
        for f in labels:
            for line in f.read_text().splitlines():
                vals = np.array(line.split()[1:], float)
                coords = vals if task != "pose" else np.concatenate([vals[:4], vals[4:].reshape(-1, 3)[:, :2].ravel()])
                assert coords.min() >= 0 and coords.max() <= 1
    assert "kpt_shape" in (out / "yolo" / "pose" / "data.yaml").read_text()
    csv = next((out / "dlc").rglob("CollectedData_*.csv")).read_text().splitlines()
    assert [r.split(",")[0] for r in csv[:4]] == ["scorer", "individuals", "bodyparts", "coords"]
    assert len(csv) == 4 + 3
    assert (out / "report" / "contact_sheet.jpg").stat().st_size > 1000


def test_same_seed_same_bytes_other_seed_other_images_and_resume(run, tmp_path):
    model, out, first = run
    recs = _records(out)
    # The same seed in another folder, one sample per Blender process: the same bytes, so a sample
    # does not depend on the chunk it was rendered in.
    again = generate([model], _options(tmp_path / "again", n=2, per_task=1, formats=("coco",),
                                       overrides={"s000001": BLUR}))
    for name in ("s000000", "s000001"):
        for suffix in (".jpg", "_ids.png"):
            assert (out / "samples" / f"{name}{suffix}").read_bytes() == \
                (tmp_path / "again" / "samples" / f"{name}{suffix}").read_bytes()
        rec = json.loads((tmp_path / "again" / "samples" / f"{name}.json").read_text())
        for key in ("camera", "instances", "params"):  # (the digests differ: the first run adds passes)
            assert rec[key] == recs[name][key]
    assert sorted(again.rendered) == ["s000000", "s000001"]
    other = generate([model], _options(tmp_path / "other", n=1, seed=8, formats=("coco",)))
    assert other.rendered == ["s000000"]
    assert (tmp_path / "other" / "samples" / "s000000.jpg").read_bytes() != \
        (out / "samples" / "s000000.jpg").read_bytes()
    # Resume: a run of 2 killed while rendering its second sample (no record yet) renders only that one.
    stamp = (tmp_path / "again" / "samples" / "s000000.json").stat().st_mtime_ns
    (tmp_path / "again" / "samples" / "s000001.json").unlink()
    resumed = generate([model], _options(tmp_path / "again", n=2, per_task=1, formats=("coco",),
                                         overrides={"s000001": BLUR}))
    assert resumed.rendered == ["s000001"] and resumed.skipped == ["s000000"]
    assert (tmp_path / "again" / "samples" / "s000000.json").stat().st_mtime_ns == stamp
    log = [json.loads(x) for x in (tmp_path / "again" / "log.jsonl").read_text().splitlines()]
    last = {e["sample"]: e["status"] for e in log if e.get("run") == log[-1]["run"] and "sample" in e}
    assert last == {"s000000": "skipped", "s000001": "rendered"}


def test_poses_stay_within_the_limits_and_mirror():
    from scant_core.postprocess.rig import skeleton_from_joints
    from scant_core.synthetic.specimen import make_arthropod

    joints = make_arthropod(L, seed=0, wings=False).info["joints"]
    bones = [{"name": b.name, "parent": b.parent, "head": b.head, "tail": b.tail, "limits": default_limits(b.name)}
             for b in skeleton_from_joints(joints)]
    rng = np.random.default_rng(0)
    for mode in ("random", "symmetric"):
        for _ in range(20):
            pose = draw_pose(rng, bones, mode)
            for b in bones:
                f0, f1, u0, u1 = b["limits"]
                fwd, up = pose[b["name"]]
                assert f0 <= fwd <= f1 and u0 <= up <= u1
    sym = draw_pose(rng, bones, "symmetric")
    assert sym["leg_hind_right_tibia"] == sym["leg_hind_left_tibia"]
    asym = draw_pose(rng, bones, "random")
    assert asym["leg_hind_right_tibia"] != asym["leg_hind_left_tibia"]
    # The limits are asymmetric where the joint is (a femur lifts further than it drops).
    assert default_limits("leg_front_left_femur")[3] != -default_limits("leg_front_left_femur")[2]
    rig = {"length_mm": L, "bones": bones, "gaits": {"tripod": None, "wave": None}}  # (gaits: their own test)
    assert draw_sample(5, rig) == draw_sample(5, rig) != draw_sample(6, rig)
    kp = rig_keypoints(bones)
    names = [k["name"] for k in kp["keypoints"]]
    assert "abdomen" not in names and "thorax" in names  # the abdomen starts at the thorax's head
    assert "leg_front_left_tarsus_tip" in names and len(names) == len(set(names))


def test_gait_pose_is_a_tripod_walk_within_the_joint_limits():
    """The gait mode's poses are moments of scant_core.kinematics' tripod walk: at every phase three
    feet (front and hind of one side, middle of the other) stand on the ground and the other three are
    lifted or landing; every joint's angles lie within the rig's limits; the rotations the worker
    applies are those angles; a sample drawn in gait mode records its gait and phase."""
    from scant_core.kinematics.gait import find_legs
    from scant_core.kinematics.skeleton import axis_angle, euler_xyz
    from scant_core.postprocess.rig import skeleton_from_joints
    from scant_core.synthdata.randomize import GAIT_FRAMES, gait_cycle, solve_gaits
    from scant_core.synthetic.specimen import make_arthropod

    joints = make_arthropod(L, seed=0, wings=False).info["joints"]
    bones = [{"name": b.name, "parent": b.parent, "head": list(b.head), "tail": list(b.tail),
              "limits": default_limits(b.name)} for b in skeleton_from_joints(joints)]
    cycle = gait_cycle(bones, "tripod")
    sk = cycle.skeleton
    legs, _, _ = find_legs(sk)
    feet = [leg.bones[-1] for leg in legs]
    ground = sk.pose(np.zeros((len(sk.names), 3)))[2][feet, 2].min()
    leg_length = np.mean([sk.lengths[leg.bones].sum() for leg in legs])
    lifted_any = 0
    for phase in np.arange(GAIT_FRAMES) / GAIT_FRAMES:
        e = cycle.euler_deg(phase)
        for i, b in enumerate(bones):
            f0, f1, u0, u1 = b["limits"]
            assert u0 - 1e-9 <= e[i, 0] <= u1 + 1e-9 and f0 - 1e-9 <= e[i, 2] <= f1 + 1e-9
            assert abs(e[i, 1]) < 1e-9  # no twist
        height = (sk.pose(np.radians(e))[2][feet, 2] - ground) / leg_length
        down = np.abs(height) < 0.01
        assert down.sum() >= 3, (phase, height)
        tripods = {(leg.rank + leg.side) % 2 for leg, d in zip(legs, down) if not d}
        assert len(tripods) <= 1  # what is off the ground is one tripod
        lifted_any += int(height.max() > 0.05)
        # The worker's rotation vectors are the same turns, seen in the rest orientation.
        for i, (name, rv) in enumerate(cycle.pose(phase).items()):
            angle = np.linalg.norm(rv)
            W = axis_angle(np.asarray(rv) / angle, np.radians(angle)) if angle > 1e-9 else np.eye(3)
            # (2e-4: the kinematics' rest frames, made as Blender makes them, are orthonormal to 6e-5.)
            np.testing.assert_allclose(W, sk.rest[i] @ euler_xyz(np.radians(e[i])) @ sk.rest[i].T, atol=2e-4)
    assert lifted_any >= GAIT_FRAMES // 2  # the swing legs leave the ground through most of the cycle
    rig = {"length_mm": L, "bones": bones, "gaits": {"tripod": np.asarray(cycle.angles).tolist(), "wave": None}}
    assert solve_gaits(bones)["tripod"] == np.round(cycle.angles, 6).tolist()  # (cached: no second solve)
    drawn = draw_sample(3, rig, {"pose_mode": "gait"})
    for ind in drawn["individuals"]:
        # The wave gait is marked unavailable in this rig description: those fall back to a random pose.
        if ind["pose_mode"] == "gait":
            assert ind["gait"]["kind"] == "tripod" and 0.0 <= ind["gait"]["phase"] < 1.0
            assert ind["pose"] == cycle.pose(ind["gait"]["phase"])
        else:
            assert ind["pose_mode"] == "random" and ind["gait"] is None


PLACE_LANDMARKS = r"""
import sys
sys.path.insert(0, sys.argv[3])
import bpy
from blender_addon.postprocess.landmarks import place_landmarks
bpy.ops.wm.open_mainfile(filepath=sys.argv[1])
placed = place_landmarks(bpy.data.objects["scant_specimen"], "insect")
bpy.ops.wm.save_as_mainfile(filepath=sys.argv[2])
print(len(placed))
"""

EMPTIES = r"""
import json, sys
import bpy
from bpy_extras.object_utils import world_to_camera_view
bpy.ops.wm.open_mainfile(filepath=sys.argv[1])
sc = bpy.context.scene
W, H = sc.render.resolution_x, sc.render.resolution_y
out = {}
for e in bpy.data.objects:
    if e.type == "EMPTY" and "scant_landmark" in e and "scant_individual" in e:
        u = world_to_camera_view(sc, sc.camera, e.matrix_world.translation)
        out.setdefault(str(e["scant_individual"]), {})[e["scant_landmark"]] = [u.x * W, (1 - u.y) * H]
print(json.dumps(out))
"""


def test_named_landmarks_are_keypoints_in_every_format(run, tmp_path):
    """A specimen .blend with the add-on's landmarks (Place Landmarks: empties on the bones) gives
    every landmark as a keypoint: within 0.5 px of the empty Blender carried into the pose, projected
    by Blender's camera; seen ones on their individual's pixels, those on the far side marked hidden;
    in COCO's category, YOLO's pose shape and DeepLabCut's bodyparts."""
    import cv2

    _, out, _ = run
    prepared = next((out / "models").glob("*-*[0-9a-f].blend"))
    blend = tmp_path / "landmarked.blend"
    placed = subprocess.run([sys.executable, "-c", PLACE_LANDMARKS, str(prepared), str(blend),
                             str(Path(__file__).resolve().parents[1])], capture_output=True, text=True, timeout=180)
    assert placed.returncode == 0, placed.stderr[-2000:]
    n_landmarks = int(placed.stdout.strip().splitlines()[-1])
    assert n_landmarks >= 20
    view = {"individuals": [{"position": [0.0, 0.0], "yaw_deg": 20.0, "scale": 1.0, "motion": None}],
            "camera": {"azimuth_deg": 120.0, "elevation_deg": 55.0, "roll_deg": 0.0, "lens_mm": 50.0,
                       "distance_mm": 3 * L, "target": [0.0, 0.0, 2.0], "dof_fstop": None},
            "clutter": [], "motion_blur": None}
    lm = tmp_path / "lm"
    res = generate([blend], _options(lm, n=1, samples=2, keep_blend=("s000000",), overrides={"s000000": view}))
    assert not res.failed, res.failed
    rec = _records(lm)["s000000"]
    names = rec["keypoint_names"]
    rig_joints = _records(out)["s000000"]["keypoint_names"]
    assert names[:len(rig_joints)] == rig_joints and len(names) == len(rig_joints) + n_landmarks
    empties = _readback(lm, "s000000", EMPTIES)["1"]
    assert len(empties) == n_landmarks
    inst = rec["instances"][0]
    ids = cv2.imread(str(lm / "samples" / rec["ids"]), cv2.IMREAD_UNCHANGED)
    seen = hidden = on_pixels = 0
    for name, (x, y), v in zip(names, inst["keypoints"], inst["visibility"]):
        if name not in empties:
            continue
        if v:
            assert np.hypot(x - empties[name][0], y - empties[name][1]) < 0.5, name
        if v == 2:
            seen += 1
            near = ids[max(0, int(y) - 2):int(y) + 3, max(0, int(x) - 2):int(x) + 3]
            on_pixels += (near == inst["id"]).any()
        hidden += v == 1
    assert seen >= 10 and hidden >= 1, (seen, hidden)
    # Seen landmarks lie on their individual's pixels (within 2 px: a leg's tip is thinner than a pixel
    # here, and the ID pass samples pixel centres).
    assert on_pixels >= 0.85 * seen, (on_pixels, seen)
    from pycocotools.coco import COCO

    cat = COCO(str(lm / "coco" / "annotations" / "instances_train.json")).loadCats(1)[0]
    assert cat["keypoints"] == names and "head_apex" in names
    import yaml

    assert yaml.safe_load((lm / "yolo" / "pose" / "data.yaml").read_text())["kpt_shape"] == [len(names), 3]
    csv = next((lm / "dlc").rglob("CollectedData_*.csv")).read_text().splitlines()
    assert "head_apex" in csv[2].split(",")


def test_bad_input_is_one_line(tmp_path):
    with pytest.raises(SynthError, match="no rig"):
        generate([tmp_path], _options(tmp_path / "o"))
    with pytest.raises(SynthError, match="--engine"):
        generate([tmp_path], _options(tmp_path / "o", engine="octane"))


def test_addon_operator_renders_the_rig_in_this_file(tmp_path):
    """The panel's operator saves the open file and runs synth-data on it (here waiting for it)."""
    import bpy

    import blender_addon

    blender_addon.register()
    made = []
    try:
        assert hasattr(bpy.types, "SCANT_OT_synth_data") and hasattr(bpy.types, "VIEW3D_PT_scant_synthdata")
        sc = bpy.context.scene
        # Nothing rigged yet: the operator is unavailable (greyed out), not an error on click.
        assert not any(o.type == "MESH" and any(m.type == "ARMATURE" for m in o.modifiers) for o in sc.objects)
        assert not bpy.ops.scant.synth_data.poll()
        arm = bpy.data.objects.new("toy rig", bpy.data.armatures.new("toy rig"))
        sc.collection.objects.link(arm)
        made.append(arm)
        bpy.context.view_layer.objects.active = arm
        bpy.ops.object.mode_set(mode="EDIT")
        body = arm.data.edit_bones.new("thorax")
        body.head, body.tail = (0, 0, 0), (8, 0, 0)
        leg = arm.data.edit_bones.new("leg_left_femur")
        leg.head, leg.tail, leg.parent, leg.use_connect = (8, 0, 0), (8, 6, 0), body, True
        bpy.ops.object.mode_set(mode="OBJECT")
        me = bpy.data.meshes.new("toy")
        box = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
        quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
        v = np.vstack([box * [8, 3, 3] - [0, 1.5, 1.5], box * [1, 6, 1] + [7.5, 0, -0.5]])
        me.from_pydata(v.tolist(), [], quads + [tuple(i + 8 for i in q) for q in quads])
        obj = bpy.data.objects.new("toy", me)
        sc.collection.objects.link(obj)
        made.append(obj)
        obj.vertex_groups.new(name="thorax").add(list(range(8)), 1.0, "REPLACE")
        obj.vertex_groups.new(name="leg_left_femur").add(list(range(8, 16)), 1.0, "REPLACE")
        obj.modifiers.new("rig", "ARMATURE").object = arm
        obj.parent = arm
        bpy.context.view_layer.objects.active = obj
        out = tmp_path / "from_blender"
        assert bpy.ops.scant.synth_data.poll()
        assert bpy.ops.scant.synth_data(out=str(out), n=1, size=64, samples=1, pose="symmetric", max_individuals=1,
                                        wait=True) == {"FINISHED"}
        rec = json.loads((out / "samples" / "s000000.json").read_text())
        assert rec["keypoint_names"] == ["thorax", "leg_left_femur", "leg_left_femur_tip"]
        # The dialog's choices reach the run.
        assert [i["pose_mode"] for i in rec["params"]["individuals"]] == ["symmetric"]
        assert (out / "coco" / "annotations").is_dir() and (out / "report" / "contact_sheet.jpg").is_file()
    finally:
        for o in made:
            bpy.data.objects.remove(o)
        blender_addon.unregister()


def test_a_project_rigged_by_scant_rig_is_rendered_from_its_automatic_rig(tmp_path):
    """A project folder whose model `scant rig` rigged (model/specimen.blend) is rendered from that rig,
    not the synthetic truth's; the truth's rig only by asking for the true mesh, and a project with
    neither says to run `scant rig`."""
    from scant_core.synthdata.generate import SynthError, model_files

    p = tmp_path / "p"
    (p / "model").mkdir(parents=True)
    (p / "ground_truth").mkdir()
    with pytest.raises(SynthError, match=r"run `scant rig"):
        model_files(p, "model")
    (p / "ground_truth" / "specimen.json").write_text("{}")
    (p / "ground_truth" / "specimen.ply").write_text("ply")
    assert model_files(p, "model") == [p / "ground_truth" / "specimen.json", p / "ground_truth" / "specimen.ply"]
    (p / "model" / "specimen.blend").write_bytes(b"BLENDER")
    assert model_files(p, "model") == [p / "model" / "specimen.blend"]
    assert p / "model" / "specimen.blend" not in model_files(p, "truth")
