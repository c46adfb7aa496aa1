"""The add-on's post-processing geometry on plain arrays (scant_core.postprocess), without Blender:
Taubin smoothing, plane fits, the wing plane's rays and plane."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from scant_core.config import ScanConfig
from scant_core.geometry import PinholeCamera, gimbal_camera
from scant_core.postprocess import wing
from scant_core.postprocess.measure import fit_plane, plane_fit
from scant_core.postprocess.smooth import taubin_smooth

ROOT = Path(__file__).resolve().parents[1]


def test_the_array_geometry_needs_no_blender():
    script = ("import json, sys\nimport scant_core.postprocess.smooth, scant_core.postprocess.wing, "
              "scant_core.postprocess.measure\nprint(json.dumps([m for m in ('bpy', 'bmesh', 'mathutils') "
              "if m in sys.modules]))")
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert run.returncode == 0, run.stderr[-2000:]
    assert json.loads(run.stdout.strip().splitlines()[-1]) == []


def noisy_sphere(seed=0, radius=5.0, noise=0.02):
    s = trimesh.creation.icosphere(subdivisions=4, radius=radius)
    rng = np.random.default_rng(seed)
    return s.vertices * (1 + noise * rng.standard_normal((len(s.vertices), 1))), s.faces, s.edges_unique


def laplacian(v, edges, iterations, factor):
    """Plain umbrella smoothing, the shrinking step alone: what Taubin's inflating step answers."""
    v = v.copy()
    nbrs = [[] for _ in v]
    for a, b in edges:
        nbrs[a].append(b)
        nbrs[b].append(a)
    for _ in range(iterations):
        v = v + factor * (np.array([v[n].mean(axis=0) for n in nbrs]) - v)
    return v


def test_taubin_smoothing_removes_noise_and_keeps_the_volume():
    v, f, e = noisy_sphere()
    vol0 = trimesh.Trimesh(v, f).volume
    rough0 = np.std(np.linalg.norm(v, axis=1))
    out = taubin_smooth(v, e, np.arange(len(v)), iterations=10, factor=0.5)
    assert out.shape == v.shape and out.dtype == v.dtype
    assert np.std(np.linalg.norm(out, axis=1)) < 0.5 * rough0  # the noise goes
    assert abs(trimesh.Trimesh(out, f).volume / vol0 - 1) < 0.01  # the volume stays
    # The same number of shrinking steps alone loses several times as much volume.
    shrunk = trimesh.Trimesh(laplacian(v, e, 10, 0.5), f).volume
    assert 1 - shrunk / vol0 > 5 * abs(trimesh.Trimesh(out, f).volume / vol0 - 1)


def test_taubin_smoothing_moves_only_the_movable_vertices_and_not_its_input():
    v, f, e = noisy_sphere(seed=1)
    v32 = v.astype(np.float32)  # as Blender hands them over
    before = v32.copy()
    movable = np.flatnonzero(v[:, 2] > 2.0)
    out = taubin_smooth(v32, e, movable, iterations=5, factor=0.5)
    assert np.array_equal(v32, before)
    assert out.dtype == np.float32
    moved = np.linalg.norm(out - v32, axis=1) > 1e-9
    assert moved[movable].mean() > 0.9 and moved.sum() == moved[movable].sum()
    # A flat grid is a fixed point: smoothing moves nothing on a plane, however many steps.
    g = trimesh.creation.box().subdivide().subdivide()
    flat = g.vertices.copy()
    top = np.flatnonzero((np.abs(flat[:, 2] - 0.5) < 1e-9) & (np.abs(flat[:, :2]).max(axis=1) < 0.5 - 1e-9))
    assert len(top)
    assert np.allclose(taubin_smooth(flat, g.edges_unique, top, 20, 0.5)[top, 2], 0.5, atol=1e-12)


def points_on_plane(normal, point, n=400, noise=0.0, seed=0, size=3.0):
    normal = np.asarray(normal, float) / np.linalg.norm(normal)
    u = np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    w = np.cross(normal, u)
    rng = np.random.default_rng(seed)
    ab = rng.uniform(-size, size, (n, 2))
    return point + ab[:, :1] * u + ab[:, 1:] * w + noise * rng.standard_normal((n, 1)) * normal


def test_one_plane_fit_oriented_upwards_or_towards_a_point():
    true_n = np.array([0.2, -0.3, -1.0]) / np.linalg.norm([0.2, -0.3, -1.0])
    pts = points_on_plane(true_n, np.array([1.0, 2.0, 3.0]), noise=0.01)
    c, n = fit_plane(pts)
    assert np.allclose(c, pts.mean(axis=0))
    assert abs(abs(n @ true_n) - 1) < 1e-4 and n[2] > 0  # +Z where it can
    normal, d, rms = plane_fit(pts)
    assert np.array_equal(normal, n) and d == pytest.approx(n @ c) and rms == pytest.approx(0.01, rel=0.15)
    below = c - 10 * true_n * np.sign(true_n[2])  # a point under the plane: the normal turns to it
    _, n_down = fit_plane(pts, facing=below)
    assert np.array_equal(n_down, -n) and n_down @ (below - c) > 0


