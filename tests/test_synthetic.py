"""The synthetic scanner against its own physics: focus, silhouettes, magnification, blur, sensor."""

import cv2
import numpy as np
import pytest
import trimesh

from scant_core.config import ScanConfig
from scant_core.geometry import gimbal_camera
from scant_core.synthetic import Material, Specimen, SyntheticCamera, make_arthropod, make_gauge_blocks
from scant_core.synthetic.specimen import _slab


@pytest.fixture(scope="module")
def config():
    return ScanConfig()


@pytest.fixture(scope="module")
def camera(config):
    return SyntheticCamera(config)


def thin_lens_sigma_px(cfg: ScanConfig, depth_mm: float) -> float:
    """Independent thin-lens arithmetic: blur disk diameter / 4, in pixels."""
    f, n, u = cfg.camera.focal_length_mm, cfg.camera.aperture_f, cfg.camera.focus_distance_mm
    v = 1.0 / (1.0 / f - 1.0 / u)
    v_s = 1.0 / (1.0 / f - 1.0 / depth_mm)
    c_mm = (f / n) * abs(v - v_s) / v_s
    return c_mm / (cfg.camera.sensor_width_mm / cfg.camera.width_px) / 4.0


@pytest.mark.parametrize("view", [(20.0, 60.0), (-30.0, 200.0)])
def test_slice_focused_nearest_a_point_is_sharpest_there(config, camera, view):
    x, y = view
    zs = config.slices()
    rng = np.random.default_rng(1)
    grey = []
    for z in zs:
        img = camera.capture(x, y, z, rng).image.astype(np.float32)
        grey.append(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY))
    ref = camera.all_in_focus(x, y, zs[len(zs) // 2]).trace
    cam0 = ref.camera
    # Surface points away from silhouettes and depth steps, on a coarse grid.
    inner = cv2.erode(ref.mask.astype(np.uint8), np.ones((25, 25), np.uint8)).astype(bool)
    d = np.nan_to_num(ref.depth, nan=1e4)
    smooth = (cv2.dilate(d, np.ones((21, 21))) - cv2.erode(d, np.ones((21, 21)))) < 0.6
    rows, cols = np.nonzero(inner & smooth)
    pick = (rows % 12 == 0) & (cols % 12 == 0)
    rows, cols = rows[pick], cols[pick]
    depth = ref.depth[rows, cols]
    K = cam0.K
    pc = np.stack([(cols + 0.5 - K[0, 2]) / K[0, 0] * depth, (rows + 0.5 - K[1, 2]) / K[1, 1] * depth, depth], 1)
    world = (pc - cam0.t) @ cam0.R  # camera -> world
    u_f = config.camera.focus_distance_mm
    focus_err = np.empty((len(world), len(zs)))
    score = np.empty_like(focus_err)
    lap = [np.abs(cv2.Laplacian(g, cv2.CV_32F, ksize=3)) for g in grey]
    for k, z in enumerate(zs):
        cam = gimbal_camera(config, x, y, z)
        uv, zc = cam.project(world)
        focus_err[:, k] = np.abs(zc - u_f)
        for i, (u, v) in enumerate(uv):
            c, r = int(u), int(v)
            win = cv2.Laplacian(grey[k][r - 7:r + 8, c - 7:c + 8], cv2.CV_32F, ksize=3)
            score[i, k] = win.var()
    nearest = focus_err.argmin(1)
    srt = np.sort(focus_err, 1)
    clear = srt[:, 0] < 0.45 * srt[:, 1]  # the nearest slice is clearly the nearest
    assert clear.sum() >= 30, f"too few usable surface points ({clear.sum()})"
    agree = (score.argmax(1) == nearest)[clear]
    assert agree.mean() >= 0.9, f"sharpest slice matched the focus-nearest slice at {agree.mean():.0%} of points"


def rasterised_silhouette(mesh_v, mesh_f, cam):
    """Silhouette by filling every projected triangle: independent of ray casting."""
    uv, z = cam.project(mesh_v)
    assert (z > 0).all()
    img = np.zeros((cam.height, cam.width), np.uint8)
    shift = 4
    pts = np.round((uv - 0.5) * (1 << shift)).astype(np.int32)  # pixel centres at +0.5
    for tri in mesh_f:
        cv2.fillConvexPoly(img, pts[tri], 1, lineType=cv2.LINE_8, shift=shift)
    return img.astype(bool)


@pytest.mark.parametrize("view", [(0.0, 0.0), (30.0, 135.0), (-30.0, 270.0)])
def test_ground_truth_mask_equals_rendered_silhouette(config, camera, view):
    x, y = view
    z = config.slices()[5]
    gt = camera.all_in_focus(x, y, z)
    sil = rasterised_silhouette(camera.specimen.vertices, camera.specimen.faces, gt.trace.camera)
    mask = gt.trace.mask
    # The written image shows the specimen exactly where the mask says (dome elsewhere).
    bg = camera.expose(camera._background.copy(), None)
    differs = np.any(gt.image != bg, axis=2)
    assert np.array_equal(differs & ~mask, np.zeros_like(mask))
    inter, union = (mask & sil).sum(), (mask | sil).sum()
    assert inter / union > 0.93, f"IoU {inter / union:.3f}"
    # Disagreements are confined to the silhouette's 1-pixel boundary.
    s8 = sil.astype(np.uint8)
    k = np.ones((3, 3), np.uint8)
    boundary = cv2.dilate(s8, k).astype(bool) & ~cv2.erode(s8, k).astype(bool)
    stray = (mask ^ sil) & ~boundary
    assert stray.sum() <= 0.002 * union, f"{stray.sum()} mask pixels disagree away from the boundary"
    # The written ground-truth silhouette counts partly covered pixels: it holds the
    # pixel-centre silhouette and stays within one pixel of the rasterised one.
    cov, cov_depth, _ = camera.coverage(gt.trace.camera, samples=2)
    assert (mask & ~cov).sum() <= 0.001 * mask.sum()
    assert not (cov & ~cv2.dilate(s8, k).astype(bool)).any()
    assert np.array_equal(cov, np.isfinite(cov_depth))
    # What the scan writes, from the render's rays (ground_truth/silhouettes, ground_truth/masks): the
    # same silhouette, and the half-coverage mask inside it, within a pixel of the rasterised outline.
    truth = camera.ground_truth(gt.trace)
    assert not (cov & ~truth.silhouette).any() and (truth.silhouette & ~cov).sum() <= 2
    assert not (truth.mask & ~truth.silhouette).any()
    assert ((truth.mask ^ sil) & ~boundary).sum() <= 0.002 * union
    both = mask & cov
    # Nearest depth within the pixel: close to the pixel-centre depth on smooth surfaces.
    assert np.median(np.abs(cov_depth[both] - gt.trace.depth[both])) < 0.05


def disk_target(radius_mm=5.0):
    """A flat disk through the rotation centre, facing the camera at X=0, Y=0."""
    t = np.linspace(0, 2 * np.pi, 256, endpoint=False)
    slab = _slab(np.c_[radius_mm * np.cos(t), radius_mm * np.sin(t)], 0.02)
    slab.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    v, f = np.asarray(slab.vertices), np.asarray(slab.faces)
    return Specimen(v, f, np.zeros(len(f), np.int32), ["target"], [Material((0.1, 0.1, 0.1), contrast=0.0, micro=0.0, smooth=False)])


def test_magnification_grows_with_z_as_thin_lens_says(config):
    sc = SyntheticCamera(config, disk_target(5.0))
    f, u = config.camera.focal_length_mm, config.camera.focus_distance_mm
    v = f * u / (u - f)
    px = config.camera.sensor_width_mm / config.camera.width_px
    measured, predicted = [], []
    for z in config.slices():
        tr = sc.trace(sc.camera(0.0, 0.0, z))
        measured.append(np.sqrt(tr.alpha.sum() / np.pi))
        distance = config.hardware.geometry.pupil_distance.at_z0_mm + config.hardware.geometry.pupil_distance.per_z_mm * z
        predicted.append(5.0 * v / distance / px)
    measured, predicted = np.array(measured), np.array(predicted)
    assert np.all(np.diff(measured) > 0), "magnification must grow with Z on this geometry"
    np.testing.assert_allclose(measured, predicted, rtol=0.005)


@pytest.mark.parametrize("defocus_mm", [2.0, 5.0, 9.0])
def test_edge_blur_matches_circle_of_confusion(defocus_mm):
    cfg = ScanConfig()
    cfg.camera.gamma = 1.0
    sc = SyntheticCamera(cfg, disk_target(6.0))
    # Put the target defocus_mm behind the focus plane: camera distance = u_f + defocus.
    z = (cfg.camera.focus_distance_mm + defocus_mm - cfg.hardware.geometry.pupil_distance.at_z0_mm) / \
        cfg.hardware.geometry.pupil_distance.per_z_mm
    lin = sc.defocus(sc.trace(sc.camera(0.0, 0.0, z)))[..., 1]  # linear, before the sensor
    row = lin[cfg.camera.height_px // 2, cfg.camera.width_px // 2:].astype(np.float64)
    lo, hi = row[:20].mean(), row[-20:].mean()  # disk inside, dome outside
    t = (row - lo) / (hi - lo)
    i10 = np.argmax(t > 0.1)
    i90 = np.argmax(t > 0.9)
    sigma = (i90 - i10) / 2.563
    expect = thin_lens_sigma_px(cfg, cfg.camera.focus_distance_mm + defocus_mm)
    assert sigma == pytest.approx(expect, rel=0.2, abs=0.4)


def test_sensor_is_linear_clips_and_has_shot_noise():
    cfg = ScanConfig()
    cfg.camera.gamma = 1.0
    cfg.camera.width_px, cfg.camera.height_px = 320, 240
    sc = SyntheticCamera(cfg)
    z = cfg.slices()[5]
    a = sc.all_in_focus(0, 0, z).image.astype(float)
    cfg.camera.exposure_us *= 2
    b = sc.all_in_focus(0, 0, z).image.astype(float)
    ok = (b < 250) & (a > 10)
    np.testing.assert_allclose(b[ok], 2 * a[ok], atol=1.01)
    cfg.camera.exposure_us *= 10
    assert sc.all_in_focus(0, 0, z).image.max() == 255  # clipped, not wrapped
    cfg.camera.exposure_us /= 20
    cfg.camera.bit_depth = 16
    rng = np.random.default_rng(0)
    n1 = sc.capture(0, 0, z, rng).image.astype(float)
    n2 = sc.capture(0, 0, z, rng).image.astype(float)
    patch = (slice(5, 40), slice(5, 40))  # dome corner: uniform, no specimen
    mean = n1[patch].mean() / 65535
    std = (n1[patch] - n2[patch]).std() / np.sqrt(2) / 65535
    e = mean * cfg.simulation.full_well_e
    expect = np.sqrt(e + cfg.simulation.read_noise_e**2) / cfg.simulation.full_well_e
    assert std == pytest.approx(expect, rel=0.15)


def test_specimen_segments_and_seeds():
    a, b, c = make_arthropod(seed=0), make_arthropod(seed=0), make_arthropod(seed=1)
    assert np.array_equal(a.vertices, b.vertices)
    assert not np.array_equal(a.vertices.shape, c.vertices.shape) or not np.allclose(a.vertices, c.vertices)
    assert len(a.labels) == len(a.faces) and a.labels.min() >= 0
    names = set(a.label_names)
    assert {"head", "thorax", "abdomen", "pin", "antenna_left_scape", "antenna_right_flagellum", "wing_left"} <= names
    legs = [n for n in names if n.startswith("leg_")]
    assert len(legs) == 18 and {n.rsplit("_", 1)[1] for n in legs} == {"femur", "tibia", "tarsus"}
    every = set(np.unique(a.labels))
    assert every == set(range(len(a.label_names)))
    nowings = make_arthropod(wings=False)
    assert not any(n.startswith("wing") for n in nowings.label_names)
    # Each wing on its own side (left is +Y), spread outwards, and the two apart: they once crossed
    # over each other and met on the midline, so "wing_left" lay on the right.
    for seed in (0, 1, 5):
        sp = make_arthropod(seed=seed)
        y = {w: sp.vertices[np.unique(sp.faces[sp.labels == sp.label_of(w)])][:, 1] for w in ("wing_left", "wing_right")}
        assert y["wing_left"].min() > 0 and y["wing_right"].max() < 0, seed
        assert y["wing_left"].max() > 1.5 * sp.vertices[np.unique(sp.faces[sp.labels == sp.label_of("abdomen")])][:, 1].max()
    # Size: head to abdomen tip is the requested length (within the seed's jitter).
    body = np.isin(a.labels, [a.label_of(n) for n in ("head", "thorax", "abdomen")])
    xs = a.vertices[np.unique(a.faces[body])][:, 0]
    assert xs.max() - xs.min() == pytest.approx(20.0, rel=0.12)


def test_tarsi_are_one_to_two_pixels_wide(config, camera):
    """The thinnest legs project to 1..2 px at the default resolution."""
    sp = camera.specimen
    leg = sp.label_of("leg_front_left_tarsus")
    verts = np.unique(sp.faces[sp.labels == leg])
    v = sp.vertices[verts]
    # The tarsus tip is the leg vertex farthest from the body axis; its ring of
    # neighbours gives the tube diameter there.
    far = v[np.argsort(-np.linalg.norm(v[:, 1:], axis=1))[:9]]
    diam = np.max(np.linalg.norm(far[:, None] - far[None], axis=2))
    px_per_mm = config.camera.image_distance_mm / config.camera.focus_distance_mm / config.camera.pixel_mm
    assert 1.0 <= diam * px_per_mm <= 2.2


def test_segment_labels_follow_the_joints():
    """Every leg and antenna segment lies along the line between its two joints (rigging truth)."""
    sp = make_arthropod(seed=3)
    joints = sp.info["joints"]
    chains = {leg: ("base", "knee", "ankle", "tip") for leg in joints if leg.startswith("leg_")}
    chains |= {a: ("base", "elbow", "tip") for a in joints if a.startswith("antenna_")}
    segments = {"leg": ("femur", "tibia", "tarsus"), "antenna": ("scape", "flagellum")}
    for part, chain in chains.items():
        for k, seg in enumerate(segments[part.split("_")[0]]):
            a, b = np.array(joints[part][chain[k]]), np.array(joints[part][chain[k + 1]])
            v = sp.vertices[np.unique(sp.faces[sp.labels == sp.label_of(f"{part}_{seg}")])]
            t = np.clip((v - a) @ (b - a) / np.dot(b - a, b - a), 0, 1)
            dist = np.linalg.norm(v - (a + t[:, None] * (b - a)), axis=1)
            assert dist.max() < 0.45, f"{part}_{seg} strays {dist.max():.2f} mm from its joints"
            assert t.max() - t.min() > 0.9, f"{part}_{seg} does not span its joints"


def test_gauge_block_steps():
    g = make_gauge_blocks()
    tops = []
    for i in range(4):
        vid = np.unique(g.faces[g.labels == g.label_of(f"tread_{i}")])
        z = g.vertices[vid, 2]
        assert np.ptp(z) < 1e-9
        tops.append(z[0])
    np.testing.assert_allclose(np.diff(tops), [0.5, 0.1, 0.05], atol=1e-9)
    assert "reference_block" in g.label_names
    sc = SyntheticCamera(ScanConfig(), g)
    tr = sc.trace(sc.camera(20.0, 30.0, -50.0))
    assert tr.mask.sum() > 1000 and set(np.unique(tr.label[tr.mask])) >= {g.label_of("tread_3")}
