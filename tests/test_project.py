"""Project-folder naming, the manifest and image I/O errors."""

import numpy as np
import pytest

from scant_core.project import (
    Manifest,
    ProjectError,
    ProjectPaths,
    parse_slice_name,
    parse_view_name,
    read_image,
    slice_name,
    view_name,
    write_image,
)


def test_names_keep_sign_and_unit():
    assert view_name(45, 90) == "x+045.0_y+090.0"
    assert view_name(-30.0, 337.5) == "x-030.0_y+337.5"
    assert slice_name(-12.5) == "z-012.500"
    assert slice_name(3.25) == "z+003.250"
    assert parse_view_name("x-030.0_y+337.5") == (-30.0, 337.5)
    assert parse_slice_name("z-012.500.tif") == -12.5
    with pytest.raises(ValueError):
        parse_view_name("_x_00050_y_00080_")  # the reference scanner's unsigned names


def test_project_paths_name_every_file_of_the_contract(tmp_path):
    p, v = ProjectPaths(tmp_path), "x+045.0_y+090.0"
    rel = {
        p.config: "scan.yaml", p.manifest: "manifest.jsonl", p.scan_state: "scan_state.json",
        p.raw_image(v, "z-050.000"): f"raw/{v}/z-050.000.tif",
        p.edof_image(v): f"edof/{v}.tif", p.depth_map(v): f"edof/{v}.depth.png", p.edof_record(v): f"edof/{v}.json",
        p.mask(v): f"masks/{v}.png", p.mask_record(v): f"masks/{v}.json",
        p.cutout_png(v): f"cutouts/{v}.png", p.cutout_jpg(v): f"cutouts/{v}.jpg",
        p.cameras_json: "cameras/cameras.json", p.cameras_sfm: "cameras/cameras.sfm", p.colmap_dir: "cameras/colmap",
        p.refinement_json: "cameras/refinement.json",
        p.model_file("glb"): "model/specimen.glb", p.model_file(".obj"): "model/specimen.obj",
        p.reconstruction_json: "model/reconstruction.json", p.evaluation_json: "model/evaluation.json",
        p.report_html: "report/index.html", p.batch_log: "batch/log.jsonl", p.batch_done_dir: "batch/done",
        p.wing_texture(v, "left"): f"wings/{v}_left.png", p.measurements_csv: "measurements.csv",
        p.gt_edof(v): f"ground_truth/edof/{v}.png", p.gt_mask(v): f"ground_truth/masks/{v}.png",
        p.gt_silhouette(v): f"ground_truth/silhouettes/{v}.png",
    }
    for path, want in rel.items():
        assert p.relative(path) == want
    for view in ("x+000.0_y+090.0", "x+000.0_y+000.0"):
        write_image(p.edof_image(view), np.zeros((4, 4, 3), np.uint8))
    assert [f.stem for f in p.edof_images()] == ["x+000.0_y+000.0", "x+000.0_y+090.0"] and p.masks() == []


def test_manifest_survives_a_cut_last_line(tmp_path):
    m = Manifest(tmp_path / "manifest.jsonl")
    m.append({"view": "a", "slice": "z+000.000"})
    m.append({"view": "b", "slice": "z+000.000"})
    with open(m.path, "a") as fh:
        fh.write('{"view": "c", "sli')  # power cut mid-write
    assert [r["view"] for r in m.read()] == ["a", "b"]
    lines = m.path.read_text().splitlines()
    lines[1] = lines[1][:-3]  # damage in the middle of the file is not a power cut
    m.path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ProjectError, match=r"manifest.jsonl:2: not a JSON line"):
        m.read()


def test_images_round_trip_and_truncation_is_a_clear_error(tmp_path):
    img = (np.random.default_rng(0).random((40, 60, 3)) * 255).astype(np.uint8)
    p = write_image(tmp_path / "raw" / "v" / "z+000.000.tif", img)
    assert np.array_equal(read_image(p), img)
    assert not list(p.parent.glob(".*partial*"))  # no temporary left behind
    p16 = write_image(tmp_path / "a16.tif", (img.astype(np.uint16) * 257))
    assert read_image(p16).dtype == np.uint16
    cut = tmp_path / "cut.tif"
    cut.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 3])
    with pytest.raises(ProjectError, match=r"cut.tif: not a readable image \(truncated or corrupt\)"):
        read_image(cut)
    with pytest.raises(ProjectError, match="no such image"):
        read_image(tmp_path / "missing.tif")


def test_write_failure_names_the_file(tmp_path):
    blocker = tmp_path / "raw"
    blocker.write_text("a file where a folder should be")
    with pytest.raises((ProjectError, OSError)) as exc:
        write_image(blocker / "v" / "z+000.000.tif", np.zeros((4, 4, 3), np.uint8))
    assert "raw" in str(exc.value)
