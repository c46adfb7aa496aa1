"""Processing stages on a project folder: what each needs, what it writes, and skipping what is done.

Per view: stacking (``raw/`` -> ``edof/``), then masking and metadata
(``edof/`` -> ``masks/``, ``cutouts/``, EXIF in both). Poses come with a
later issue. The CLI (``scant process``), the scan runner's
processing-while-scanning queue and the add-on all call these functions.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from .config import ScanConfig, load_config
from .geometry import reference_slice
from .project import Manifest, ProjectPaths, parse_slice_name, write_image, write_json
from .stacking import StackOptions, StackResult, focus_stack, magnifications_for_stack

STAGES = ("stack", "mask")


def edof_paths(paths: ProjectPaths, view: str) -> dict[str, Path]:
    base = paths.root / "edof"
    return {"edof": base / f"{view}.tif", "depth": base / f"{view}.depth.png", "record": base / f"{view}.json"}


def stack_options(config: ScanConfig, records: list[dict]) -> tuple[StackOptions, list[Path]]:
    """Options for one view's stack from the scan geometry and where the slider really was."""
    records = sorted(records, key=lambda r: r["z_mm"])
    z_ref = reference_slice(config)
    ref = min(range(len(records)), key=lambda i: abs(records[i]["z_mm"] - z_ref))
    pupil = config.hardware.geometry.pupil_distance
    dists = [pupil.at(r.get("z_actual_mm", r["z_mm"])) for r in records]
    st = config.stacking
    opts = StackOptions(
        drop_blurred=st.drop_blurred_slices,
        sharpness_threshold=None if st.sharpness_threshold == "auto" else float(st.sharpness_threshold),
        reference=ref,
        # Calibrated geometry gives each slice's magnification exactly; a guessed one does not.
        magnifications=magnifications_for_stack(config.camera.focus_distance_mm, dists, ref)
        if config.hardware.geometry.calibrated else None,
    )
    return opts, [Path(r["file"]) for r in records]


def stack_view(root: Path, config: ScanConfig, view: str, records: list[dict] | None = None) -> StackResult:
    """Stack one view of a project into edof/<view>.tif (+ depth map and record)."""
    paths = ProjectPaths(Path(root))
    if records is None:
        records = [r for r in Manifest(paths.manifest).read() if r["view"] == view]
    opts, files = stack_options(config, records)
    result = focus_stack([paths.root / f for f in files], opts)
    out = edof_paths(paths, view)
    write_image(out["edof"], result.edof)
    write_image(out["depth"], result.depth)
    rec = result.record()
    rec["view"] = view
    rec["slices_z_mm"] = [parse_slice_name(f.name) for f in files]
    write_json(out["record"], rec)
    return result


def mask_paths(paths: ProjectPaths, view: str) -> dict[str, Path]:
    return {"mask": paths.root / "masks" / f"{view}.png", "record": paths.root / "masks" / f"{view}.json",
            "cutout": paths.root / "cutouts" / f"{view}.png", "cutout_jpg": paths.root / "cutouts" / f"{view}.jpg"}


def mask_source(paths: ProjectPaths, view: str) -> Path:
    """The EDOF image of a view; on a synthetic scan without stacking, its ground-truth EDOF."""
    edof = edof_paths(paths, view)["edof"]
    if edof.is_file() or not paths.gt_edof(view).is_file():
        return edof
    return paths.gt_edof(view)


