"""Reading and writing kinematics: joint-angle CSVs, DeepLabCut 3D / anipose keypoint CSVs, name mappings.

Joint angles: a ``time`` column (seconds) and one column per ``<bone>.<axis>``,
axis ``x``, ``y`` or ``z`` (degrees, the bone's local Euler XYZ, as Blender's
pose bones hold them) or ``loc_x``/``loc_y``/``loc_z`` (the root's move in mm).
Keypoints: DeepLabCut's 3D CSV (header rows ``scorer``, ``bodyparts``,
``coords`` with x, y, z and optionally likelihood; first column the frame) or
anipose's ``pose-3d`` CSV (``<part>_x``, ``<part>_y``, ``<part>_z``,
``<part>_score``, ``fnum``), or HDF5 from SLEAP (see :func:`read_sleap_h5`).
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .skeleton import Motion

AXES = {"x": 0, "y": 1, "z": 2}
LOCATION = {"loc_x": 0, "loc_y": 1, "loc_z": 2}


class KinematicsError(ValueError):
    """Bad kinematics input: the message is one line naming the file and what to fix."""


def read_mapping(path: Path | None) -> dict[str, str]:
    """Names in a recording -> names on the rig: JSON ``{"from": "to"}`` or a two-column CSV (from,to)."""
    if path is None:
        return {}
    path = Path(path)
    if not path.exists():
        raise KinematicsError(f"{path}: no such mapping file")
    text = path.read_text()
    if path.suffix.lower() == ".json":
        try:
            m = json.loads(text)
        except json.JSONDecodeError as exc:
            raise KinematicsError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
        if not isinstance(m, dict) or not all(isinstance(v, str) for v in m.values()):
            raise KinematicsError(f"{path}: the mapping must be one JSON object of name: rig name")
        return dict(m)
    out = {}
    for n, row in enumerate(csv.reader(text.splitlines()), 1):
        if not row or row[0].startswith("#") or (n == 1 and [c.strip() for c in row[:2]] == ["from", "to"]):
            continue
        if len(row) != 2:
            raise KinematicsError(f"{path}: line {n} needs two columns, recording name and rig name")
        out[row[0].strip()] = row[1].strip()
    return out


def _float(path, value: str, column: str, line: int) -> float:
    if value.strip() == "" or value.strip().lower() == "nan":
        return np.nan
    try:
        return float(value)
    except ValueError:
        raise KinematicsError(f"{path}: column {column!r}, line {line}: {value!r} is not a number") from None


def read_joint_angles(path: Path, bones: list[str] | None = None, mapping: dict[str, str] | None = None
                      ) -> tuple[np.ndarray, dict[str, np.ndarray], np.ndarray | None]:
    """(times in s, {bone: (n, 3) radians}, root location (n, 3) mm or None) from a joint-angle CSV.

    ``bones``: the rig's bone names; a column naming another bone is an error
    (map it with ``mapping``, keyed by the whole column or by its bone part).
    Axes a file leaves out stay 0; missing values are filled from their neighbours in time.
    """
    path = Path(path)
    if not path.exists():
        raise KinematicsError(f"{path}: no such joint-angle file")
    mapping = mapping or {}
    rows = [r for r in csv.reader(path.read_text().splitlines()) if r and not r[0].startswith("#")]
    if len(rows) < 2:
        raise KinematicsError(f"{path}: needs a header row and at least one row of angles")
    header = [h.strip() for h in rows[0]]
    if header[0].lower() not in ("time", "t", "time_s"):
        raise KinematicsError(f"{path}: the first column must be 'time' (seconds), not {header[0]!r}")
    targets = []
    for col in header[1:]:
        name = mapping.get(col, col)
        bone, dot, axis = name.rpartition(".")
        if not dot:
            raise KinematicsError(f"{path}: column {col!r} is not <bone>.<axis> (axis x, y, z or loc_x, loc_y, loc_z)")
        bone = mapping.get(bone, bone)
        if axis not in AXES and axis not in LOCATION:
            raise KinematicsError(f"{path}: column {col!r}: axis {axis!r} is not x, y, z, loc_x, loc_y or loc_z")
        if bones is not None and bone not in bones:
            raise KinematicsError(f"{path}: column {col!r}: the rig has no bone {bone!r} "
                                  f"(give a mapping file, e.g. {col.rpartition('.')[0]},{bones[0]})")
        targets.append((bone, axis))
    data = np.empty((len(rows) - 1, len(header)))
    for i, r in enumerate(rows[1:]):
        if len(r) != len(header):
            raise KinematicsError(f"{path}: line {i + 2} has {len(r)} columns, the header {len(header)}")
        data[i] = [_float(path, v, header[k], i + 2) for k, v in enumerate(r)]
    t = data[:, 0]
    if np.isnan(t).any() or (np.diff(t) <= 0).any():
        raise KinematicsError(f"{path}: column 'time' must increase from row to row without gaps")
    angles: dict[str, np.ndarray] = {}
    location = None
    for k, (bone, axis) in enumerate(targets, 1):
        col = _fill_gaps(t, data[:, k], path, header[k])
        if axis in LOCATION:
            location = np.zeros((len(t), 3)) if location is None else location
            location[:, LOCATION[axis]] = col
        else:
            angles.setdefault(bone, np.zeros((len(t), 3)))[:, AXES[axis]] = np.radians(col)
    return t, angles, location


def _fill_gaps(t, v, path, column):
    ok = ~np.isnan(v)
    if not ok.any():
        raise KinematicsError(f"{path}: column {column!r} holds no numbers")
    return v if ok.all() else np.interp(t, t[ok], v[ok])


def write_joint_angles(path: Path, times, motion: Motion, bones: list[str] | None = None) -> Path:
    """A joint-angle CSV of ``motion`` (degrees), every bone's three axes and the root's location."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    bones = bones or motion.names
    idx = [motion.names.index(b) for b in bones]
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        root = motion.names[0]
        w.writerow(["time"] + [f"{b}.{a}" for b in bones for a in AXES] + [f"{root}.{a}" for a in LOCATION])
        deg = np.degrees(motion.angles[:, idx])
        for i, t in enumerate(times):
            w.writerow([f"{t:.6f}"] + [f"{x:.6f}" for x in deg[i].ravel()] + [f"{x:.6f}" for x in motion.location[i]])
    return path


