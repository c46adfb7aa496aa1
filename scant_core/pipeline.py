"""Processing stages on a project folder: what each needs, what it writes, and skipping what is done.

Per view: stacking (``raw/`` -> ``edof/``), masking (``edof/`` -> ``masks/``,
``cutouts/``; the EDOF is only read), then camera metadata (EXIF/XMP written
into the EDOF image and both cut-outs, listed in ``masks/<view>.json``). Every
path comes from :class:`~scant_core.project.ProjectPaths`. The CLI (``scant
process``), the batch runner, the scan runner's processing-while-scanning
queue and the add-on all call these functions.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

from .config import ScanConfig, load_config
from .geometry import reference_slice
from .project import Manifest, ProjectError, ProjectPaths, parse_slice_name, write_image, write_json
from .stacking import StackOptions, StackResult, focus_stack, magnifications_for_stack

STAGES = ("stack", "mask", "metadata")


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
    write_image(paths.edof_image(view), result.edof)
    write_image(paths.depth_map(view), result.depth)
    rec = result.record()
    for s in rec["slices"]:  # relative to the project, as the manifest names them: the folder can move
        src = paths.root / files[s["index"]]
        s["source"] = paths.relative(src) if src.is_relative_to(paths.root) else str(src)
    rec["view"] = view
    rec["slices_z_mm"] = [parse_slice_name(f.name) for f in files]
    write_json(paths.edof_record(view), rec)
    return result


def mask_source(paths: ProjectPaths, view: str) -> Path:
    """The EDOF image a view is masked from: ``edof/<view>.tif``, the stacking stage's (or one put
    there with stacking off). Never the synthetic scanner's ground truth: a missing stack is named."""
    return paths.edof_image(view)


def mask_view(root: Path, config: ScanConfig, view: str) -> dict:
    """Mask one view's EDOF image into masks/ and cutouts/ (RGBA + black JPEG); the EDOF is only read."""
    from .masking import MaskOptions, mask_image, write_cutouts
    from .project import read_image

    paths = ProjectPaths(Path(root))
    src = mask_source(paths, view)
    if not src.is_file():
        off = "" if config.stacking.enabled else " (stacking is off in scan.yaml: turn it on, or put the EDOF there)"
        raise ProjectError(f"{paths.root}: no EDOF for view {view} ({paths.relative(src)}); run `scant process "
                           f"{paths.root}` first{off}")
    image = read_image(src)
    result = mask_image(image, MaskOptions.from_config(config.masking, config.camera))  # its tone curve too
    write_image(paths.mask(view), result.mask)
    # The transparent membrane's own label (the wing-plane tool's proposal), only where one was found;
    # a stale one from an earlier run goes.
    membrane = paths.masks_dir / f"{view}.membrane.png"
    if result.membrane is not None:
        write_image(membrane, result.membrane)
    else:
        membrane.unlink(missing_ok=True)
    # The superset the poses and the hull read (a stale one goes too).
    silhouette = paths.mask_silhouette(view)
    if result.silhouette is not None:
        write_image(silhouette, result.silhouette)
    else:
        silhouette.unlink(missing_ok=True)
    write_cutouts(image, result.mask, paths.cutout_png(view), paths.cutout_jpg(view), config.masking.jpeg_quality)
    rec = {"view": view, "source": paths.relative(src), **result.record()}
    if result.membrane is not None:
        rec["membrane"] = paths.relative(membrane)
    if result.silhouette is not None:
        rec["silhouette"] = paths.relative(silhouette)
    # The record goes last: a view counts as masked only once its files are complete.
    write_json(paths.mask_record(view), rec)
    return rec


def tag_files(paths: ProjectPaths, view: str) -> list[Path]:
    """What the metadata stage writes into: the view's EDOF image (``edof/<view>.tif``) and both
    cut-outs. Nothing under ``ground_truth/`` is ever among them: the truth is never rewritten."""
    return [mask_source(paths, view), paths.cutout_png(view), paths.cutout_jpg(view)]


@dataclass
class TagResult:
    view: str
    tagged: list[Path]  # the files that now carry the camera's metadata; none when metadata.write_exif is off
    seconds: float


