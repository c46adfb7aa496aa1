"""Landmarks: named points on the specimen's surface, placed from a template by the rig, and their files.

A template is a plain JSON file (``templates/insect.json``, ``ant.json``, ``beetle.json``, or one of
the user's own) listing landmarks and named distances between them. Each landmark is found from a
bone of the rig (the automatic rig's ``model/rig.json``, or the armature in Blender): a point on the
bone (``at``: ``head``, ``tail`` or a fraction along it), then moved onto the surface (``snap``):

* ``nearest``: the closest surface point (joints: the bone's end lies near the cuticle);
* ``along``: where a ray along the bone leaves the surface (apices: the head's front, the
  abdomen's end, a tarsus tip; the ray starts half a bone before the point, inside the segment);
* ``dorsal`` / ``ventral``: where a ray up or down the pin's axis (+z / -z of the model, the pin
  entering from the dorsum) leaves the surface.

A point the ray does not take out of the mesh (outside it already, or a hole) falls back to the
nearest surface point, and says so in its ``note``. Landmarks are written as CSV, as a 3D Slicer /
SlicerMorph markups file (``.mrk.json``: a fiducial list, LPS, mm: the model's own coordinates, as
Slicer reads the project's PLY and OBJ) and as TPS (``LM3=``, the format geomorph and MorphoJ read).
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

TEMPLATES = Path(__file__).with_name("templates")
SNAPS = ("nearest", "along", "dorsal", "ventral")
MRK_SCHEMA = ("https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/Resources/Schema/"
              "markups-schema-v1.0.3.json#")


class LandmarkError(ValueError):
    pass


@dataclass
class LandmarkRule:
    name: str
    bone: str
    at: str | float = "head"
    snap: str = "nearest"
    description: str = ""


@dataclass
class Template:
    name: str
    landmarks: list[LandmarkRule]
    distances: list[tuple[str, str, str]] = field(default_factory=list)  # (name, from, to)
    description: str = ""
    source: str = ""


@dataclass
class Landmark:
    name: str
    position: np.ndarray  # (3,) mm, the model's frame
    bone: str = ""
    note: str = ""
    description: str = ""


def list_templates() -> list[str]:
    return sorted(p.stem for p in TEMPLATES.glob("*.json"))


def load_template(name_or_path: str | Path) -> Template:
    """A shipped template by name (``insect``, ``ant``, ``beetle``) or a JSON file of one's own."""
    p = Path(name_or_path)
    if not p.suffix:
        p = TEMPLATES / f"{name_or_path}.json"
        if not p.is_file():
            raise LandmarkError(f"landmark template {name_or_path!r}: not one of scant's ({', '.join(list_templates())}); "
                                "or give a JSON file")
    try:
        d = json.loads(p.read_text())
    except FileNotFoundError:
        raise LandmarkError(f"{p}: no such landmark template") from None
    except json.JSONDecodeError as exc:
        raise LandmarkError(f"{p}: not JSON ({exc.msg}, line {exc.lineno})") from None
    rules = []
    for i, r in enumerate(d.get("landmarks") or []):
        if not isinstance(r, dict) or not r.get("name") or not r.get("bone"):
            raise LandmarkError(f"{p}: landmark {i + 1} needs a name and a bone")
        at = r.get("at", "head")
        if not (at in ("head", "tail") or (isinstance(at, (int, float)) and 0 <= at <= 1)):
            raise LandmarkError(f"{p}: landmark {r['name']!r}: at {at!r}; use head, tail or a fraction 0..1")
        if r.get("snap", "nearest") not in SNAPS:
            raise LandmarkError(f"{p}: landmark {r['name']!r}: snap {r.get('snap')!r}; use one of {', '.join(SNAPS)}")
        rules.append(LandmarkRule(r["name"], r["bone"], at, r.get("snap", "nearest"), r.get("description", "")))
    if not rules:
        raise LandmarkError(f"{p}: no landmarks listed")
    names = [r.name for r in rules]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise LandmarkError(f"{p}: landmark names used twice: {', '.join(dup)}")
    dists = []
    for d3 in d.get("distances") or []:
        if len(d3) != 3 or d3[1] not in names or d3[2] not in names:
            raise LandmarkError(f"{p}: distance {d3!r}: give [name, from landmark, to landmark] of listed landmarks")
        dists.append(tuple(d3))
    return Template(d.get("name", p.stem), rules, dists, d.get("description", ""), str(p))


def _exit_along(mesh, origin: np.ndarray, direction: np.ndarray) -> np.ndarray | None:
    """Where a ray from inside the mesh leaves it (its first crossing: from inside, that is the way
    out), or None when the ray hits nothing."""
    locs, _, _ = mesh.ray.intersects_location(origin[None], direction[None], multiple_hits=True)
    if not len(locs):
        return None
    t = (locs - origin) @ direction
    locs, t = locs[t > 1e-9], t[t > 1e-9]
    if not len(t):
        return None
    return locs[np.argmin(t)]