@dataclass
class Tracks:
    """3D keypoint tracks: ``points`` (frames, parts, 3) with NaN where missing, ``score`` (frames, parts)."""

    parts: list[str]
    points: np.ndarray
    score: np.ndarray
    frames: np.ndarray  # the recording's frame numbers

    def renamed(self, mapping: dict[str, str]) -> "Tracks":
        return Tracks([mapping.get(p, p) for p in self.parts], self.points, self.score, self.frames)


def read_keypoints(path: Path, track: str | int | None = None) -> Tracks:
    """3D keypoints from a DeepLabCut 3D CSV, an anipose pose-3d CSV or a SLEAP HDF5 file (the layout is
    recognised)."""
    path = Path(path)
    if not path.exists():
        raise KinematicsError(f"{path}: no such keypoint file")
    if path.suffix.lower() in (".h5", ".hdf5", ".slp"):
        return read_sleap_h5(path, track)
    rows = [r for r in csv.reader(path.read_text().splitlines()) if r]
    if len(rows) < 2:
        raise KinematicsError(f"{path}: holds no keypoints")
    if rows[0][0].strip().lower() == "scorer":
        return _read_dlc(path, rows)
    return _read_anipose(path, rows)


def _read_dlc(path, rows):
    names = {r[0].strip().lower(): r for r in rows[:4]}
    if "bodyparts" not in names or "coords" not in names:
        raise KinematicsError(f"{path}: a DeepLabCut CSV needs header rows 'scorer', 'bodyparts' and 'coords'")
    parts_row, coords_row = names["bodyparts"], names["coords"]
    start = 1 + max(i for i, r in enumerate(rows[:4]) if r[0].strip().lower() in ("scorer", "bodyparts", "coords",
                                                                                  "individuals"))
    parts: list[str] = []
    cols: dict[tuple[str, str], int] = {}
    for k in range(1, len(parts_row)):
        p, c = parts_row[k].strip(), coords_row[k].strip().lower()
        if c not in ("x", "y", "z", "likelihood", "score"):
            raise KinematicsError(f"{path}: column {k + 1} ({p}): coordinate {c!r} is not x, y, z or likelihood")
        if p not in parts:
            parts.append(p)
        cols[(p, "score" if c == "likelihood" else c)] = k
    return _assemble(path, rows[start:], parts, cols, frame_col=0, first_line=start + 1)


def _read_anipose(path, rows):
    header = [h.strip() for h in rows[0]]
    parts, cols = [], {}
    for k, h in enumerate(header):
        p, _, c = h.rpartition("_")
        if c in ("x", "y", "z", "score") and p:
            if p not in parts:
                parts.append(p)
            cols[(p, c)] = k
    if not parts:
        raise KinematicsError(f"{path}: neither a DeepLabCut 3D CSV (rows scorer/bodyparts/coords) nor an anipose "
                              "CSV (columns <part>_x, <part>_y, <part>_z)")
    frame_col = header.index("fnum") if "fnum" in header else None
    return _assemble(path, rows[1:], parts, cols, frame_col, first_line=2, header=header)


