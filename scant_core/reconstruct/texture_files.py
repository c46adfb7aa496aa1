"""Model files from a textured mesh: :func:`write_model` writes the GLB (texture embedded, turned
Z-up to glTF's Y-up), OBJ + MTL + PNG and a vertex-coloured PLY, each atomically (temporary name,
then rename)."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from .texture_sampling import sample_texture
from .texture_types import TexturedMesh


def _atomic_write(path: Path, data: bytes) -> Path:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def _obj_text(mesh: TexturedMesh, name: str) -> str:
    import io

    buf = io.StringIO()
    buf.write("# scant textured specimen model; units: millimetres (specimen frame)\n")
    buf.write(f"mtllib {name}.mtl\no {name}\n")
    np.savetxt(buf, np.asarray(mesh.vertices, np.float64), fmt="v %.6f %.6f %.6f")
    np.savetxt(buf, np.asarray(mesh.uv, np.float64), fmt="vt %.7f %.7f")
    buf.write(f"usemtl {name}\ns off\n")
    fi = np.asarray(mesh.faces, np.int64) + 1
    np.savetxt(buf, np.repeat(fi, 2, axis=1), fmt="f %d/%d %d/%d %d/%d")
    return buf.getvalue()


def _mtl_text(name: str) -> str:
    return (f"# scant textured specimen model\nnewmtl {name}\nKa 1.000 1.000 1.000\nKd 1.000 1.000 1.000\n"
            f"Ks 0.000 0.000 0.000\nd 1.0\nillum 1\nmap_Kd {name}.png\n")


def _ply_bytes(mesh: TexturedMesh) -> bytes:
    """Binary PLY with vertex colours from the texture; seam-split vertices merged back where known."""
    colours = sample_texture(mesh.texture, mesh.uv)
    verts = np.asarray(mesh.vertices, np.float64)
    faces = np.asarray(mesh.faces, np.int64)
    if mesh.source_vertex is not None and len(mesh.source_vertex) == len(verts):
        uniq, inv = np.unique(mesh.source_vertex, return_inverse=True)
        count = np.bincount(inv, minlength=len(uniq)).astype(np.float64)
        merged = np.stack([np.bincount(inv, weights=colours[:, ch], minlength=len(uniq)) for ch in range(3)], 1)
        colours = merged / count[:, None]
        first = np.full(len(uniq), -1, np.int64)
        first[inv[::-1]] = np.arange(len(inv))[::-1]
        verts = verts[first]
        faces = inv[faces]
    vdt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    va = np.empty(len(verts), vdt)
    va["x"], va["y"], va["z"] = verts[:, 0], verts[:, 1], verts[:, 2]
    rgb = np.clip(np.rint(colours), 0, 255).astype(np.uint8)
    va["red"], va["green"], va["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    fdt = np.dtype([("n", "u1"), ("v", "<i4", (3,))])
    fa = np.empty(len(faces), fdt)
    fa["n"] = 3
    fa["v"] = faces
    header = ("ply\nformat binary_little_endian 1.0\ncomment scant textured specimen model\n"
              "comment units: millimetres (specimen frame)\n"
              f"element vertex {len(va)}\nproperty float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\n"
              f"element face {len(fa)}\nproperty list uchar int vertex_indices\nend_header\n")
    return header.encode("ascii") + va.tobytes() + fa.tobytes()


# glTF is Y-up; the scan's frame is Z-up (the pin along +Z). Turning the GLB by -90 deg about X
# makes viewers (and Blender's glTF importer, which turns it back) show the specimen upright.
Z_UP_TO_GLTF = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0], [0, -1.0, 0, 0], [0, 0, 0, 1.0]])
# glTF's unit is the metre (glTF 2.0 spec, "Coordinate System and Units"); every other file here is in mm.
GLTF_METRES_PER_MM = 0.001


def write_model(mesh: TexturedMesh, folder: Path, name: str = "specimen") -> dict[str, Path]:
    """Write <name>.glb (texture embedded), .obj + .mtl + .png, and .ply (vertex colours).

    The OBJ and PLY are in millimetres in the scan's Z-up frame; the GLB in
    metres (glTF's unit, ``GLTF_METRES_PER_MM``) in glTF's Y-up frame
    (``Z_UP_TO_GLTF``), so every format's readers see the specimen upright and
    at its true size. Every file is written to a temporary name and
    renamed, the texture before the material and the material before the OBJ,
    so a crash never leaves a half file or an OBJ that points at nothing.
    """
    if not name or any(ch in name for ch in "/\\\0") or name.startswith("."):
        raise ValueError(f"model name {name!r} must be a plain file stem (no path separators, no leading dot)")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    tex = np.ascontiguousarray(mesh.texture)
    if tex.ndim != 3 or tex.shape[2] != 3 or tex.dtype != np.uint8:
        raise ValueError(f"texture must be an H x W x 3 uint8 image, got {tex.shape} {tex.dtype}")
    ok, png = cv2.imencode(".png", cv2.cvtColor(tex, cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError("could not encode the texture as PNG")
    out = {
        "png": folder / f"{name}.png",
        "mtl": folder / f"{name}.mtl",
        "obj": folder / f"{name}.obj",
        "glb": folder / f"{name}.glb",
        "ply": folder / f"{name}.ply",
    }
    _atomic_write(out["png"], png.tobytes())
    _atomic_write(out["mtl"], _mtl_text(name).encode("utf-8"))
    _atomic_write(out["obj"], _obj_text(mesh, name).encode("utf-8"))
    glb = mesh.to_trimesh()
    glb.apply_transform(Z_UP_TO_GLTF)
    glb.apply_scale(GLTF_METRES_PER_MM)
    _atomic_write(out["glb"], glb.export(file_type="glb"))
    _atomic_write(out["ply"], _ply_bytes(mesh))
    return out
