"""Camera metadata written with exiftool and read back by exiftool; masking, then the metadata stage, in `scant process`."""

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from scant_core.config import ScanConfig
from scant_core.metadata import CameraMetadata, MetadataError, focal_length_35mm, read_metadata, write_metadata
from scant_core.project import ProjectPaths, write_image

ROOT = Path(__file__).resolve().parents[1]
# The venv running the tests (`make test-latest` runs them from .venv-latest).
SCANT = str(Path(sys.executable).with_name("scant"))


@pytest.fixture()
def camera():
    cam = ScanConfig().camera
    cam.make, cam.model, cam.serial = "FLIR", "Blackfly S BFS-U3-200S6C", "22334455"
    cam.lens_make, cam.lens_model = "Computar", "MLM3X-MP 0.3-1X"
    cam.focal_length_mm, cam.sensor_width_mm, cam.sensor_height_mm = 35.0, 13.1, 8.8
    cam.width_px, cam.height_px = 5472, 3648
    cam.exposure_us, cam.gain_db, cam.aperture_f = 125000.0, 6.0, 11.0
    return cam


@pytest.mark.parametrize("suffix", [".tif", ".png", ".jpg"])
def test_exiftool_reads_back_every_field(tmp_path, camera, suffix):
    img = np.full((60, 80, 4 if suffix == ".png" else 3), 120, np.uint8)
    f = write_image(tmp_path / f"view{suffix}", img)
    write_metadata([f], CameraMetadata.from_camera(camera), {"XMP-dc:Creator": "museum scan"})
    tags = read_metadata(f)
    assert tags["IFD0:Make"] == "FLIR" and tags["IFD0:Model"] == "Blackfly S BFS-U3-200S6C"
    assert str(tags["ExifIFD:SerialNumber"]) == "22334455" and str(tags["XMP-aux:SerialNumber"]) == "22334455"
    assert tags["ExifIFD:LensMake"] == "Computar" and tags["ExifIFD:LensModel"] == "MLM3X-MP 0.3-1X"
    assert tags["ExifIFD:FocalLength"] == 35
    # FocalLengthIn35mmFormat = floor(36 f / sensor width), the reference scanner's formula.
    assert tags["ExifIFD:FocalLengthIn35mmFormat"] == math.floor(36 * 35.0 / 13.1) == 96
    assert tags["ExifIFD:ExposureTime"] == pytest.approx(0.125) and tags["ExifIFD:FNumber"] == 11
    assert tags["ExifIFD:ISO"] == round(100 * 10 ** (6 / 20))  # 6 dB of gain: twice ISO 100
    # Pixel pitch on the focal plane gives the sensor width back: 5472 px / 13.1 mm.
    assert tags["ExifIFD:FocalPlaneResolutionUnit"] == 3
    assert 10 * 5472 / tags["ExifIFD:FocalPlaneXResolution"] == pytest.approx(13.1, rel=1e-4)
    assert tags["XMP-dc:Creator"] == "museum scan"
    assert json.loads(tags["XMP-dc:Description"])["sensor_width_mm"] == 13.1


def test_focal_length_35mm_follows_the_formula():
    assert focal_length_35mm(35, 13.1) == 96 and focal_length_35mm(50, 36) == 50 and focal_length_35mm(12, 7.2) == 60


def test_a_missing_file_is_named(tmp_path, camera):
    with pytest.raises(MetadataError, match="nothere.tif: no such image"):
        write_metadata([tmp_path / "nothere.tif"], CameraMetadata.from_camera(camera))


@pytest.fixture(scope="module")
def processed(tmp_path_factory):
    """A small synthetic scan, stacked and masked by `scant process`."""
    from scant_core.synthetic.demo import demo_config
    from scant_core.synthetic.scan import render_synthetic_scan

    out = tmp_path_factory.mktemp("proc")
    cfg = demo_config(quick=True, seed=11, scene="arthropod")
    cfg.scan.x = {"min_deg": 0.0, "max_deg": 0.0, "step_deg": 10.0}
    cfg.scan.y = {"min_deg": 30.0, "max_deg": 210.0, "step_deg": 180.0}
    render_synthetic_scan(cfg, out, workers=2)
    run = subprocess.run([SCANT, "process", str(out)], capture_output=True, text=True)
    assert run.returncode == 0, run.stdout + run.stderr
    return out, cfg, run.stdout + run.stderr