def _assemble(path, rows, parts, cols, frame_col, first_line, header=None):
    for p in parts:
        for c in "xyz":
            if (p, c) not in cols:
                raise KinematicsError(f"{path}: bodypart {p!r} has no {c} column")
    n = len(rows)
    pts = np.full((n, len(parts), 3), np.nan)
    score = np.ones((n, len(parts)))
    frames = np.arange(n, dtype=float)
    for i, r in enumerate(rows):
        line = first_line + i

        def val(k):
            name = header[k] if header else f"column {k + 1}"
            return _float(path, r[k], name, line) if k < len(r) else np.nan

        if frame_col is not None:
            frames[i] = val(frame_col)
        for j, p in enumerate(parts):
            pts[i, j] = [val(cols[(p, c)]) for c in "xyz"]
            if (p, "score") in cols:
                s = val(cols[(p, "score")])
                score[i, j] = 0.0 if np.isnan(s) else s
    score[np.isnan(pts).any(axis=2)] = 0.0
    return Tracks(parts, pts, score, frames)


def read_sleap_h5(path: Path, track: str | int | None = None) -> Tracks:
    """3D keypoints from SLEAP's HDF5: an analysis file or sleap-anipose's triangulated ``points3d.h5``.

    SLEAP's analysis file (``sleap-convert --format analysis``, File > Export Analysis HDF5) is written
    for MATLAB, every array transposed: ``tracks`` is stored (tracks, coordinates, nodes, frames),
    ``point_scores`` (tracks, nodes, frames), ``track_occupancy`` (frames, tracks); ``node_names`` and
    ``track_names`` are byte strings. Its points are 2D (pixels in one camera), which cannot pose a
    3D rig: that is refused with a pointer to triangulation. sleap-anipose's ``points3d.h5`` holds
    ``tracks`` as (frames, tracks, nodes, 3), not transposed, without names or scores: its nodes are
    named by index (``0``, ``1``...; map them with a mapping file) unless the file also carries
    ``node_names``. ``track``: which animal (name or index); by default the one seen in most frames.
    """
    import h5py

    path = Path(path)
    try:
        with h5py.File(path, "r") as f:
            if "tracks" not in f:
                kind = "a SLEAP labels file (.slp)" if "metadata" in f or "frames" in f else "no 'tracks' dataset"
                raise KinematicsError(f"{path}: {kind}, not SLEAP analysis HDF5; export the analysis file from SLEAP "
                                      "(sleap-convert --format analysis) and triangulate it (anipose / sleap-anipose)")
            raw = np.asarray(f["tracks"][()], float)
            names = [n.decode() if isinstance(n, bytes) else str(n) for n in f["node_names"][()]] \
                if "node_names" in f else None
            tnames = [n.decode() if isinstance(n, bytes) else str(n) for n in f["track_names"][()]] \
                if "track_names" in f else None
            analysis = "track_occupancy" in f or "point_scores" in f
            scores = np.asarray(f["point_scores"][()], float) if "point_scores" in f else None
            occupancy = np.asarray(f["track_occupancy"][()], float) if "track_occupancy" in f else None
            span = np.asarray(f["frames"][()], int).ravel() if "frames" in f and f["frames"].ndim <= 1 else None
    except KinematicsError:
        raise
    except (OSError, KeyError, ValueError, TypeError) as exc:
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise KinematicsError(f"{path}: not a readable HDF5 file ({reason}); is it truncated? export it again "
                              "from SLEAP") from None
    if raw.ndim != 4:
        raise KinematicsError(f"{path}: 'tracks' has shape {raw.shape}; SLEAP writes 4 axes")
    if analysis:
        pts = raw.transpose(3, 0, 2, 1)  # stored (tracks, xy(z), nodes, frames) -> (frames, tracks, nodes, xy(z))
        if scores is not None:
            scores = scores.transpose(2, 0, 1)  # (tracks, nodes, frames) -> (frames, tracks, nodes)
        if occupancy is not None and occupancy.shape == (pts.shape[1], pts.shape[0]):
            occupancy = occupancy.T  # written untransposed by older SLEAP versions
    else:
        pts = raw  # sleap-anipose: (frames, tracks, nodes, 3) as it is
    dims = pts.shape[-1]
    if dims == 2:
        raise KinematicsError(f"{path}: SLEAP tracks in 2D (pixels in one camera) cannot pose a 3D rig; "
                              "triangulate the views first (anipose or sleap-anipose) and give the 3D file")
    if dims != 3:
        raise KinematicsError(f"{path}: 'tracks' holds {dims} coordinates per point; 3D keypoints need x, y, z")
    frames, ntracks, nodes, _ = pts.shape
    if names is None:
        names = [str(k) for k in range(nodes)]
    if len(names) != nodes:
        raise KinematicsError(f"{path}: {len(names)} node names for {nodes} nodes in 'tracks'")
    seen = ~np.isnan(pts).any(axis=3)  # (frames, tracks, nodes)
    if occupancy is not None and occupancy.shape == (frames, ntracks):
        seen &= occupancy[:, :, None] > 0
    if track is None:
        k = int(np.argmax(seen.any(axis=2).sum(axis=0)))
    elif isinstance(track, str) and tnames and track in tnames:
        k = tnames.index(track)
    else:
        try:
            k = int(track)
        except ValueError:
            raise KinematicsError(f"{path}: no track {track!r} (tracks: {', '.join(tnames or [])})") from None
        if not 0 <= k < ntracks:
            raise KinematicsError(f"{path}: no track {k}; the file has {ntracks}")
    p = np.where(seen[:, k, :, None], pts[:, k], np.nan)
    if scores is not None and scores.shape == (frames, ntracks, nodes):
        # SLEAP leaves the score empty (NaN) for points a person placed: those are certain.
        s = np.where(np.isnan(scores[:, k]), 1.0, scores[:, k])
    else:
        s = np.ones((frames, nodes))
    s = np.where(seen[:, k], s, 0.0)
    first = int(span[0]) if span is not None and len(span) == 2 else 0
    return Tracks(names, p, s, np.arange(first, first + frames, dtype=float))


