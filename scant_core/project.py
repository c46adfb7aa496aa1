"""The project folder: the contract between every stage.

::

    <project>/
      scan.yaml                  the configuration used
      manifest.jsonl             one line per capture
      scan_state.json            how the last scan run ended
      raw/<view>/<slice>.tif     captures
      edof/<view>.tif            stacked (+ .depth.png, .json record)
      masks/<view>.png           masks (+ .json record)
      cutouts/<view>.png         RGBA cut-outs (+ .jpg on black)
      cameras/                   cameras.json, cameras.sfm, colmap/, refinement.json
      model/                     specimen.glb/.obj/.mtl/.png/.ply, reconstruction.json, evaluation.json
      report/index.html          the report
      batch/                     `scant batch`: done/<task>.json, log.jsonl
      ground_truth/              synthetic scans only

Every path of it comes from :class:`ProjectPaths`; no stage spells a folder
or file name itself.

View names keep sign and unit: ``x+045.0_y+090.0`` (degrees); slice names
the Z position in millimetres: ``z-050.000``. Files are written to a
temporary name and renamed, so an interrupted write never leaves a
truncated image under its real name.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

VIEW_RE = re.compile(r"^x(?P<x>[+-]\d{3}\.\d)_y(?P<y>[+-]\d{3}\.\d)$")
SLICE_RE = re.compile(r"^z(?P<z>[+-]\d{3}\.\d{3})$")


def view_name(x_deg: float, y_deg: float) -> str:
    return f"x{x_deg:+06.1f}_y{y_deg:+06.1f}"


def slice_name(z_mm: float) -> str:
    return f"z{z_mm:+08.3f}"


def parse_view_name(name: str) -> tuple[float, float]:
    m = VIEW_RE.match(name)
    if not m:
        raise ValueError(f"{name!r} is not a view name like x+045.0_y+090.0")
    return float(m["x"]), float(m["y"])


def parse_slice_name(name: str) -> float:
    m = SLICE_RE.match(Path(name).stem)
    if not m:
        raise ValueError(f"{name!r} is not a slice name like z-050.000.tif")
    return float(m["z"])


class ProjectError(RuntimeError):
    """A project-folder problem, worded as one line naming the path."""


@dataclass(frozen=True)
class ProjectPaths:
    root: Path

    @property
    def config(self) -> Path:
        return self.root / "scan.yaml"

    @property
    def manifest(self) -> Path:
        return self.root / "manifest.jsonl"

    @property
    def raw(self) -> Path:
        return self.root / "raw"

    def raw_image(self, view: str, slice_: str) -> Path:
        return self.raw / view / f"{slice_}.tif"

    @property
    def scan_state(self) -> Path:
        """How the last scan run ended, and the plan it pinned."""
        return self.root / "scan_state.json"

    # -- stacking: edof/

    @property
    def edof_dir(self) -> Path:
        return self.root / "edof"

    def edof_image(self, view: str) -> Path:
        """The stacked (EDOF) image of a view, in the frame of its reference slice."""
        return self.edof_dir / f"{view}.tif"

    def depth_map(self, view: str) -> Path:
        """Source slice per pixel of the EDOF image."""
        return self.edof_dir / f"{view}.depth.png"

    def edof_record(self, view: str) -> Path:
        """The per-stack record (slices, scores, reference, timings)."""
        return self.edof_dir / f"{view}.json"

    def edof_images(self) -> list[Path]:
        """Every EDOF image there is, sorted."""
        return sorted(self.edof_dir.glob("*.tif"))

    # -- masking: masks/, cutouts/

    @property
    def masks_dir(self) -> Path:
        return self.root / "masks"

    def mask(self, view: str) -> Path:
        return self.masks_dir / f"{view}.png"

    def mask_record(self, view: str) -> Path:
        """Threshold, coverage, warnings, timings, and the files the metadata stage tagged."""
        return self.masks_dir / f"{view}.json"

    def mask_silhouette(self, view: str) -> Path:
        """The mask grown into the fainter outline round it (MaskOptions.silhouette_fraction): a superset,
        what the poses and the visual hull read where it exists."""
        return self.masks_dir / f"{view}.silhouette.png"

    def masks(self) -> list[Path]:
        """Every view's mask there is, sorted (not the membranes' own labels, ``<view>.membrane.png``, nor
        the silhouettes, ``<view>.silhouette.png``)."""
        return sorted(p for p in self.masks_dir.glob("*.png") if not p.name.endswith((".membrane.png",
                                                                                    ".silhouette.png")))

    @property
    def cutouts_dir(self) -> Path:
        return self.root / "cutouts"

    def cutout_png(self, view: str) -> Path:
        """RGBA: the EDOF's colours, the mask as alpha."""
        return self.cutouts_dir / f"{view}.png"

    def cutout_jpg(self, view: str) -> Path:
        """The cut-out on black, for tools that ignore alpha."""
        return self.cutouts_dir / f"{view}.jpg"

    # -- poses: cameras/

    @property
    def cameras_dir(self) -> Path:
        return self.root / "cameras"

    @property
    def cameras_json(self) -> Path:
        return self.cameras_dir / "cameras.json"

    @property
    def cameras_sfm(self) -> Path:
        """Meshroom / AliceVision."""
        return self.cameras_dir / "cameras.sfm"

    @property
    def colmap_dir(self) -> Path:
        """COLMAP text model: cameras.txt, images.txt, points3D.txt."""
        return self.cameras_dir / "colmap"

    @property
    def refinement_json(self) -> Path:
        """What ``scant poses --refine`` estimated."""
        return self.cameras_dir / "refinement.json"

    @property
    def calibration_json(self) -> Path:
        """What ``scant calibrate`` measured from a board scan: every parameter, its uncertainty, residuals."""
        return self.root / "calibration" / "calibration.json"

    @property
    def selfcal_json(self) -> Path:
        """The full scanner model ``scant poses --self-calibrate`` estimated, with uncertainties."""
        return self.cameras_dir / "selfcal.json"

    # -- reconstruction: model/

    @property
    def model_dir(self) -> Path:
        return self.root / "model"

    def model_file(self, ext: str, name: str = "specimen") -> Path:
        """``model/specimen.<ext>``: glb, obj, mtl, png (the texture), ply."""
        return self.model_dir / f"{name}.{ext.lstrip('.')}"

    @property
    def reconstruction_json(self) -> Path:
        return self.model_dir / "reconstruction.json"

    @property
    def evaluation_json(self) -> Path:
        """Synthetic scans: the model and cameras against the ground truth."""
        return self.model_dir / "evaluation.json"

    # -- report/, batch/, the add-on's outputs

    @property
    def report_dir(self) -> Path:
        return self.root / "report"

    @property
    def report_html(self) -> Path:
        return self.report_dir / "index.html"

    @property
    def batch_dir(self) -> Path:
        return self.root / "batch"

    @property
    def batch_done_dir(self) -> Path:
        """``scant batch``: one record per finished task (its input hash and outputs)."""
        return self.batch_dir / "done"

    @property
    def batch_log(self) -> Path:
        return self.batch_dir / "log.jsonl"

    def wing_texture(self, view: str, name: str) -> Path:
        """The Blender add-on's wing-plane texture (an RGBA crop of a cut-out)."""
        return self.root / "wings" / f"{view}_{name}.png"

    @property
    def measurements_csv(self) -> Path:
        """The Blender add-on's measurements (appended)."""
        return self.root / "measurements.csv"

    def relative(self, path: Path) -> str:
        """A project path as the records write it: relative to the root."""
        return str(Path(path).relative_to(self.root))

    @property
    def ground_truth(self) -> Path:
        return self.root / "ground_truth"

    def gt_edof(self, view: str) -> Path:
        return self.ground_truth / "edof" / f"{view}.png"

    @property
    def gt_masks_dir(self) -> Path:
        return self.ground_truth / "masks"

    def gt_mask(self, view: str) -> Path:
        """What a perfect mask is: 255 where the specimen covers at least half of the pixel."""
        return self.gt_masks_dir / f"{view}.png"

    @property
    def gt_silhouettes_dir(self) -> Path:
        return self.ground_truth / "silhouettes"

    def gt_silhouette(self, view: str) -> Path:
        """A superset of the specimen's image: 255 where any of 2 x 2 rays a pixel hits it (the visual
        hull's, the poses' and the texture's ground-truth input)."""
        return self.gt_silhouettes_dir / f"{view}.png"

    def gt_labels(self, view: str) -> Path:
        """Segment label of the nearest surface per pixel (index into specimen.json labels; 255 = none)."""
        return self.ground_truth / "labels" / f"{view}.png"

    def gt_depth(self, view: str) -> Path:
        return self.ground_truth / "depth" / f"{view}.npy"

    @property
    def gt_mesh(self) -> Path:
        return self.ground_truth / "specimen.ply"

    @property
    def gt_specimen(self) -> Path:
        """Segment names, joints and parameters of the synthetic specimen."""
        return self.ground_truth / "specimen.json"

    @property
    def gt_cameras(self) -> Path:
        return self.ground_truth / "cameras.json"

    @property
    def gt_scanner(self) -> Path:
        """The synthetic scanner's true imperfections (all zero for the ideal gimbal)."""
        return self.ground_truth / "scanner.json"


