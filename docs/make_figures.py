"""Make the pictures in docs/ from the project's own synthetic scanner.

    .venv/bin/python docs/make_figures.py                    # all but the carving figure's long run
    .venv/bin/python docs/make_figures.py carving /tmp/r72   # a processed scan with cameras
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from scant_core.config import ScanConfig  # noqa: E402
from scant_core.synthetic import SyntheticCamera  # noqa: E402
from scant_core.geometry import reference_slice  # noqa: E402

OUT = Path(__file__).resolve().parent / "img"


def demo_config() -> ScanConfig:
    """The demo's camera settings at the default 1024 x 768."""
    from scant_core.synthetic.demo import demo_config as scan_demo_config

    return scan_demo_config(quick=False, seed=0, scene="arthropod")


def label(img: np.ndarray, text: str) -> np.ndarray:
    img = img.copy()
    cv2.rectangle(img, (0, 0), (img.shape[1], 26), (255, 255, 255), -1)
    cv2.putText(img, text, (6, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def synthetic_stack_figure() -> Path:
    cfg = demo_config()
    sc = SyntheticCamera(cfg)
    x, y = 20.0, 60.0
    zs = cfg.slices()
    rng = np.random.default_rng(0)
    picks = [zs[1], zs[4], zs[7], zs[10]]
    tiles = []
    for z in picks:
        img = sc.capture(x, y, z, rng).image
        off = cfg.camera.focus_distance_mm - cfg.hardware.geometry.pupil_distance.at(z)
        tiles.append(label(img, f"raw slice z = {z:+.1f} mm (focus {off:+.1f} mm from centre)"))
    z_ref = reference_slice(cfg)
    gt = sc.all_in_focus(x, y, z_ref)
    mask, depth, _ = sc.coverage(gt.trace.camera, samples=2)
    d = np.where(mask, depth, np.nan)
    lo, hi = np.nanpercentile(d, [1, 99])
    dn = np.nan_to_num((d - lo) / (hi - lo), nan=1.0)
    depth_img = cv2.applyColorMap((np.clip(dn, 0, 1) * 255).astype(np.uint8), cv2.COLORMAP_VIRIDIS)[:, :, ::-1]
    depth_img[~mask] = 255
    mask_img = np.repeat((mask * 255).astype(np.uint8)[:, :, None], 3, axis=2)
    tiles += [label(gt.image, "ground truth: all in focus"), label(mask_img, "ground truth: mask"),
              label(depth_img, f"ground truth: depth {lo:.0f}..{hi:.0f} mm (near = dark)")]
    blank = np.full_like(tiles[0], 255)
    tiles.append(blank)
    rows = [np.hstack(tiles[i:i + 4]) for i in (0, 4)]
    fig = np.vstack(rows)
    fig = cv2.resize(fig, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
    path = OUT / "synthetic-stack.jpg"
    cv2.imwrite(str(path), fig[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 88])
    return path


def depth_of_field_figure() -> Path:
    """One detail crop across the stack: the in-focus band moves with Z."""
    cfg = demo_config()
    sc = SyntheticCamera(cfg)
    crops = []
    for z in cfg.slices()[::2]:
        img = sc.capture(20.0, 60.0, z, np.random.default_rng(1)).image
        crops.append(label(img[250:500, 380:680], f"z = {z:+.1f} mm"))
    path = OUT / "synthetic-dof-crops.jpg"
    cv2.imwrite(str(path), np.hstack(crops)[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 88])
    return path


def stacking_figure() -> Path:
    """A stack, its depth map, the EDOF next to ground truth, and an occlusion edge next to enfuse's."""
    import shutil
    import subprocess
    import tempfile

    from scant_core.project import write_image
    from scant_core.stacking import focus_stack

    cfg = demo_config()
    sc = SyntheticCamera(cfg)
    x, y = 20.0, 60.0
    zs = cfg.slices()
    rng = np.random.default_rng(0)
    tmp = Path(tempfile.mkdtemp())
    files = [str(write_image(tmp / f"z{z:+08.3f}.tif", sc.capture(x, y, z, rng).image)) for z in zs]
    ref = len(zs) // 2
    res = focus_stack(files)
    gt = sc.all_in_focus(x, y, zs[ref]).image
    enf = None
    if shutil.which("align_image_stack") and shutil.which("enfuse"):
        order = [files[ref]] + [f for i, f in enumerate(files) if i != ref]
        subprocess.run(["align_image_stack", "-m", "-x", "-y", "-c", "100", "-a", str(tmp / "ais_"), *order],
                       check=True, capture_output=True)
        subprocess.run(["enfuse", "--exposure-weight=0", "--saturation-weight=0", "--contrast-weight=1",
                        "--hard-mask", "--contrast-edge-scale=1", "-o", str(tmp / "enfuse.tif"),
                        *sorted(str(p) for p in tmp.glob("ais_*.tif"))], check=True, capture_output=True)
        enf = cv2.imread(str(tmp / "enfuse.tif"), cv2.IMREAD_COLOR)[:, :, ::-1]
    depth = cv2.applyColorMap((res.depth.astype(np.float32) * 255 / max(len(zs) - 1, 1)).astype(np.uint8),
                              cv2.COLORMAP_VIRIDIS)[:, :, ::-1]
    raw = [cv2.imread(files[i])[:, :, ::-1] for i in (1, 4, 7, 10)]
    top = np.hstack([label(r, f"slice {i}") for r, i in zip(raw, (1, 4, 7, 10))])
    bottom = np.hstack([label(depth, "source slice per pixel"), label(res.edof, "scant EDOF"),
                        label(gt, "ground truth"), label(enf if enf is not None else np.full_like(gt, 255),
                                                         "Hugin + enfuse" if enf is not None else "(no enfuse)")])
    fig = cv2.resize(np.vstack([top, bottom]), None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
    path = OUT / "stacking.jpg"
    cv2.imwrite(str(path), fig[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 88])
    # Close-up of an occlusion edge: a leg in front of the abdomen, x3 nearest.
    r0, c0, size = 330, 400, 120
    crops = [label(cv2.resize(im[r0:r0 + size, c0:c0 + size], None, fx=3, fy=3, interpolation=cv2.INTER_NEAREST), t)
             for im, t in ((res.edof, "scant"), (enf if enf is not None else np.full_like(gt, 255), "enfuse"),
                           (gt, "ground truth"))]
    close = OUT / "stacking-edge.jpg"
    cv2.imwrite(str(close), np.hstack(crops)[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90])
    shutil.rmtree(tmp)
    return path


def _errors(mask: np.ndarray, truth: np.ndarray, img: np.ndarray) -> np.ndarray:
    """The image with missed specimen pixels red and extra pixels blue."""
    out = (img.astype(np.float32) * 0.6).astype(np.uint8)
    p, t = mask > 0, truth > 0
    out[t & ~p] = (255, 0, 0)
    out[p & ~t] = (0, 90, 255)
    return out


def masking_figure() -> list[Path]:
    """EDOF, outline probability, mask and cut-out of a stacked view; then the hardest benchmark views."""
    from scant_core.evaluate import mask_scores
    from scant_core.masking import mask_image
    from scant_core.masking.train import random_view
    from scant_core.stacking import focus_stack

    cfg = demo_config()
    sc = SyntheticCamera(cfg)
    x, y = 20.0, 60.0
    rng = np.random.default_rng(0)
    stack = [sc.capture(x, y, z, rng).image for z in cfg.slices()]
    edof = focus_stack(stack).edof
    res = mask_image(edof)
    truth, _, _ = sc.coverage(sc.camera(x, y, reference_slice(cfg)), samples=2)
    edges = cv2.applyColorMap((res.edges * 255).astype(np.uint8), cv2.COLORMAP_INFERNO)[:, :, ::-1]
    edges = cv2.resize(edges, (edof.shape[1], edof.shape[0]), interpolation=cv2.INTER_NEAREST)
    yy, xx = np.indices(edof.shape[:2])
    checker = np.where(((yy // 16 + xx // 16) % 2)[:, :, None] == 0, 235, 200).astype(np.uint8)
    a = (res.mask > 0)[:, :, None]
    cut = np.where(a, edof, checker)
    iou = mask_scores(res.mask, truth.astype(np.uint8) * 255)["iou"]
    tiles = [label(edof, "EDOF (stacked from 11 slices)"), label(edges, "outline: distance above threshold"),
             label(np.repeat(res.mask[:, :, None], 3, axis=2), f"mask (IoU {iou:.3f} vs truth)"),
             label(cut, "RGBA cut-out over a checkerboard")]
    fig = cv2.resize(np.vstack([np.hstack(tiles[:2]), np.hstack(tiles[2:])]), None, fx=0.5, fy=0.5,
                     interpolation=cv2.INTER_AREA)
    main = OUT / "masking.jpg"
    cv2.imwrite(str(main), fig[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 88])

    # Failure cases: the three lowest-IoU views of a benchmark-like set, errors coloured.
    rng = np.random.default_rng(31)
    scored = []
    for i in range(10):
        img, t, labels, names, _ = random_view(rng, i, 31)
        m = mask_image(img).mask
        scored.append((mask_scores(m, t.astype(np.uint8) * 255)["iou"], img, m, t))
    scored.sort(key=lambda s: s[0])
    crops = []
    for iou, img, m, t in scored[:3]:
        ys, xs = np.nonzero(t | (m > 0))
        y0, y1, x0, x1 = max(ys.min() - 10, 0), ys.max() + 10, max(xs.min() - 10, 0), xs.max() + 10
        tile = _errors(m, t, img)[y0:y1, x0:x1]
        tile = cv2.resize(tile, (480, int(480 * tile.shape[0] / tile.shape[1])), interpolation=cv2.INTER_NEAREST)
        crops.append(label(tile[:360] if tile.shape[0] > 360 else np.pad(
            tile, ((0, 360 - tile.shape[0]), (0, 0), (0, 0)), constant_values=255), f"IoU {iou:.3f}"))
    fail = OUT / "masking-failures.jpg"
    cv2.imwrite(str(fail), np.hstack(crops)[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90])
    return [main, fail]


def _virtual_camera(distance: float, width: int, height: int, fov_mm: float, pitch: float = 35.0, yaw: float = 30.0):
    """A camera far from the scene, looking at the rotation centre (for overview pictures)."""
    from scant_core.geometry import R_CAM_FROM_LAB, PinholeCamera, specimen_to_lab

    f = width * distance / fov_mm
    K = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
    return PinholeCamera(K=K, R=R_CAM_FROM_LAB @ specimen_to_lab(pitch, yaw), t=np.array([0, 0, distance]),
                         width=width, height=height)


def reconstruction_figures() -> list[Path]:
    """Hull, refined mesh and textured model next to the truth; camera centres before and after refinement."""
    import tempfile

    import trimesh

    from scant_core.meshio import read_labelled_ply
    from scant_core.poses import CalibrationCorrection, estimate_poses, export_poses, load_cameras_json
    from scant_core.project import read_image
    from scant_core.reconstruct.model import ReconstructOptions, reconstruct_project
    from scant_core.reconstruct.preview import render_mesh
    from scant_core.refine import refine_poses
    from scant_core.synthetic.scan import simulate_scan

    root = Path(tempfile.mkdtemp(prefix="scant-fig-")) / "project"
    simulate_scan(demo_config(), root, gt_workers=2)
    export_poses(root, estimate_poses(root))
    truth_cams = load_cameras_json(root / "ground_truth" / "cameras.json")
    view = "x+030.0_y+045.0"
    cam = truth_cams[view]
    v, f, _, _ = read_labelled_ply(root / "ground_truth" / "specimen.ply")
    tiles = [label(read_image(root / "ground_truth" / "edof" / f"{view}.png"), "ground truth: all in focus"),
             label(render_mesh(v, f, cam), "ground truth mesh")]
    opts = ReconstructOptions.from_config(demo_config())
    opts.photo = opts.carve = None
    reconstruct_project(root, opts)
    hull = trimesh.load(root / "model" / "specimen.ply", process=False, force="mesh")
    tiles.append(label(render_mesh(hull.vertices, hull.faces, cam), "visual hull (cleaned)"))
    reconstruct_project(root)
    ev = __import__("scant_core.evaluate", fromlist=["evaluate_project"]).evaluate_project(root)["mesh"]
    from scant_core.reconstruct.texture import Z_UP_TO_GLTF

    model = trimesh.load(root / "model" / "specimen.glb", force="mesh")
    model.apply_transform(np.linalg.inv(Z_UP_TO_GLTF))  # the GLB is in glTF's Y-up frame; cameras are Z-up
    model.apply_scale(1000.0)  # ... and in metres, glTF's unit; the cameras are in mm
    tiles.append(label(render_mesh(model.vertices, model.faces, cam),
                       f"+ free-space carving, photo-consistency (F {ev['f_score']:.2f} at {ev['tau_mm']:.1f} mm)"))
    tex = np.asarray(model.visual.material.baseColorTexture.convert("RGB"))
    tiles.append(label(render_mesh(model.vertices, model.faces, cam, model.visual.uv, tex), "textured model"))
    other = truth_cams["x-030.0_y+225.0"]
    tiles.append(label(render_mesh(model.vertices, model.faces, other, model.visual.uv, tex),
                       "textured model, from behind and below"))
    fig = cv2.resize(np.vstack([np.hstack(tiles[:3]), np.hstack(tiles[3:])]), None, fx=0.5, fy=0.5,
                     interpolation=cv2.INTER_AREA)
    main = OUT / "reconstruction.jpg"
    cv2.imwrite(str(main), fig[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 88])

    # Camera centres: truth, a perturbed calibration (X +2 deg, distance +2 %), and refined from it.
    prior = CalibrationCorrection(x_offset_deg=2.0, distance_scale=1.02)
    before = estimate_poses(root, prior).cameras()
    after, info = refine_poses(root, prior=prior)
    after = after.cameras()
    vc = _virtual_camera(1200.0, 900, 700, 330.0)
    img = render_mesh(v * 3.0, f, vc)  # the specimen, three times enlarged, for orientation
    for cams, colour, r in ((truth_cams, (0, 0, 0), 7), (before, (220, 40, 40), 4), (after, (30, 160, 60), 3)):
        for c in cams.values():
            uv, _ = vc.project(c.center[None])
            cv2.circle(img, (int(uv[0, 0]), int(uv[0, 1])), r, colour, 1 if colour == (0, 0, 0) else -1, cv2.LINE_AA)
    img = label(img, f"camera centres: truth (rings), X +2 deg & distance +2 % (red), refined (green, "
                     f"{info.reprojection_before_px:.2f} -> {info.reprojection_after_px:.2f} px)")
    cams_fig = OUT / "cameras.jpg"
    cv2.imwrite(str(cams_fig), img[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90])
    return [main, cams_fig]


def selftest_backlash_figure() -> Path:
    """The self-test's focus sweeps from both sides, on a rail without play and with 1.2 mm of it."""
    import tempfile

    from scant_core.hardware.selftest import SelftestOptions, run_selftest
    from scant_core.hardware.simulated import SimulatedScannerRig

    cfg = demo_config()
    cfg.camera.width_px, cfg.camera.height_px = 512, 384
    cfg = ScanConfig.model_validate(cfg.model_dump())
    panels = []
    for play in (0.0, 1.2):
        rig = SimulatedScannerRig(cfg.hardware)
        rig.firmware("z").axis.backlash = play * cfg.hardware.z.microsteps_per_unit
        with tempfile.TemporaryDirectory() as tmp:
            rep = run_selftest(rig.scanner(), rig.camera(cfg), cfg, Path(tmp), SelftestOptions(backlash_points=13))
        check = next(c for c in rep.checks if c.name.startswith("z: backlash"))
        zs, scores = check.values["sweep_mm"], check.values["scores"]
        w, h, m = 520, 300, 40
        img = np.full((h, w, 3), 255, np.uint8)
        lo = min(min(v) for v in scores.values())
        hi = max(max(v) for v in scores.values())

        def px(z, v):
            return (int(m + (z - zs[0]) / (zs[-1] - zs[0]) * (w - 2 * m)),
                    int(h - m - (v - lo) / (hi - lo + 1e-9) * (h - 2 * m - 30)))

        for side, colour in (("from below", (0, 90, 200)), ("from above", (200, 60, 0))):
            pts = np.array([px(z, v) for z, v in zip(zs, scores[side])], np.int32)
            cv2.polylines(img, [pts], False, colour, 2, cv2.LINE_AA)
            c = check.values["peaks_mm"][side]
            cv2.line(img, (px(c, lo)[0], h - m), (px(c, lo)[0], 40), colour, 1, cv2.LINE_AA)
            cv2.putText(img, f"{side}: centre {c:.2f} mm", (m, 52 if side == "from below" else 70),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1, cv2.LINE_AA)
        cv2.line(img, (m, h - m), (w - m, h - m), (0, 0, 0), 1)
        cv2.putText(img, f"Z {zs[0]:.1f} .. {zs[-1]:.1f} mm; focus score (variance of the Laplacian)", (m, h - 14),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
        verdict = "pass" if check.passed else "FAIL"
        panels.append(label(img, f"rail play {play:.1f} mm: measured {abs(check.values['backlash_mm']):.2f} mm, "
                                 f"{verdict}"))
    path = OUT / "selftest-backlash.jpg"
    cv2.imwrite(str(path), np.hstack(panels)[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90])
    return path


def carving_figure(project: Path | None = None) -> Path:
    """Cross-sections through the truth, the model without free-space carving, and with it.

    ``project``: a processed synthetic scan with cameras (default /tmp/r72, the 72-view benchmark
    scan made by ``benchmarks/reconstruction.py``); both geometries are built here (minutes).
    """
    import trimesh

    from scant_core.meshio import read_labelled_ply
    from scant_core.project import ProjectPaths
    from scant_core.reconstruct.model import ReconstructOptions, build_geometry, read_inputs

    root = Path(project or "/tmp/r72")
    views, masks, images = read_inputs(ProjectPaths(root))
    models = {}
    for key, carve in (("without", False), ("with", True)):
        opt = ReconstructOptions()
        if not carve:
            opt.carve = None
        geo = build_geometry([x.camera for x in views], masks, images, opt)
        models[key] = trimesh.Trimesh(geo.vertices, geo.faces, process=False)
    gv, gf, _, _ = read_labelled_ply(root / "ground_truth" / "specimen.ply")
    truth = trimesh.Trimesh(gv, gf, process=False)
    scale, size = 70.0, (330, 420)
    rows = []
    for key in ("without", "with"):
        panels = []
        for x in (-3.0, -6.0, -9.0):
            img = np.full(size + (3,), 255, np.uint8)
            for mesh, colour in ((truth, (0, 0, 0)), (models[key], (200, 30, 30))):
                sec = mesh.section(plane_origin=[x, 0, 0], plane_normal=[1, 0, 0])
                for e in (sec.entities if sec is not None else []):
                    pts = sec.vertices[e.points]
                    poly = np.c_[size[1] / 2 + pts[:, 1] * scale, 0.62 * size[0] - pts[:, 2] * scale]
                    cv2.polylines(img, [poly.astype(np.int32)], False, colour, 1, cv2.LINE_AA)
            panels.append(label(img, f"x = {x:g} mm, {key} carving"))
        rows.append(np.hstack(panels))
    out = OUT / "reconstruction-carving.jpg"
    cv2.imwrite(str(out), np.vstack(rows)[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90])
    return out


if __name__ == "__main__":
    OUT.mkdir(parents=True, exist_ok=True)
    which = {a for a in sys.argv[1:] if not a.startswith("/")}
    paths = [Path(a) for a in sys.argv[1:] if a.startswith("/")]
    figures = {"synthetic": synthetic_stack_figure, "dof": depth_of_field_figure, "stacking": stacking_figure,
               "masking": masking_figure, "reconstruction": reconstruction_figures, "selftest": selftest_backlash_figure,
               "carving": lambda: carving_figure(paths[0] if paths else None)}
    for name, make in figures.items():
        if (not which and name != "carving") or name in which:
            out = make()
            for p in out if isinstance(out, list) else [out]:
                print("wrote", p)