def tag_view(root: Path, config: ScanConfig, view: str, records: list[dict] | None = None) -> TagResult:
    """The metadata stage, after masking: the camera's EXIF/XMP into a view's EDOF image and cut-outs.

    Its options are ``config.metadata`` (``write_exif``, ``extra``) and the camera; exposure and gain
    come from the view's first capture in the manifest (``records``, read from it when not given).
    All files are tagged in one exiftool run, which writes each to a temporary copy and renames it;
    then the list goes into ``masks/<view>.json`` as ``tagged``, last: a view counts as tagged once
    its mask record says so.
    """
    from .metadata import CameraMetadata, write_metadata

    t0 = time.perf_counter()
    paths = ProjectPaths(Path(root))
    record = paths.mask_record(view)
    try:
        rec = json.loads(record.read_text())
    except FileNotFoundError:
        raise ProjectError(f"{record}: no mask record; mask the view before writing its metadata") from None
    tagged: list[Path] = []
    if config.metadata.write_exif:
        if records is None:
            records = [r for r in Manifest(paths.manifest).read() if r["view"] == view]
        exposure = records[0].get("exposure_us") if records else None
        gain = records[0].get("gain_db") if records else None
        meta = CameraMetadata.from_camera(config.camera, exposure, gain)
        tagged = tag_files(paths, view)
        write_metadata(tagged, meta, config.metadata.extra)
    rec["tagged"] = [paths.relative(f) for f in tagged]
    write_json(record, rec)
    return TagResult(view, tagged, time.perf_counter() - t0)


@dataclass
class ProcessSummary:
    stacked: list[str]
    skipped: list[str]
    failed: dict[str, str]
    masked: list[str] = field(default_factory=list)
    warnings: dict[str, list[str]] = field(default_factory=dict)
    tagged: list[str] = field(default_factory=list)


def _stack_done(paths: ProjectPaths, view: str, n: int) -> bool:
    edof, record = paths.edof_image(view), paths.edof_record(view)
    if not (edof.is_file() and record.is_file()):
        return False
    return len(json.loads(record.read_text()).get("slices", [])) == n


def _mask_done(paths: ProjectPaths, view: str) -> bool:
    record = paths.mask_record(view)
    if not record.is_file() or not paths.mask(view).is_file():
        return False
    src = mask_source(paths, view)
    # A newer EDOF (re-stacked) makes the mask stale. The metadata stage rewrites the EDOF, but
    # rewrites this record after it.
    return not src.is_file() or src.stat().st_mtime <= record.stat().st_mtime


def _tag_done(paths: ProjectPaths, view: str, config: ScanConfig) -> bool:
    try:
        rec = json.loads(paths.mask_record(view).read_text())
    except (OSError, ValueError):
        return False
    return "tagged" in rec and (bool(rec["tagged"]) or not config.metadata.write_exif)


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
                    rec = mask_view(paths.root, config, view)
                    summary.masked.append(view)
                    if rec["warnings"]:
                        summary.warnings[view] = rec["warnings"]
                    did = True
            # Metadata follows masking: it tags the cut-outs and records what it tagged in the mask record.
            if "metadata" in stages and config.masking.enabled:
                if force or did or not _tag_done(paths, view, config):
                    tag_view(paths.root, config, view, recs)
                    summary.tagged.append(view)
                    did = True
            if not did:
                summary.skipped.append(view)
        except Exception as exc:  # noqa: BLE001 - reported per view, the others go on
            summary.failed[view] = str(exc).splitlines()[0]
    if progress:
        progress(len(by_view), len(by_view), "")
    return summary


def view_stages(root: Path, config: ScanConfig):
    """Processing while scanning: each complete view is stacked, masked, then its camera metadata written."""

    def stage(view: str, files: list[Path]) -> None:
        if config.stacking.enabled:
            stack_view(root, config, view)
        if config.masking.enabled:
            mask_view(root, config, view)
            tag_view(root, config, view)

    return stage


def stacking_stage(root: Path, config: ScanConfig):
    """A processing-while-scanning stage: stack each view as soon as it is complete."""

    def stage(view: str, files: list[Path]) -> None:
        stack_view(root, config, view)

    return stage