def _tmp_for(path: Path) -> Path:
    return path.with_name(f".{path.stem}.partial{path.suffix}")


EIGHT_BIT_SUFFIXES = (".jpg", ".jpeg", ".bmp", ".webp")  # formats OpenCV writes at 8 bits only


def write_image(path: Path, rgb: np.ndarray, params: list[int] | None = None) -> Path:
    """Write an RGB, RGBA or single-channel image atomically; a clear error when it fails.

    TIFFs are written uncompressed: ten times faster to write and four times
    faster to read than LZW, which matters for thousands of raw captures.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_for(path)
    if rgb.ndim == 2:
        data = rgb
    else:
        data = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR if rgb.shape[2] == 3 else cv2.COLOR_RGBA2BGRA)
    if data.dtype == np.uint16 and path.suffix.lower() in EIGHT_BIT_SUFFIXES:
        # OpenCV would saturate 16-bit values into 8 bits (a white picture); the top byte, rounded.
        data = ((data.astype(np.uint32) + 128) // 257).astype(np.uint8)
    if params is None:
        params = [cv2.IMWRITE_TIFF_COMPRESSION, 1] if path.suffix.lower() in (".tif", ".tiff") else []
    try:
        ok = cv2.imwrite(str(tmp), data, params)
    except cv2.error as exc:  # pragma: no cover - codec errors are rare
        ok = False
        detail = str(exc).strip().splitlines()[-1]
    else:
        detail = ""
    if not ok:
        tmp.unlink(missing_ok=True)
        free = _free_bytes(path.parent)
        hint = "the disk is full: free space and resume" if free is not None and free < 64 * 2**20 else \
            "check that the folder is writable"
        raise ProjectError(f"{path}: could not write image ({detail or hint})")
    os.replace(tmp, path)
    return path


def read_image(path: Path, bgr: bool = False) -> np.ndarray:
    """Read an image as RGB (``bgr``: in OpenCV's stored order, unswapped); a truncated or
    unreadable file is a one-line error."""
    from .rawimage import RawDecodeError, decode_raw, is_raw

    if is_raw(path):  # camera RAW: linear 16-bit RGB (rawimage.py)
        if not Path(path).exists():
            raise ProjectError(f"{path}: no such image")
        try:
            rgb = decode_raw(path)
        except RawDecodeError as exc:
            raise ProjectError(str(exc)) from None
        return cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR) if bgr else rgb
    data = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if data is None:
        if not Path(path).exists():
            raise ProjectError(f"{path}: no such image")
        raise ProjectError(f"{path}: not a readable image (truncated or corrupt); re-capture or remove it")
    if data.ndim == 3 and not bgr:
        data = cv2.cvtColor(data, cv2.COLOR_BGR2RGB if data.shape[2] == 3 else cv2.COLOR_BGRA2RGBA)
    return data


def write_json(path: Path, obj) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_for(path)
    tmp.write_text(json.dumps(obj, indent=1), encoding="utf-8")
    os.replace(tmp, path)
    return path


def _free_bytes(folder: Path) -> int | None:
    try:
        st = os.statvfs(folder)
    except OSError:
        return None
    return st.f_bavail * st.f_frsize


class Manifest:
    """``manifest.jsonl``: one JSON line per capture, appended and synced as it happens."""

    def __init__(self, path: Path):
        self.path = Path(path)

    def append(self, record: dict) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path, "a", encoding="utf-8") as fh:
            fh.write(json.dumps(record, sort_keys=True) + "\n")
            fh.flush()
            os.fsync(fh.fileno())

    def rewrite(self, records: list[dict]) -> None:
        """Replace the manifest atomically (used by resume to drop entries whose files are gone)."""
        tmp = self.path.with_name(self.path.name + ".partial")
        with open(tmp, "w", encoding="utf-8") as fh:
            for rec in records:
                fh.write(json.dumps(rec, sort_keys=True) + "\n")
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, self.path)

    def read(self) -> list[dict]:
        if not self.path.exists():
            return []
        records = []
        lines = self.path.read_text(encoding="utf-8").splitlines()
        for lineno, line in enumerate(lines, 1):
            if not line.strip():
                continue
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError:
                # A crash can cut the last line short; anything else is damage.
                if lineno == len(lines):
                    break
                raise ProjectError(f"{self.path}:{lineno}: not a JSON line; repair or remove it") from None
        return records