def test_a_view_facing_wing_plane_on_a_known_camera():
    # Looking along +Z from z = -50: the plane at the surface seen (z = 0) faces the camera.
    K = np.array([[1000.0, 0, 320], [0, 1000.0, 240], [0, 0, 1]])
    cam = PinholeCamera(K=K, R=np.eye(3), t=np.array([0.0, 0.0, 50.0]), width=640, height=480)
    seen = points_on_plane([0, 0, 1], np.zeros(3), n=50, size=1.0)
    depth, point, normal = wing.place_plane(cam, seen, "view")
    assert depth == pytest.approx(50.0) and np.allclose(point, 0) and np.array_equal(normal, [0, 0, -1])
    assert wing.place_plane(cam, seen[:2], "view")[0] == 50.0  # too little seen: the focus plane
    crop, grid = (270, 190, 370, 290), 4  # 100 x 100 pixels around the principal point
    rays = wing.grid_rays(cam, crop, grid)
    assert rays.shape == ((grid + 1) ** 2, 3) and np.allclose(np.linalg.norm(rays, axis=1), 1)
    assert not wing.seen_edge_on(rays, normal)
    verts = wing.intersect_plane(cam.center, rays, point, normal)
    assert np.allclose(verts[:, 2], 0)
    # 100 pixels at 1000 px focal length and 50 mm: 5 mm; the middle vertex is on the optical axis.
    assert np.allclose(verts[0], [-2.5, -2.5, 0]) and np.allclose(verts[-1], [2.5, 2.5, 0])
    assert np.allclose(verts[(grid + 1) ** 2 // 2], [0, 0, 0])
    uv, z = cam.project(verts)  # seen from the camera, the grid spans the crop exactly
    us, vs = wing.grid_pixels(crop, grid)
    assert np.allclose(uv, np.array([(u, v) for v in vs for u in us])) and np.allclose(z, 50)
    uvs = wing.grid_uvs(crop, grid)
    assert uvs[0] == (0.0, 1.0) and uvs[-1] == (1.0, 0.0)  # image row 0 is the texture's top
    quads = wing.grid_quads(grid)
    assert len(quads) == grid * grid and quads[0] == (0, 1, grid + 2, grid + 1)
    assert sorted({i for q in quads for i in q}) == list(range((grid + 1) ** 2))


def test_a_fitted_wing_plane_through_a_gimbal_camera_lies_in_the_surface_seen():
    cfg = ScanConfig()
    cam = gimbal_camera(cfg, 30.0, 120.0, -50.0)
    true_n = cam.R[2] * -1 + 0.4 * cam.R[0]  # tilted 22 degrees from facing the camera
    true_n /= np.linalg.norm(true_n)
    p0 = cam.center + 0.9 * cam.t[2] * cam.R[2]
    seen = points_on_plane(true_n, p0, size=2.0)
    depth, point, normal = wing.place_plane(cam, seen, "fit")
    assert depth == pytest.approx(float(np.median((seen - cam.center) @ cam.R[2])))
    assert abs(normal @ true_n - 1) < 1e-9  # towards the camera
    cx, cy = int(cam.K[0, 2]), int(cam.K[1, 2])
    crop = (cx - 40, cy - 30, cx + 40, cy + 30)
    rays = wing.grid_rays(cam, crop, 8)
    verts = wing.intersect_plane(cam.center, rays, point, normal)
    assert np.abs((verts - p0) @ true_n).max() < 1e-9  # every vertex on the true plane
    uv, _ = cam.project(verts)
    us, vs = wing.grid_pixels(crop, 8)
    assert np.allclose(uv, np.array([(u, v) for v in vs for u in us]), atol=1e-6)
    # Turned to 85 degrees from the camera, the same plane is seen edge-on.
    grazing = np.cos(np.radians(85)) * -cam.R[2] + np.sin(np.radians(85)) * cam.R[0]
    assert wing.seen_edge_on(rays, grazing) and not wing.seen_edge_on(rays, true_n)
    with pytest.raises(ValueError, match="orientation 'sideways'"):
        wing.place_plane(cam, seen, "sideways")


def test_visible_points_and_the_vertices_behind_a_wing():
    K = np.array([[1000.0, 0, 320], [0, 1000.0, 240], [0, 0, 1]])
    cam = PinholeCamera(K=K, R=np.eye(3), t=np.array([0.0, 0.0, 50.0]), width=640, height=480)
    # A square at z = 0 in front of a square at z = 5: only the front one is seen.
    sq = np.array([[-10, -10, 0], [10, -10, 0], [10, 10, 0], [-10, 10, 0]], float)
    verts = np.vstack([sq, sq + [0, 0, 5]])
    faces = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    crop = (300, 220, 340, 260)
    region = np.zeros((40, 40), bool)
    region[5:25, 10:30] = True
    seen = wing.visible_points(cam, region, crop, verts, faces)
    assert len(seen) == region.sum() and np.allclose(seen[:, 2], 0)
    uv, _ = cam.project(seen)  # each hit is where a wing pixel's centre looks
    assert region[np.floor(uv[:, 1]).astype(int) - crop[1], np.floor(uv[:, 0]).astype(int) - crop[0]].all()
    assert len(wing.visible_points(cam, region, crop, verts, faces, max_rays=50)) == 50
    # Vertices behind the wing's pixels near its plane go; those off the wing or off the plane stay.
    depth, point, normal = wing.place_plane(cam, seen, "view")
    ys, xs = np.mgrid[0:40, 0:40]
    pix = np.c_[xs.ravel() + crop[0] + 0.5, ys.ravel() + crop[1] + 0.5]
    on_plane = np.c_[(pix - K[:2, 2]) / 1000.0 * 50.0, np.zeros(len(pix))]
    world = np.vstack([on_plane, on_plane + [0, 0, 3.0]])
    doomed = wing.vertices_behind(world, cam, region, crop, point, normal)
    assert np.array_equal(doomed, np.flatnonzero(region.ravel()))
