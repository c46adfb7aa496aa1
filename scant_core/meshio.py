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
