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


# Camera shake on the second sample, so that the same-bytes check covers motion blur too.
BLUR = {"motion_blur": {"shift_mm": 0.4, "angle_deg": 30.0}}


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
    result = generate([model], _options(out, overrides={"s000001": BLUR, "s000002": OCCLUSION}, keep_blend=("s000000",),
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


def test_keypoints_are_the_posed_bones_projected_by_blenders_camera(run):
    """Every labelled keypoint within 0.5 px of its bone's head (or leaf tail) in the posed rig read
    back from the saved scene and projected by Blender's own camera; the 3D keypoint is that point."""
    model, out, _ = run
    rec = _records(out)["s000000"]
    meta = next((out / "models").glob("*-*[0-9a-f].json"))
    read = subprocess.run([sys.executable, "-c", READBACK, str(out / "samples" / "s000000.blend"), str(meta)],
                          capture_output=True, text=True, timeout=120)
    assert read.returncode == 0, read.stderr[-2000:]
    blender = json.loads(read.stdout.strip().splitlines()[-1])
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
    _, out, _ = run
    rec = _records(out)["s000002"]
    assert rec["params"]["camera"]["azimuth_deg"] == 0.0  # the constructed scene was used
    import cv2

    ids = cv2.imread(str(out / "samples" / rec["ids"]), cv2.IMREAD_UNCHANGED)
    names = rec["keypoint_names"]
    behind, front = rec["instances"][0], rec["instances"][1]
    k = names.index("thorax")
    x, y = behind["keypoints"][k]
    assert behind["visibility"][k] == 1  # in the frame, hidden
    assert ids[int(y), int(x)] == front["id"]  # and the renderer shows the front individual there
    assert front["visibility"][k] == 2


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
    for mode in ("random", "symmetric", "gait"):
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
    rig = {"length_mm": L, "bones": bones}
    assert draw_sample(5, rig) == draw_sample(5, rig) != draw_sample(6, rig)
    kp = rig_keypoints(bones)
    names = [k["name"] for k in kp["keypoints"]]
    assert "abdomen" not in names and "thorax" in names  # the abdomen starts at the thorax's head
    assert "leg_front_left_tarsus_tip" in names and len(names) == len(set(names))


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
        assert bpy.ops.scant.synth_data(out=str(out), n=1, size=64, samples=1, wait=True) == {"FINISHED"}
        rec = json.loads((out / "samples" / "s000000.json").read_text())
        assert rec["keypoint_names"] == ["thorax", "leg_left_femur", "leg_left_femur_tip"]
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
