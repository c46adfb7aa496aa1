"""PLY meshes with a per-face segment label.

Binary little-endian PLY: ``vertex`` (x, y, z float32, mm) and ``face``
(``vertex_indices`` list, ``label`` uchar). The label names travel as header
comments (``comment label 3 leg_front_left``), so any PLY reader (Blender,
MeshLab, trimesh) loads the geometry and ours also gets the segments.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

_FACE_DTYPE = np.dtype([("n", "u1"), ("v", "<i4", (3,)), ("label", "u1")])


def write_labelled_ply(path: Path, vertices: np.ndarray, faces: np.ndarray, labels: np.ndarray,
                       label_names: list[str]) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if len(label_names) > 255:
        raise ValueError("at most 255 labels fit a uchar face label")
    header = ["ply", "format binary_little_endian 1.0", "comment units millimetres"]
    header += [f"comment label {i} {name}" for i, name in enumerate(label_names)]
    header += [
        f"element vertex {len(vertices)}", "property float x", "property float y", "property float z",
        f"element face {len(faces)}", "property list uchar int vertex_indices", "property uchar label",
        "end_header",
    ]
    fdata = np.empty(len(faces), _FACE_DTYPE)
    fdata["n"] = 3
    fdata["v"] = faces
    fdata["label"] = labels
    tmp = path.with_name(f".{path.stem}.partial{path.suffix}")
    with open(tmp, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        fh.write(np.ascontiguousarray(vertices, "<f4").tobytes())
        fh.write(fdata.tobytes())
    os.replace(tmp, path)
    return path


def read_labelled_ply(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """Read a PLY written by :func:`write_labelled_ply`: vertices, faces, labels, names."""
    path = Path(path)
    raw = path.read_bytes()
    end = raw.find(b"end_header\n")
    if not raw.startswith(b"ply") or end < 0:
        raise ValueError(f"{path}: not a PLY file")
    header = raw[:end].decode("ascii").splitlines()
    names: dict[int, str] = {}
    counts = {}
    for line in header:
        parts = line.split()
        if parts[:2] == ["comment", "label"]:
            names[int(parts[2])] = parts[3]
        elif parts[0] == "element":
            counts[parts[1]] = int(parts[2])
    nv, nf = counts.get("vertex", 0), counts.get("face", 0)
    body = raw[end + len(b"end_header\n"):]
    if len(body) < nv * 12 + nf * _FACE_DTYPE.itemsize:
        raise ValueError(f"{path}: truncated PLY (expected {nv} vertices and {nf} faces)")
    verts = np.frombuffer(body, "<f4", nv * 3).reshape(nv, 3).astype(np.float64)
    fdata = np.frombuffer(body, _FACE_DTYPE, nf, offset=nv * 12)
    label_names = [names.get(i, f"label_{i}") for i in range(max(names) + 1)] if names else []
    return verts, fdata["v"].astype(np.int64), fdata["label"].astype(np.int32), label_names


# --- Exports other tools open ------------------------------------------------------------------

EXPORT_FORMATS = ("glb", "stl", "ply", "obj")
EXPORT_UNITS = {"glb": "m", "stl": "mm", "ply": "mm", "obj": "mm"}  # glTF's unit is the metre
MEDIA_TYPES = {"glb": "model/gltf-binary", "stl": "model/stl", "ply": "model/x-ply", "obj": "model/obj"}


def export_sidecar(project: Path, files: dict[str, Path], steps: list[str] | None = None) -> dict:
    """What travels with the exported files: the specimen, units and scale, scanner, calibration and
    processing steps, under Darwin Core (``dwc:``) and Audubon Core (``ac:``, ``dcterms:``) names
    where those standards have one, ``scant:`` otherwise."""
    import json
    from datetime import datetime, timezone

    from .postprocess.measure import software_version
    from .project import ProjectPaths

    paths = ProjectPaths(Path(project))
    info: dict = {}
    try:
        import yaml

        info = yaml.safe_load(paths.config.read_text()) or {}
    except (OSError, ValueError, ImportError):
        info = {}
    cam = info.get("camera") or {}
    cams = json.loads(paths.cameras_json.read_text()) if paths.cameras_json.exists() else {}
    rec_path = paths.model_file("obj").with_name("reconstruction.json")
    rec = json.loads(rec_path.read_text()) if rec_path.exists() else {}
    done = ["scant process (focus stacking, masking)", f"scant poses ({cams.get('images', 'edof')} images)",
            f"scant reconstruct ({rec.get('views', '?')} views, {rec.get('faces', '?')} faces, "
            f"watertight: {rec.get('watertight', '?')})"] + list(steps or [])
    return {
        "dwc:catalogNumber": info.get("project_name") or paths.root.name,
        "dwc:preparations": "pinned",
        "dwc:basisOfRecord": "PreservedSpecimen",
        "dcterms:type": "3D model",
        "dcterms:created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "ac:captureDevice": " ".join(str(cam.get(k) or "") for k in ("make", "model", "serial")).strip()
        + (f"; lens {cam.get('lens_make', '')} {cam.get('lens_model', '')}".rstrip() if cam.get("lens_model") else ""),
        "ac:resourceCreationTechnique": "; ".join(done),
        "scant:software": software_version(),
        "scant:files": [{"file": p.name, "dcterms:format": MEDIA_TYPES[k], "scant:units": EXPORT_UNITS[k],
                         "scant:metres_per_unit": 1.0 if EXPORT_UNITS[k] == "m" else 0.001} for k, p in files.items()],
        "scant:frame": cams.get("frame", "specimen: pin along +Z through the rotation centre (origin)")
        + "; the GLB is Y-up (glTF)",
        "scant:scanner": {"geometry": (info.get("hardware") or {}).get("geometry"),
                          "sensor": cams.get("sensor")},
        "scant:calibration": {"correction": cams.get("correction"),
                              "selfcal": paths.selfcal_json.exists(),
                              "calibrated": ((info.get("hardware") or {}).get("geometry") or {}).get("calibrated")},
    }


def export_specimen(project: Path, formats=EXPORT_FORMATS, out_dir: Path | None = None, name: str | None = None,
                    vertices: np.ndarray | None = None, faces: np.ndarray | None = None,
                    steps: list[str] | None = None) -> dict[str, Path]:
    """Write the project's model for other tools: GLB in metres (glTF's unit, Y-up, texture
    embedded), STL / PLY / OBJ in millimetres (the scan's Z-up frame), and ``<name>.json``, the
    sidecar (:func:`export_sidecar`). ``vertices``/``faces`` (mm, the scan's frame): export this
    mesh instead of the model's (the Blender add-on passes the cleaned one; it has no texture).
    Returns each format's path and ``json``."""
    import json
    import shutil

    import trimesh

    from .project import ProjectPaths
    from .reconstruct.texture_files import GLTF_METRES_PER_MM, Z_UP_TO_GLTF

    paths = ProjectPaths(Path(project))
    bad = [f for f in formats if f not in EXPORT_FORMATS]
    if bad:
        raise ValueError(f"unknown export format(s) {', '.join(bad)}; choose from {', '.join(EXPORT_FORMATS)}")
    src = paths.model_file("obj")
    if vertices is None and not src.exists():
        raise FileNotFoundError(f"{src}: no reconstructed model; run `scant reconstruct {paths.root}` first")
    out_dir = Path(out_dir) if out_dir else paths.root / "export"
    out_dir.mkdir(parents=True, exist_ok=True)
    name = name or "specimen"
    if vertices is None:
        textured = trimesh.load(src, process=False, force="mesh")  # UVs and the texture from the .mtl
        solid = trimesh.Trimesh(textured.vertices, textured.faces, process=True)  # UV seams welded
    else:
        textured = trimesh.Trimesh(np.asarray(vertices, float), np.asarray(faces), process=False)
        solid = trimesh.Trimesh(textured.vertices, textured.faces, process=True)
    out: dict[str, Path] = {}
    for fmt in formats:
        path = out_dir / f"{name}.{fmt}"
        if fmt == "glb":
            g = textured.copy()
            g.apply_transform(Z_UP_TO_GLTF)
            g.apply_scale(GLTF_METRES_PER_MM)
            data = g.export(file_type="glb")
        elif fmt == "stl":
            data = solid.export(file_type="stl")
        elif fmt == "ply":
            if vertices is None and paths.model_file("ply").exists():
                shutil.copyfile(paths.model_file("ply"), path)  # the model's own, with its colours
                out[fmt] = path
                continue
            data = solid.export(file_type="ply")
        else:  # obj: the model's files as they are (mm, texture beside it), or the given mesh
            if vertices is None:
                for ext in ("obj", "mtl", "png"):
                    if paths.model_file(ext).exists():
                        target = out_dir / f"{name}.{ext}"
                        if ext == "obj" and name != src.stem:
                            text = paths.model_file("obj").read_text().replace(f"{src.stem}.mtl", f"{name}.mtl")
                            target.write_text(text)
                        elif ext == "mtl" and name != src.stem:
                            target.write_text(paths.model_file("mtl").read_text().replace(f"{src.stem}.png", f"{name}.png"))
                        else:
                            shutil.copyfile(paths.model_file(ext), target)
                out[fmt] = path
                continue
            data = solid.export(file_type="obj")
        tmp = path.with_name(f".{path.name}.partial")
        tmp.write_bytes(data if isinstance(data, bytes) else data.encode("utf-8"))
        os.replace(tmp, path)
        out[fmt] = path
    side = out_dir / f"{name}.json"
    side.write_text(json.dumps(export_sidecar(paths.root, out, steps), indent=1, default=str) + "\n")
    out["json"] = side
    return out
