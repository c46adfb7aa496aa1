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
# glTF's unit is the metre; "web" is the decimated web version (<name>_web.glb), not a --format
EXPORT_UNITS = {"glb": "m", "stl": "mm", "ply": "mm", "obj": "mm", "web": "m"}
MEDIA_TYPES = {"glb": "model/gltf-binary", "stl": "model/stl", "ply": "model/x-ply", "obj": "model/obj",
               "web": "model/gltf-binary"}


def export_sidecar(project: Path, files: dict[str, Path], steps: list[str] | None = None,
                   details: dict[str, dict] | None = None) -> dict:
    """What travels with the exported files: the specimen, units and scale, scanner, calibration and
    processing steps, under Darwin Core (``dwc:``) and Audubon Core (``ac:``, ``dcterms:``) names
    where those standards have one, ``scant:`` otherwise. ``details``: more fields per file (by format)."""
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
                         "scant:metres_per_unit": 1.0 if EXPORT_UNITS[k] == "m" else 0.001,
                         **(details or {}).get(k, {})} for k, p in files.items()],
        "scant:frame": cams.get("frame", "specimen: pin along +Z through the rotation centre (origin)")
        + "; the GLB is Y-up (glTF)",
        "scant:scanner": {"geometry": (info.get("hardware") or {}).get("geometry"),
                          "sensor": cams.get("sensor")},
        "scant:calibration": {"correction": cams.get("correction"),
                              "selfcal": paths.selfcal_json.exists(),
                              "calibrated": ((info.get("hardware") or {}).get("geometry") or {}).get("calibrated")},
    }


WEB_FACES = 100_000  # the web version's default face budget: smooth in three.js / model-viewer on a phone
WEB_TEXTURE_PX = 2048  # its texture's longest side (JPEG inside the GLB)


def textured_trimesh(vertices: np.ndarray, faces: np.ndarray, corner_uv: np.ndarray, texture, name: str = "specimen"):
    """A trimesh with its texture from a mesh with UVs per face corner (as Blender and MeshLab keep
    them): one vertex per (position, UV) pair, as glTF and OBJ need. ``vertices`` (mm), ``faces``
    (F x 3), ``corner_uv`` (F x 3 x 2, v up), ``texture`` an H x W x 3 (or 4) uint8 RGB array, a PIL
    image or an image file."""
    import trimesh
    from PIL import Image

    faces = np.asarray(faces, np.int64)
    corner_uv = np.asarray(corner_uv, np.float64).reshape(-1, 2)
    if corner_uv.shape[0] != faces.size:
        raise ValueError(f"{corner_uv.shape[0]} UVs for {len(faces)} triangles: give one UV per face corner")
    key = np.column_stack([faces.reshape(-1), np.round(corner_uv, 7)])
    uniq, inv = np.unique(key, axis=0, return_inverse=True)
    if isinstance(texture, (str, Path)):
        with Image.open(texture) as im:
            image = im.convert("RGB")
    elif isinstance(texture, Image.Image):
        image = texture.convert("RGB")
    else:
        image = Image.fromarray(np.ascontiguousarray(np.asarray(texture, np.uint8)[..., :3]))
    material = trimesh.visual.material.PBRMaterial(name=name, baseColorTexture=image, metallicFactor=0.0,
                                                   roughnessFactor=1.0)
    return trimesh.Trimesh(np.asarray(vertices, np.float64)[uniq[:, 0].astype(np.int64)], inv.reshape(-1, 3),
                           visual=trimesh.visual.TextureVisuals(uv=uniq[:, 1:], material=material), process=False)


def base_colour_image(mesh):
    """The base-colour texture (a PIL image) of a textured trimesh, or None."""
    mat = getattr(mesh.visual, "material", None)
    image = getattr(mat, "baseColorTexture", None)
    return image if image is not None else getattr(mat, "image", None)