def mask_view(root: Path, config: ScanConfig, view: str, records: list[dict] | None = None) -> dict:
    """Mask one view's EDOF image into masks/, cutouts/ (RGBA + black JPEG), then tag both with EXIF."""
    from .masking import MaskOptions, mask_image, write_cutouts
    from .metadata import CameraMetadata, write_metadata
    from .project import read_image

    paths = ProjectPaths(Path(root))
    src = mask_source(paths, view)
    image = read_image(src)
    result = mask_image(image, MaskOptions.from_config(config.masking))
    out = mask_paths(paths, view)
    write_image(out["mask"], result.mask)
    write_cutouts(image, result.mask, out["cutout"], out["cutout_jpg"], config.masking.jpeg_quality)
    tagged = []
    if config.metadata.write_exif:
        if records is None:
            records = [r for r in Manifest(paths.manifest).read() if r["view"] == view]
        exposure = records[0].get("exposure_us") if records else None
        gain = records[0].get("gain_db") if records else None
        meta = CameraMetadata.from_camera(config.camera, exposure, gain)
        tagged = [f for f in (src if src.parent.name == "edof" else None, out["cutout"], out["cutout_jpg"]) if f]
        write_metadata(tagged, meta, config.metadata.extra)
    rec = {"view": view, "source": str(src.relative_to(paths.root)), **result.record(),
           "tagged": [str(f.relative_to(paths.root)) for f in tagged]}
    # The record goes last: a view counts as masked only once its files and tags are complete.
    write_json(out["record"], rec)
    return rec


@dataclass
class ProcessSummary:
    stacked: list[str]
    skipped: list[str]
    failed: dict[str, str]
    masked: list[str] = field(default_factory=list)
    warnings: dict[str, list[str]] = field(default_factory=dict)


def _stack_done(paths: ProjectPaths, view: str, n: int) -> bool:
    out = edof_paths(paths, view)
    if not (out["edof"].is_file() and out["record"].is_file()):
        return False
    return len(json.loads(out["record"].read_text()).get("slices", [])) == n


def _mask_done(paths: ProjectPaths, view: str) -> bool:
    out = mask_paths(paths, view)
    if not out["record"].is_file() or not out["mask"].is_file():
        return False
    src = mask_source(paths, view)
    # A newer EDOF (re-stacked) makes the mask stale.
    return not src.is_file() or src.stat().st_mtime <= out["record"].stat().st_mtime


def process_project(root: Path, force: bool = False, progress=None, stages: tuple[str, ...] = STAGES
                    ) -> ProcessSummary:
    """Run every stage on every complete view; what is already done is skipped."""
    paths = ProjectPaths(Path(root))
    config = load_config(paths.config)
    n_slices = len(config.slices())
    by_view: dict[str, list[dict]] = {}
    for r in Manifest(paths.manifest).read():
        by_view.setdefault(r["view"], []).append(r)
    summary = ProcessSummary([], [], {})
    for i, (view, recs) in enumerate(by_view.items()):
        if progress:
            progress(i, len(by_view), view)
        if len(recs) < n_slices:
            summary.failed[view] = f"only {len(recs)} of {n_slices} slices captured; finish the scan first"
            continue
        try:
            did = False
            if "stack" in stages and config.stacking.enabled:
                if force or not _stack_done(paths, view, len(recs)):
                    stack_view(paths.root, config, view, recs)
                    summary.stacked.append(view)
                    did = True
            if "mask" in stages and config.masking.enabled:
                if force or did or not _mask_done(paths, view):
                    rec = mask_view(paths.root, config, view, recs)
                    summary.masked.append(view)
                    if rec["warnings"]:
                        summary.warnings[view] = rec["warnings"]
                    did = True
            if not did:
                summary.skipped.append(view)
        except Exception as exc:  # noqa: BLE001 - reported per view, the others go on
            summary.failed[view] = str(exc).splitlines()[0]
    if progress:
        progress(len(by_view), len(by_view), "")
    return summary


def view_stages(root: Path, config: ScanConfig):
    """Processing while scanning: each complete view is stacked, then masked and tagged."""

    def stage(view: str, files: list[Path]) -> None:
        if config.stacking.enabled:
            stack_view(root, config, view)
        if config.masking.enabled:
            mask_view(root, config, view)

    return stage


def stacking_stage(root: Path, config: ScanConfig):
    """A processing-while-scanning stage: stack each view as soon as it is complete."""

    def stage(view: str, files: list[Path]) -> None:
        stack_view(root, config, view)

    return stage
