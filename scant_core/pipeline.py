"""Processing stages on a project folder: what each needs, what it writes, and skipping what is done.

Stacking (``edof/``) is the first stage; masking, metadata and poses come
with later issues. The CLI (``scant process``), the scan runner's
processing-while-scanning queue and the add-on all call these functions.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from .config import ScanConfig, load_config
from .geometry import reference_slice
from .project import Manifest, ProjectPaths, parse_slice_name, write_image, write_json
from .stacking import StackOptions, StackResult, focus_stack, magnifications_for_stack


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


@dataclass
class ProcessSummary:
    stacked: list[str]
    skipped: list[str]
    failed: dict[str, str]


def process_project(root: Path, force: bool = False, progress=None) -> ProcessSummary:
    """Run every stage that exists on every complete view; views already done are skipped."""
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
        out = edof_paths(paths, view)
        if not force and out["edof"].is_file() and out["record"].is_file():
            done = json.loads(out["record"].read_text())
            if len(done.get("slices", [])) == len(recs):
                summary.skipped.append(view)
                continue
        try:
            stack_view(paths.root, config, view, recs)
            summary.stacked.append(view)
        except Exception as exc:  # noqa: BLE001 - reported per view, the others go on
            summary.failed[view] = str(exc).splitlines()[0]
    if progress:
        progress(len(by_view), len(by_view), "")
    return summary


def stacking_stage(root: Path, config: ScanConfig):
    """A processing-while-scanning stage: stack each view as soon as it is complete."""

    def stage(view: str, files: list[Path]) -> None:
        stack_view(root, config, view)

    return stage