def place_landmarks(template: Template, bones: dict, mesh) -> list[Landmark]:
    """Landmarks of ``template`` on ``mesh`` (a trimesh, mm) from ``bones`` (name -> (head, tail), mm).

    A bone the rig lacks is a one-line error naming it and the bones there are."""
    missing = sorted({r.bone for r in template.landmarks} - set(bones))
    if missing:
        raise LandmarkError(f"template {template.name!r} needs bone(s) {', '.join(missing)}, which the rig does not "
                            f"have (it has {', '.join(sorted(bones)) or 'none'})")
    out = []
    for r in template.landmarks:
        head, tail = (np.asarray(v, float) for v in bones[r.bone])
        frac = 0.0 if r.at == "head" else 1.0 if r.at == "tail" else float(r.at)
        p = head + frac * (tail - head)
        axis = tail - head
        direction = {"along": axis, "dorsal": np.array([0.0, 0.0, 1.0]), "ventral": np.array([0.0, 0.0, -1.0])
                     }.get(r.snap)
        note = ""
        q = None
        if direction is not None:
            n = np.linalg.norm(direction)
            # Along the bone, the ray starts half a bone back: a tip's joint (the bone's tail) lies on
            # the cuticle or just outside it, and the way out is found from inside the segment.
            start = head + max(frac - 0.5, 0.0) * axis if r.snap == "along" else p
            q = _exit_along(mesh, start, direction / n) if n > 0 else None
            if q is None:
                note = f"no surface {r.snap} of the bone point: the nearest surface point instead"
        if q is None:
            q = mesh.nearest.on_surface(p[None])[0][0]
        out.append(Landmark(r.name, np.asarray(q, float), r.bone, note, r.description))
    return out


def distances(template: Template, landmarks: list[Landmark]) -> list[tuple[str, float]]:
    """The template's named distances (mm) between placed landmarks."""
    at = {lm.name: lm.position for lm in landmarks}
    return [(name, float(np.linalg.norm(at[a] - at[b]))) for name, a, b in template.distances]


def write_landmarks_csv(landmarks: list[Landmark], path: Path, specimen: str = "") -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["specimen", "landmark", "x_mm", "y_mm", "z_mm", "bone", "note"])
        for lm in landmarks:
            w.writerow([specimen, lm.name, *(f"{v:.4f}" for v in lm.position), lm.bone, lm.note])
    return path


def write_mrk_json(landmarks: list[Landmark], path: Path, name: str = "landmarks") -> Path:
    """A 3D Slicer markups fiducial list (``.mrk.json``): LPS, mm, one control point per landmark."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    points = [{"id": str(i + 1), "label": lm.name, "description": lm.description, "associatedNodeID": "",
               "position": [float(v) for v in lm.position], "orientation": [-1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 1.0],
               "selected": True, "locked": False, "visibility": True, "positionStatus": "defined"}
              for i, lm in enumerate(landmarks)]
    doc = {"@schema": MRK_SCHEMA, "markups": [{"type": "Fiducial", "coordinateSystem": "LPS", "coordinateUnits": "mm",
                                                "locked": False, "labelFormat": "%N-%d", "name": name,
                                                "controlPoints": points}]}
    path.write_text(json.dumps(doc, indent=1))
    return path


def write_tps(landmarks: list[Landmark], path: Path, specimen: str = "specimen") -> Path:
    """TPS with 3D landmarks (``LM3=``): the order is the template's, the names are in the CSV."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [f"LM3={len(landmarks)}"] + [" ".join(f"{v:.4f}" for v in lm.position) for lm in landmarks]
    lines += [f"ID={specimen}", "SCALE=1"]
    path.write_text("\n".join(lines) + "\n")
    return path


def read_mrk_json(path: Path) -> dict[str, np.ndarray]:
    doc = json.loads(Path(path).read_text())
    return {p["label"]: np.asarray(p["position"], float) for m in doc["markups"] for p in m["controlPoints"]}


def read_tps(path: Path) -> np.ndarray:
    lines = Path(path).read_text().splitlines()
    n = int(lines[0].split("=")[1])
    return np.array([[float(v) for v in ln.split()] for ln in lines[1:1 + n]])


def write_landmark_files(landmarks: list[Landmark], folder: Path, specimen: str, template: Template) -> dict:
    """landmarks.csv, landmarks.mrk.json, landmarks.tps and distances.csv in ``folder``."""
    folder = Path(folder)
    files = {"csv": write_landmarks_csv(landmarks, folder / "landmarks.csv", specimen),
             "mrk": write_mrk_json(landmarks, folder / "landmarks.mrk.json", f"{specimen} {template.name}"),
             "tps": write_tps(landmarks, folder / "landmarks.tps", specimen)}
    with (folder / "distances.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["specimen", "template", "distance", "from", "to", "mm"])
        ends = {d[0]: d[1:] for d in template.distances}
        for name, mm in distances(template, landmarks):
            w.writerow([specimen, template.name, name, *ends[name], f"{mm:.4f}"])
    files["distances"] = folder / "distances.csv"
    return files


__all__ = ["Landmark", "LandmarkError", "LandmarkRule", "Template", "distances", "list_templates", "load_template",
           "place_landmarks", "read_mrk_json", "read_tps", "write_landmark_files", "write_landmarks_csv",
           "write_mrk_json", "write_tps"]
