"""Diagnostic: where a synthetic scan's model loses its F-score, stage by stage and input by input.

Runs the reconstruction's geometry (hull, free-space carving, clean-up, photo-consistency, final
clean-up: the functions ``scant reconstruct`` calls, with its defaults) on one processed synthetic
project and scores the mesh after every stage against the true one (``evaluate.mesh_scores`` at
0.5 % of the length, precision and recall apart, and ``appendage_scores``), for up to three inputs:

* ``project``: the project's cameras (``cameras/cameras.json``), EDOFs and masks, as the pipeline;
* ``true-cameras``: the true cameras (``ground_truth/cameras.json``) with the project's EDOFs and
  masks: the upper bound of better poses;
* ``truth``: the true cameras, EDOFs and masks: the upper bound of better stacking and masking.

The truth is read here on purpose (a benchmark); the pipeline never does. The model in the
project's frame is scored against the truth moved into it as ``scant evaluate`` does.

    .venv/bin/python benchmarks/reconstruction_breakdown.py /tmp/rc_demo [--inputs project,true-cameras]

Photo-consistency carving (off by default) is a stage of its own with ``--set photo_carve.rounds=4``.
``--keep DIR`` also saves the field after free-space carving, and ``--from-field DIR/project-carve-field.npz``
starts there, so later stages' options are tried without the hull and carving again;
``--from-mesh DIR/project-cleanup.npz`` starts at the photo step with a kept clean-up mesh.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _views(paths, which: str):
    """(cameras, masks, images) undistorted, as ``read_inputs`` gives them, for one input kind."""
    from scant_core.poses import load_cameras_json
    from scant_core.reconstruct.model import _ViewInput, read_inputs, undistort_views
    from scant_core.reconstruct.working import read_mask, read_rgb

    if which == "project":
        views, masks, images = read_inputs(paths, "project")
        return [v.camera for v in views], masks, images
    true_cams = load_cameras_json(paths.gt_cameras)
    views = []
    for name, cam in true_cams.items():
        image = paths.gt_edof(name) if which == "truth" else paths.edof_image(name)
        # As reconstruct/model.py reads them: the mask's own silhouette where the pipeline wrote one.
        mask = (paths.gt_silhouette(name) if which == "truth" else
                paths.mask_silhouette(name) if paths.mask_silhouette(name).is_file() else paths.mask(name))
        views.append(_ViewInput(name, cam, image, mask))
    masks = [read_mask(v.mask, v.camera) for v in views]
    images = [read_rgb(v.image, v.camera) for v in views]
    views, masks, images = undistort_views(views, masks, images)
    return [v.camera for v in views], masks, images


def _truth(paths, which: str):
    """The true mesh (in the model's frame), labels, names, specimen info."""
    import numpy as np
    import trimesh

    from scant_core.evaluate_cameras import camera_errors
    from scant_core.meshio import read_labelled_ply
    from scant_core.poses import load_cameras_json

    v, f, labels, names = read_labelled_ply(paths.gt_mesh)
    cams = {}
    if which == "project":
        scanner = json.loads(paths.gt_scanner.read_text()) if paths.gt_scanner.exists() else 0.0
        cams = camera_errors(load_cameras_json(paths.cameras_json), load_cameras_json(paths.gt_cameras), scanner)
        frame = cams["truth_to_estimate"]
        v = v @ np.array(frame["R"]).T + np.array(frame["t"])
    info = json.loads(paths.gt_specimen.read_text())
    return trimesh.Trimesh(v, f, process=False), labels, names, info, cams


def _score(verts, faces, truth, labels, names, info, samples: int) -> dict:
    import trimesh

    from scant_core.evaluate import appendage_scores, mesh_scores

    pred = trimesh.Trimesh(verts, faces, process=True)
    length = float(info.get("length_mm") or truth.extents.max())
    m = mesh_scores(pred, truth, 0.005 * length, samples=samples, truth_labels=labels, label_names=names)
    apps = appendage_scores(pred, truth.vertices, truth.faces, labels, names, m["tau_mm"], info.get("joints"))
    return {"f": m["f_score"], "precision": m["precision"], "recall": m["recall"],
            "accuracy_mm": m["accuracy_mm"], "completeness_mm": m["completeness_mm"],
            "volume": m.get("volume_error"), "connected": sum(a["connected"] for a in apps.values()),
            "appendages": len(apps), "faces": len(faces), "tau_mm": m["tau_mm"]}


def breakdown(root: Path, which: str, samples: int = 20_000, options=None, keep: Path | None = None,
              from_field: Path | None = None, from_mesh: Path | None = None) -> dict:
    """Geometry of one input kind with the mesh scored after each stage."""
    import cv2
    import numpy as np

    from scant_core.project import ProjectPaths
    from scant_core.reconstruct.carve import CarveView, carve_free_space
    from scant_core.reconstruct.cleanup import clean_mesh
    from scant_core.reconstruct.hull import HullField, Silhouette, field_to_mesh, hull_field_from
    from scant_core.reconstruct.model import ReconstructOptions
    from scant_core.reconstruct.photo import PhotoView, refine_surface
    from scant_core.reconstruct.photo_carve import photo_carve
    from scant_core.reconstruct.working import grey

    from scant_core.config import load_config

    paths = ProjectPaths(root)
    opt = options or ReconstructOptions.from_config(load_config(paths.config))
    cameras, masks, images = _views(paths, which)
    truth, labels, names, info, cams = _truth(paths, which)
    greys = [grey(i) for i in images]
    out: dict = {"input": which, "stages": {}, "seconds": {}}
    if cams:
        out["cameras"] = {k: cams[k] for k in ("centre_error_pct_max", "rotation_error_deg_max",
                                                "rotation_error_deg_mean", "yaw_gauge_deg")}

    def record(stage, v, f, t):
        out["seconds"][stage] = round(time.perf_counter() - t, 1)
        if keep is not None:  # each stage's mesh, to try later stages' options on without the earlier ones
            keep.mkdir(parents=True, exist_ok=True)
            np.savez(keep / f"{which}-{stage}.npz", vertices=v, faces=f)
        out["stages"][stage] = _score(v, f, truth, labels, names, info, samples)
        s = out["stages"][stage]
        print(f"  {which:13s} {stage:12s} F {s['f']:.3f}  P {s['precision']:.3f}  R {s['recall']:.3f}  "
              f"vol {100 * (s['volume'] or float('nan')):+.1f} %  {s['connected']}/{s['appendages']}  "
              f"{s['faces']} faces  {out['seconds'][stage]} s", flush=True)

    peel_on = opt.photo_carve is not None and opt.photo_carve.rounds
    hull_inside = None
    if from_mesh is not None:  # a clean-up mesh --keep saved: the photo step and final clean-up only
        z = np.load(from_mesh)
        hf = None
    elif from_field is not None:  # a field --keep saved after free-space carving: the later stages only
        z = np.load(from_field)
        hf = HullField(z["values"], z["origin"], float(z["voxel_mm"]), z["bounds"], {}, {})
        if peel_on and opt.photo_carve.peel_skins:  # the hull again (same options, same grid), for peel_skins
            hull = hull_field_from([Silhouette(c, m, opt.hull.dilate_px) for c, m in zip(cameras, masks)], opt.hull)
            if hull.values.shape != hf.values.shape or not np.allclose(hull.origin, hf.origin):
                raise SystemExit(f"{from_field}: not on this project's hull grid")
            hull_inside = hull.values < 0
            del hull
    else:
        t = time.perf_counter()
        hf = hull_field_from([Silhouette(c, m, opt.hull.dilate_px) for c, m in zip(cameras, masks)], opt.hull)
        record("hull", *field_to_mesh(hf), t)
        if peel_on and opt.photo_carve.peel_skins:
            hull_inside = hf.values < 0
    if opt.carve is not None and from_field is None and hf is not None:
        t = time.perf_counter()
        carved = carve_free_space(hf, [CarveView(c, g, m) for c, g, m in zip(cameras, greys, masks)], opt.carve)
        hf = carved.field
        out["carve"] = carved.rounds
        record("carve", *field_to_mesh(hf), t)
        if keep is not None:
            np.savez(keep / f"{which}-carve-field.npz", values=hf.values, origin=hf.origin, voxel_mm=hf.voxel_mm,
                     bounds=hf.bounds)
    if peel_on and hf is not None:
        t = time.perf_counter()
        pc = photo_carve(hf, [CarveView(c, g, m) for c, g, m in zip(cameras, greys, masks)], opt.photo_carve,
                         hull_inside)
        hull_inside = None
        hf = pc.field
        out["photo_carve"] = pc.rounds
        record("photo_carve", *field_to_mesh(hf), t)
    if hf is not None:
        t = time.perf_counter()
        clean = clean_mesh(*field_to_mesh(hf), opt.cleanup)
        record("cleanup", clean.vertices, clean.faces, t)
        verts, faces = clean.vertices, clean.faces
    else:
        verts, faces = z["vertices"], z["faces"]
    if opt.photo is not None:
        t = time.perf_counter()
        pviews = [PhotoView(c, g, cv2.dilate(m.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0)
                  for c, g, m in zip(cameras, greys, masks)]
        photo = refine_surface(verts, faces, pviews, opt.photo)
        verts, faces = photo.vertices, photo.faces
        record("photo", verts, faces, t)
    t = time.perf_counter()
    final = clean_mesh(verts, faces, opt.final)
    record("final", final.vertices, final.faces, t)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("project", type=Path)
    ap.add_argument("--inputs", default="project,true-cameras,truth")
    ap.add_argument("--samples", type=int, default=20_000, help="surface samples per side (evaluate: 50 000)")
    ap.add_argument("--json", type=Path, help="write the results here")
    ap.add_argument("--keep", type=Path, help="save each stage's mesh here (<input>-<stage>.npz), and the field "
                    "after free-space carving (<input>-carve-field.npz)")
    ap.add_argument("--from-field", type=Path, help="start from a field --keep saved (<input>-carve-field.npz): "
                    "skips the hull and free-space carving")
    ap.add_argument("--from-mesh", type=Path, help="start from a clean-up mesh --keep saved (<input>-cleanup.npz): "
                    "the photo step and final clean-up only")
    ap.add_argument("--set", action="append", default=[], metavar="STEP.FIELD=VALUE",
                    help="an option other than the project's, e.g. carve.max_angle_deg=50 (repeatable)")
    args = ap.parse_args(argv)
    options = None
    if args.set:
        from scant_core.config import load_config
        from scant_core.project import ProjectPaths
        from scant_core.reconstruct.model import ReconstructOptions

        options = ReconstructOptions.from_config(load_config(ProjectPaths(args.project).config))
        for item in args.set:
            key, _, value = item.partition("=")
            step, _, name = key.partition(".")
            target = getattr(options, step)
            if not hasattr(target, name):
                ap.error(f"--set {item}: {step} has no option {name!r}")
            current = getattr(target, name)
            if isinstance(current, bool):
                value = value.lower() not in ("0", "false", "no", "off")
            setattr(target, name, type(current)(value) if current is not None else float(value))
    results = []
    for which in args.inputs.split(","):
        if which not in ("project", "true-cameras", "truth"):
            ap.error(f"--inputs: {which!r} is not project, true-cameras or truth")
        results.append(breakdown(args.project, which, args.samples, options, args.keep, args.from_field,
                                 args.from_mesh))
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
