"""The knee of an automatic rig where the reconstruction webs femur and tibia together (issue 20,
item 1): ``knee_along_tibia`` on a voxel leg built here (no Blender, under a second)."""

import numpy as np

from scant_core.postprocess.autorig_voxels import knee_along_tibia, tube_owner

PITCH = 0.1
BASE, KNEE, ANKLE, TIP = (np.array(p, float) for p in ([0, 0, 0], [4, 0, 4], [8, 0, 0], [10, 0, -0.5]))
RADIUS = 0.3


def _leg_solid(web_below_z: float, gap_at: float | None = None):
    """A voxel leg (femur, tibia, tarsus tubes of RADIUS) in a grid of PITCH, with the angle between
    femur and tibia filled below ``web_below_z`` by a web as thick as the leg (what a reconstruction
    does where no camera saw between them), and optionally a cut across the tibia ``gap_at`` of the
    way from the ankle to the knee (a gap in the model)."""
    lo = np.array([-1.0, -1.0, -1.5])
    shape = (121, 21, 71)
    origin = lo
    ijk = np.indices(shape).reshape(3, -1).T
    pts = origin + ijk * PITCH
    heads, tails = np.array([BASE, KNEE, ANKLE]), np.array([KNEE, ANKLE, TIP])
    solid = tube_owner(pts, heads, tails, np.full(3, RADIUS)) >= 0
    x, y, z = pts.T
    web = (np.abs(y) <= RADIUS) & (z >= 0) & (z <= web_below_z) & (z <= x) & (z <= 8 - x)
    solid |= web
    if gap_at is not None:
        u = (KNEE - ANKLE) / np.linalg.norm(KNEE - ANKLE)
        s = (pts - ANKLE) @ u
        at = gap_at * np.linalg.norm(KNEE - ANKLE)
        solid &= ~((np.abs(s - at) < 2.5 * PITCH) & (x > 4.5))
    return solid.reshape(shape), origin


def _webbed_centre_line():
    """The centre line a shortest path takes through the web: up the femur to z = 2, straight across
    the web to the tibia, down the tibia and along the tarsus; cut where the rig's fit would cut it,
    mid-web and at the ankle."""
    def line(a, b):
        n = max(2, int(np.linalg.norm(b - a) / PITCH))
        return a + np.linspace(0, 1, n, endpoint=False)[:, None] * (b - a)

    on_femur, on_tibia, mid = np.array([2.0, 0, 2]), np.array([6.0, 0, 2]), np.array([4.0, 0, 2])
    pieces = [line(BASE, on_femur), line(on_femur, mid), line(mid, on_tibia), line(on_tibia, ANKLE),
              line(ANKLE, TIP), TIP[None]]
    path = np.vstack(pieces)
    cuts = [0, sum(map(len, pieces[:2])), sum(map(len, pieces[:4])), len(path) - 1]
    return path, np.full(len(path), RADIUS), cuts


def test_the_knee_is_where_the_tibias_line_leaves_the_model_not_where_the_web_cut_it():
    solid, origin = _leg_solid(web_below_z=2.5)
    path, radius, cuts = _webbed_centre_line()
    traced = path[cuts[1]]
    assert np.linalg.norm(traced - KNEE) > 1.9  # the centre line crossed the web 2 mm below the knee
    knee = knee_along_tibia(path, radius, cuts, solid, origin, PITCH)
    assert np.linalg.norm(knee - KNEE) < 2 * PITCH


def test_a_gap_along_the_tibia_keeps_the_traced_knee():
    # The model broken across the tibia beyond the traced knee: the line leaves the model there,
    # short of the traced knee, so nothing says where the knee is and the traced one stays.
    solid, origin = _leg_solid(web_below_z=2.5, gap_at=0.7)
    path, radius, cuts = _webbed_centre_line()
    knee = knee_along_tibia(path, radius, cuts, solid, origin, PITCH)
    assert np.array_equal(knee, path[cuts[1]])


def test_the_evaluations_check_leaves_out_faces_far_from_the_true_surface():
    """``rig_scores(near_truth_mm=...)``: a fin of the model 0.4 mm and more off the truth, which the rig gave
    to the thorax and the nearest true surface to the abdomen, counts as scant evaluate counts it, and
    in no part within 0.2 mm."""
    import trimesh

    from scant_core.evaluate_rig import rig_scores

    thorax = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
    abdomen = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
    abdomen.apply_translation((-3.0, 0.0, 0.0))  # apart: no face with two nearest parts
    truth = trimesh.util.concatenate([thorax, abdomen])
    labels = np.repeat([0, 1], [len(thorax.faces), len(abdomen.faces)])
    fin = trimesh.creation.box(extents=(1.0, 0.1, 1.0))
    fin.apply_translation((-3.0, 0.0, 1.9))  # 0.4 mm and more above the abdomen
    model = trimesh.util.concatenate([truth, fin])
    face_part = np.concatenate([labels, np.zeros(len(fin.faces), int)])  # the fin given to the thorax
    rig = {"part_names": ["thorax", "abdomen"], "face_part": face_part.tolist(), "bones": [],
           "parts": [{"part": "thorax", "bone": "thorax"}, {"part": "abdomen", "bone": "abdomen"}]}
    args = (model.vertices, model.faces, truth.vertices, truth.faces, labels, ["thorax", "abdomen"], None, 4.0)
    counted = rig_scores(rig, *args)["parts"]
    assert counted["thorax"]["iou"] < 0.95 and counted["abdomen"]["iou"] < 0.95  # the fin: one too many, one too few
    near = rig_scores(rig, *args, near_truth_mm=0.2)["parts"]
    assert near["thorax"]["iou"] == 1.0 and near["abdomen"]["iou"] == 1.0