def decimate_textured(mesh, face_budget: int):
    """Quadric edge collapse to at most ``face_budget`` triangles keeping the UVs (MeshLab's
    texture-aware collapse, which keeps the UV seams where they are)."""
    import tempfile

    import pymeshlab

    uv = np.asarray(mesh.visual.uv, np.float64)
    faces = np.asarray(mesh.faces, np.int64)
    # The textured mesh is split along its UV seams; the collapse must see one surface, with the UVs
    # per face corner (MeshLab's wedge UVs), or it would tear the seams open.
    welded, weld = np.unique(np.asarray(mesh.vertices, np.float64), axis=0, return_inverse=True)
    corners = weld.reshape(-1)[faces] + 1
    # MeshLab's collapse wants its wedge UVs tied to a texture, which only its OBJ reader sets up (a
    # Mesh built from arrays has none), so the mesh goes through a temporary OBJ; the image itself
    # is not needed.
    wedges = uv[faces].reshape(-1, 2)
    fv = np.stack([corners, np.arange(1, faces.size + 1).reshape(-1, 3)], axis=2).reshape(-1)
    text = "".join(["mtllib m.mtl\n", "v %.9g %.9g %.9g\n" * len(welded) % tuple(welded.ravel()),
                    "vt %.9g %.9g\n" * len(wedges) % tuple(wedges.ravel()), "usemtl m\n",
                    "f %d/%d %d/%d %d/%d\n" * len(faces) % tuple(fv.tolist())])
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "m.obj").write_text(text)
        (Path(tmp) / "m.mtl").write_text("newmtl m\nmap_Kd m.png\n")
        ms = pymeshlab.MeshSet()
        ms.load_new_mesh(str(Path(tmp) / "m.obj"))
    ms.meshing_decimation_quadric_edge_collapse_with_texture(targetfacenum=int(face_budget), preserveboundary=True,
                                                             optimalplacement=True, preservenormal=True,
                                                             planarquadric=True)
    m = ms.current_mesh()
    return textured_trimesh(m.vertex_matrix(), m.face_matrix(), m.wedge_tex_coord_matrix(), base_colour_image(mesh),
                            name=getattr(mesh.visual.material, "name", None) or "specimen")


def glb_bytes(mesh) -> bytes:
    """A GLB of a mesh in the scan's frame (mm, Z-up): metres (glTF's unit), Y-up."""
    from .reconstruct.texture_files import GLTF_METRES_PER_MM, Z_UP_TO_GLTF

    g = mesh.copy()
    image, copied = base_colour_image(mesh), base_colour_image(g)
    if image is not None and copied is not None:
        copied.format = image.format  # a copied image forgets it, and trimesh embeds a JPEG only as JPEG
    g.apply_transform(Z_UP_TO_GLTF)
    g.apply_scale(GLTF_METRES_PER_MM)
    return g.export(file_type="glb")


def web_glb(mesh, face_budget: int = WEB_FACES, texture_px: int = WEB_TEXTURE_PX, decimate: bool = True):
    """The web version of a textured mesh (mm): decimated to ``face_budget`` triangles (unless the
    caller did, ``decimate=False``), the texture's longest side at most ``texture_px`` and JPEG; returns
    the GLB (metres, Y-up) and the mesh written."""
    import trimesh
    from PIL import Image

    if face_budget < 4:
        raise ValueError(f"web version of {face_budget} faces: give a budget of at least 4")
    if texture_px < 16:
        raise ValueError(f"web texture of {texture_px} px: give at least 16")
    image = base_colour_image(mesh)
    if image is None:
        raise ValueError("the web version needs a textured mesh (UVs and a base-colour image)")
    if decimate and len(mesh.faces) > face_budget:
        mesh = decimate_textured(mesh, face_budget)
    image = image.convert("RGB")
    scale = texture_px / max(image.size)
    if scale < 1:
        image = image.resize((max(1, round(image.width * scale)), max(1, round(image.height * scale))),
                             Image.Resampling.LANCZOS)
    image.format = "JPEG"  # trimesh embeds a JPEG-format image as JPEG (PNG otherwise)
    material = trimesh.visual.material.PBRMaterial(name=getattr(mesh.visual.material, "name", None) or "specimen",
                                                   baseColorTexture=image, metallicFactor=0.0, roughnessFactor=1.0)
    mesh = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False,
                           visual=trimesh.visual.TextureVisuals(uv=mesh.visual.uv, material=material))
    return glb_bytes(mesh), mesh