def test_process_masks_every_view_and_tags_edof_and_cutouts(processed):
    out, cfg, log = processed
    assert "2 masked and tagged" in " ".join(log.split())
    serials = set()
    paths = ProjectPaths(out)
    for view in ("x+000.0_y+030.0", "x+000.0_y+210.0"):
        for f in (paths.edof_image(view), paths.cutout_png(view), paths.cutout_jpg(view)):
            tags = read_metadata(f)
            assert tags["IFD0:Model"] == cfg.camera.model
            assert tags["ExifIFD:ExposureTime"] == pytest.approx(cfg.camera.exposure_us / 1e6)
            serials.add(str(tags["ExifIFD:SerialNumber"]))
        rec = json.loads(paths.mask_record(view).read_text())
        assert len(rec["tagged"]) == 3 and 0.01 < rec["coverage"] < 0.5
    assert serials == {cfg.camera.serial}  # one body serial across the scan: shared intrinsics


def test_process_skips_views_already_done_and_redoes_stale_masks(processed):
    out, _, _ = processed
    view = "x+000.0_y+030.0"
    mask = ProjectPaths(out).mask(view)
    before = mask.stat().st_mtime_ns
    run = subprocess.run([SCANT, "process", str(out)], capture_output=True, text=True)
    assert run.returncode == 0 and "2 already done" in " ".join((run.stdout + run.stderr).split())
    assert mask.stat().st_mtime_ns == before
    # A re-stacked EDOF makes its mask stale.
    edof = ProjectPaths(out).edof_image(view)
    edof.touch()
    run = subprocess.run([SCANT, "process", str(out)], capture_output=True, text=True)
    assert "1 masked and tagged" in " ".join((run.stdout + run.stderr).split()) and mask.stat().st_mtime_ns != before


def test_masking_leaves_the_edof_alone_and_the_metadata_stage_tags_it(processed):
    from scant_core.pipeline import mask_view, stack_view, tag_view

    out, cfg, _ = processed
    paths, view = ProjectPaths(out), "x+000.0_y+210.0"
    stack_view(out, cfg, view)
    stacked = paths.edof_image(view).read_bytes()
    assert "IFD0:Model" not in read_metadata(paths.edof_image(view))
    rec = mask_view(out, cfg, view)
    assert paths.edof_image(view).read_bytes() == stacked  # masking only reads the EDOF
    assert "tagged" not in rec and "tagged" not in json.loads(paths.mask_record(view).read_text())
    assert "IFD0:Model" not in read_metadata(paths.cutout_png(view))
    result = tag_view(out, cfg, view)
    assert result.tagged == [paths.edof_image(view), paths.cutout_png(view), paths.cutout_jpg(view)]
    assert paths.edof_image(view).read_bytes() != stacked
    for f in result.tagged:
        assert read_metadata(f)["IFD0:Model"] == cfg.camera.model
    assert json.loads(paths.mask_record(view).read_text())["tagged"] == [paths.relative(f) for f in result.tagged]


def test_a_view_without_its_edof_is_not_masked_from_the_ground_truth(processed, tmp_path):
    """Masking reads the stacking stage's EDOF only: with it missing, a synthetic view is refused with
    the stage named (it used to be masked from ground_truth/edof, hiding the skipped stack), and
    neither the metadata stage nor `scant process` touches the truth."""
    import shutil

    from scant_core.pipeline import mask_view, tag_files
    from scant_core.project import ProjectError

    src, cfg, _ = processed
    out = tmp_path / "copy"
    shutil.copytree(src, out)
    paths, view = ProjectPaths(out), "x+000.0_y+030.0"
    paths.edof_image(view).unlink()
    truth = paths.gt_edof(view).read_bytes()
    with pytest.raises(ProjectError, match=rf"no EDOF for view {re.escape(view)} \(edof/{re.escape(view)}\.tif\); "
                       rf"run `scant process {re.escape(str(out))}` first"):
        mask_view(out, cfg, view)
    assert not any(paths.ground_truth in f.parents for f in tag_files(paths, view))
    # The command the message names runs the skipped stage: the view is stacked again, then masked from it.
    run = subprocess.run([SCANT, "process", str(out)], capture_output=True, text=True)
    assert run.returncode == 0, run.stdout + run.stderr
    assert json.loads(paths.mask_record(view).read_text())["source"] == paths.relative(paths.edof_image(view))
    assert paths.gt_edof(view).read_bytes() == truth