def write_keypoints_dlc(path: Path, tracks: Tracks, scorer: str = "scant") -> Path:
    """A DeepLabCut 3D CSV (x, y, z, likelihood per bodypart; empty cells where a point is missing)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        k = len(tracks.parts)
        w.writerow(["scorer"] + [scorer] * 4 * k)
        w.writerow(["bodyparts"] + [p for p in tracks.parts for _ in range(4)])
        w.writerow(["coords"] + ["x", "y", "z", "likelihood"] * k)
        for i, fr in enumerate(tracks.frames):
            row = [str(int(fr))]
            for j in range(k):
                p = tracks.points[i, j]
                row += (["", "", ""] if np.isnan(p).any() else [f"{x:.6f}" for x in p]) + [f"{tracks.score[i, j]:.4f}"]
            w.writerow(row)
    return path


def frame_times(duration_s: float, fps: float, frames: int | None = None) -> np.ndarray:
    """The scene's frame times from 0: ``frames`` of them, or as many as fit in ``duration_s``."""
    n = frames if frames else int(np.floor(duration_s * fps + 1e-9)) + 1
    return np.arange(n) / fps


def resample_angles(times, angles: dict[str, np.ndarray], location, names: list[str], fps: float,
                    frames: int | None = None) -> Motion:
    """Joint angles sampled at the recording's times -> a :class:`Motion` at the scene's ``fps``.

    Linear interpolation of unwrapped angles (a turn through ±180° stays one turn); frames past the
    recording's end hold its last pose.
    """
    t = np.asarray(times, float) - times[0]
    ft = frame_times(t[-1], fps, frames)
    a = np.zeros((len(ft), len(names), 3))
    for b, v in angles.items():
        u = np.unwrap(v, axis=0)
        a[:, names.index(b)] = np.stack([np.interp(ft, t, u[:, k]) for k in range(3)], axis=1)
    loc = np.zeros((len(ft), 3)) if location is None else np.stack([np.interp(ft, t, location[:, k]) for k in range(3)], 1)
    return Motion(list(names), a, loc, fps)


def resample_tracks(tracks: Tracks, rate: float, fps: float, frames: int | None = None) -> Tracks:
    """Keypoints recorded at ``rate`` Hz -> the scene's ``fps``; a point is missing in a frame where either
    neighbouring sample is missing, and its score is the smaller of the two."""
    t = (tracks.frames - tracks.frames[0]) / rate
    ft = frame_times(t[-1], fps, frames)
    ft = np.minimum(ft, t[-1])
    hi = np.clip(np.searchsorted(t, ft, side="left"), 1, len(t) - 1) if len(t) > 1 else np.zeros(len(ft), int)
    if len(t) == 1:
        return Tracks(tracks.parts, np.repeat(tracks.points, len(ft), 0), np.repeat(tracks.score, len(ft), 0), ft * fps)
    lo = hi - 1
    w = ((ft - t[lo]) / (t[hi] - t[lo]))[:, None, None]
    exact_lo, exact_hi = w[..., 0] <= 1e-9, w[..., 0] >= 1 - 1e-9
    p = tracks.points[lo] * (1 - w) + tracks.points[hi] * w
    # Landing exactly on a sample uses that sample alone (a missing neighbour does not hide it).
    p = np.where(exact_lo[..., None], tracks.points[lo], np.where(exact_hi[..., None], tracks.points[hi], p))
    s = np.minimum(tracks.score[lo], tracks.score[hi])
    s = np.where(exact_lo, tracks.score[lo], np.where(exact_hi, tracks.score[hi], s))
    s = np.where(np.isnan(p).any(axis=2), 0.0, s)
    return Tracks(tracks.parts, p, s, np.arange(len(ft), dtype=float))