def export_specimen(project: Path, formats=EXPORT_FORMATS, out_dir: Path | None = None, name: str | None = None,
                    vertices: np.ndarray | None = None, faces: np.ndarray | None = None,
                    steps: list[str] | None = None, corner_uv: np.ndarray | None = None, texture=None,
                    web: bool = False, web_faces: int = WEB_FACES, web_texture_px: int = WEB_TEXTURE_PX,
                    web_mesh: tuple | None = None) -> dict[str, Path]:
    """Write the project's model for other tools: GLB in metres (glTF's unit, Y-up, texture
    embedded), STL / PLY / OBJ in millimetres (the scan's Z-up frame; the OBJ with its .mtl and
    texture image), and ``<name>.json``, the sidecar (:func:`export_sidecar`).

    ``vertices``/``faces`` (mm, the scan's frame): export this mesh instead of the model's (the
    Blender add-on passes the cleaned, posed one), textured where ``corner_uv`` (F x 3 x 2) and
    ``texture`` (see :func:`textured_trimesh`) come with it. ``web``: also ``<name>_web.glb``, the
    textured mesh decimated to ``web_faces`` with its texture at most ``web_texture_px`` (JPEG), for
    Sketchfab, model-viewer and three.js (:func:`web_glb`); ``web_mesh`` = (vertices, faces,
    corner_uv): the caller's own decimation of it, same texture. Returns each written file's path by
    format (``web`` for the web version) and ``json``."""
    import json
    import shutil

    import trimesh

    from .project import ProjectPaths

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
    elif corner_uv is not None and texture is not None:
        textured = textured_trimesh(vertices, faces, corner_uv, texture, name)
    else:
        textured = trimesh.Trimesh(np.asarray(vertices, float), np.asarray(faces), process=False)
    solid = trimesh.Trimesh(textured.vertices, textured.faces, process=True)  # UV seams welded
    image = base_colour_image(textured)
    if web and image is None:
        raise ValueError("the web version needs the texture: the mesh has no UVs or no base-colour image "
                         "(import the model with its texture, or leave the web version off)")
    out: dict[str, Path] = {}
    details: dict[str, dict] = {}

    def write(path: Path, data) -> None:
        tmp = path.with_name(f".{path.name}.partial")
        tmp.write_bytes(data if isinstance(data, bytes) else data.encode("utf-8"))
        os.replace(tmp, path)

    for fmt in formats:
        path = out_dir / f"{name}.{fmt}"
        details[fmt] = {"scant:faces": len(solid.faces)}
        if fmt == "glb":
            write(path, glb_bytes(textured))
            details[fmt]["scant:textured"] = image is not None
        elif fmt == "stl":
            write(path, solid.export(file_type="stl"))
        elif fmt == "ply":
            if vertices is None and paths.model_file("ply").exists():
                shutil.copyfile(paths.model_file("ply"), path)  # the model's own, with its colours
            else:
                write(path, solid.export(file_type="ply"))
        elif vertices is None:  # obj: the model's files as they are (mm, texture beside it)
            for ext in ("obj", "mtl", "png"):
                if paths.model_file(ext).exists():
                    target = out_dir / f"{name}.{ext}"
                    if ext == "obj" and name != src.stem:
                        target.write_text(paths.model_file("obj").read_text().replace(f"{src.stem}.mtl", f"{name}.mtl"))
                    elif ext == "mtl" and name != src.stem:
                        target.write_text(paths.model_file("mtl").read_text().replace(f"{src.stem}.png", f"{name}.png"))
                    else:
                        shutil.copyfile(paths.model_file(ext), target)
            details[fmt]["scant:textured"] = paths.model_file("png").exists()
        elif image is not None:  # obj of the given mesh with its .mtl and texture (named after the material)
            from trimesh.exchange.obj import export_obj

            text, extra = export_obj(textured, include_normals=False, include_color=False, include_texture=True,
                                     return_texture=True, mtl_name=f"{name}.mtl")
            for fname, data in extra.items():  # the image first, then the .mtl, then the OBJ that names it
                if not fname.endswith(".mtl"):
                    write(out_dir / fname, data)
            write(out_dir / f"{name}.mtl", extra[f"{name}.mtl"])
            write(path, text)
            details[fmt]["scant:textured"] = True
        else:
            write(path, solid.export(file_type="obj"))
            details[fmt]["scant:textured"] = False
        out[fmt] = path
    if web:
        source = textured if web_mesh is None else textured_trimesh(*web_mesh, texture=image, name=name)
        data, small = web_glb(source, web_faces, web_texture_px)
        out["web"] = out_dir / f"{name}_web.glb"
        write(out["web"], data)
        tex = base_colour_image(small)
        details["web"] = {"scant:faces": len(small.faces), "scant:textured": True,
                          "scant:texture_px": [tex.width, tex.height], "scant:texture_format": "image/jpeg"}
    side = out_dir / f"{name}.json"
    side.write_text(json.dumps(export_sidecar(paths.root, out, steps, details), indent=1, default=str) + "\n")
    out["json"] = side
    return out
