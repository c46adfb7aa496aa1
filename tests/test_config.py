"""Scan configuration: YAML round trip, one-line errors naming file and key, reference import."""

from pathlib import Path

import pytest
import yaml

from scant_core.config import (
    SCHEMA_VERSION,
    ConfigError,
    ScanConfig,
    config_to_dict,
    load_config,
    save_config,
)
from scant_core.reference_config import import_reference_config


def write_yaml(path: Path, doc) -> Path:
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def test_default_config_round_trips(tmp_path):
    cfg = ScanConfig()
    path = save_config(cfg, tmp_path / "scan.yaml")
    again = load_config(path)
    assert again == cfg
    assert again.schema_version == SCHEMA_VERSION


def test_edited_config_round_trips_with_every_section(tmp_path):
    cfg = ScanConfig(project_name="beetle_017")
    cfg.camera.exposure_us = 12345.0
    cfg.camera.white_balance.red = 1.58
    cfg.hardware.z.serial_number = "00123456"
    cfg.scan.y = {"min_deg": 0, "max_deg": 360, "step_deg": 18}
    cfg.stacking.sharpness_threshold = 12.5
    cfg.metadata.extra = {"Artist": "museum"}
    path = save_config(cfg, tmp_path / "scan.yaml")
    again = load_config(path)
    assert again == cfg
    assert again.hardware.z.serial_number == "00123456"
    assert len(again.scan.y.values(wrap_full_turn=True)) == 20  # 360 deg is not photographed twice


def _doc_with(path_keys, value):
    doc = config_to_dict(ScanConfig())
    node = doc
    for k in path_keys[:-1]:
        node = node[k]
    node[path_keys[-1]] = value
    return doc


@pytest.mark.parametrize(
    "keys, value, expect_key, expect_text",
    [
        (("scan", "z", "step_mm"), -1.0, "scan.z.step_mm", "greater than 0"),
        (("scan", "x", "step_deg"), 0, "scan.x.step_deg", "greater than 0"),
        (("camera", "gain_db"), 99.0, "camera.gain_db", "less than or equal to 48"),
        (("hardware", "x", "microsteps"), 3, "hardware.x.microsteps", "one of 1, 2, 4, 8"),
        (("hardware", "z", "current_ma"), 0, "hardware.z.current_ma", "greater than 0"),
        (("camera", "bit_depth"), 12, "camera.bit_depth", "8 or 16"),
        (("camera", "exposre_us"), 100, "camera.exposre_us", "did you mean exposure_us"),
        (("scan", "z", "max_mm"), 5.0, "scan.z.max_mm", "allowed range [-112.5, 0] mm"),
        (("scan", "x", "min_deg"), -80.0, "scan.x.min_deg", "allowed range [-42.75, 58.5] deg"),
        (("camera", "focal_length_mm"), "long", "camera.focal_length_mm", "valid number"),
    ],
)
def test_every_validation_error_names_file_key_and_range(tmp_path, keys, value, expect_key, expect_text):
    path = write_yaml(tmp_path / "preset.yaml", _doc_with(keys, value))
    with pytest.raises(ConfigError) as exc:
        load_config(path)
    lines = exc.value.lines
    assert lines, "an error must say something"
    hit = [ln for ln in lines if expect_key in ln]
    assert hit, lines
    assert all(str(path) in ln for ln in lines)
    assert all("\n" not in ln for ln in lines)
    assert expect_text in hit[0], hit[0]


def test_min_above_max_is_one_line_naming_the_range(tmp_path):
    path = write_yaml(tmp_path / "scan.yaml", _doc_with(("scan", "y"), {"min_deg": 90, "max_deg": 10, "step_deg": 5}))
    with pytest.raises(ConfigError) as exc:
        load_config(path)
    (line,) = exc.value.lines
    assert line.startswith(f"{path}: scan.y:") and "must not exceed max_deg" in line


def test_broken_yaml_names_file_line_and_column(tmp_path):
    path = tmp_path / "broken.yaml"
    path.write_text("camera:\n  exposure_us: [1, 2\nscan: {}\n")
    with pytest.raises(ConfigError) as exc:
        load_config(path)
    (line,) = exc.value.lines
    assert line.startswith(f"{path}:") and "not valid YAML" in line


def test_missing_file_and_future_schema(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        load_config(tmp_path / "nope.yaml")
    path = write_yaml(tmp_path / "new.yaml", {"schema_version": SCHEMA_VERSION + 1})
    with pytest.raises(ConfigError, match=r"schema_version: .*newer.*upgrade scant"):
        load_config(path)


def test_file_without_version_loads_as_current(tmp_path):
    path = write_yaml(tmp_path / "old.yaml", {"project_name": "x", "camera": {"exposure_us": 5000}})
    cfg = load_config(path)
    assert cfg.schema_version == SCHEMA_VERSION and cfg.camera.exposure_us == 5000


def test_axis_units_to_microsteps():
    cfg = ScanConfig()
    # 200 full steps x 1/8 = 1600 microsteps per turn: 0.225 deg per microstep.
    assert cfg.hardware.y.microsteps_per_unit == pytest.approx(1600 / 360)
    assert cfg.hardware.y.to_microsteps(18.0) == 80
    # Z: 4 mm lead screw -> 400 microsteps per mm.
    assert cfg.hardware.z.to_microsteps(-50.0) == -20000
    # X counts from the switch at -42.75 deg: level (0 deg) is 190 microsteps.
    assert cfg.hardware.x.to_microsteps(0.0) == 190


# ------------------------------------------------------------------ reference import

REFERENCE_FLIR = {
    "general": {"project_name": "ant_01", "camera_type": "FLIR", "camera_model": "BFS-U3-200S6C-C"},
    "camera_settings": {"exposure_auto": False, "exposure_time": 90000, "gain_auto": False, "gain_level": 1.83,
                        "gamma": 0.8, "balance_ratio_red": 1.58, "balance_ratio_blue": 1.79},
    "scanner_settings": {"x_min": 0, "x_max": 450, "x_step": 50, "y_min": 0, "y_max": 1600, "y_step": 80,
                         "z_min": -20000, "z_max": -8000, "z_step": 500},
    "stacking": {"stack_images": True, "threshold_images": True, "threshold": 10, "display_focus_check": False,
                 "additional_sharpening": False, "stacking_method": "Default"},
    "masking": {"mask_images": True, "mask_thresh_min": 175, "mask_thresh_max": 215,
                "min_artifact_size_black": 1000, "min_artifact_size_white": 2000},
    "exif_data": {"Make": "FLIR", "Model": "BFS-U3-200S6C-C", "SerialNumber": "18290456",
                  "Lens": "MPZ 35mm", "CameraSerialNumber": "18290456", "LensManufacturer": "Computar",
                  "LensModel": "MPZ 35mm", "FocalLength": 35.0, "FocalLengthIn35mmFormat": 96},
}


def test_import_reference_reproduces_physical_ranges(tmp_path):
    src = write_yaml(tmp_path / "ant_01_config.yaml", REFERENCE_FLIR)
    result = import_reference_config(src)
    cfg = result.config
    # X: 0..450 microsteps from the switch, 0.225 deg each, level at 190.
    assert (cfg.scan.x.min_deg, cfg.scan.x.max_deg, cfg.scan.x.step_deg) == pytest.approx((-42.75, 58.5, 11.25))
    assert (cfg.scan.y.min_deg, cfg.scan.y.max_deg, cfg.scan.y.step_deg) == pytest.approx((0, 360, 18))
    assert (cfg.scan.z.min_mm, cfg.scan.z.max_mm, cfg.scan.z.step_mm) == pytest.approx((-50, -20, 1.25))
    assert len(cfg.scan.x.values()) == 10
    assert len(cfg.scan.y.values(wrap_full_turn=True)) == 20
    assert len(cfg.slices()) == 25
    # Every planned position lands on the microstep it came from.
    hw = cfg.hardware
    assert [hw.x.to_microsteps(v) for v in cfg.scan.x.values()] == list(range(0, 451, 50))
    assert [hw.y.to_microsteps(v) for v in cfg.scan.y.values(True)] == list(range(0, 1600, 80))
    assert [hw.z.to_microsteps(v) for v in cfg.slices()] == list(range(-20000, -7999, 500))
    assert (hw.x.microsteps, hw.x.full_steps_per_rev) == (8, 200)
    assert (hw.x.current_ma, hw.y.current_ma, hw.z.current_ma) == (174, 174, 343)
    cam = cfg.camera
    assert cam.backend.value == "spinnaker" and cam.sensor_width_mm == 13.1
    assert cam.exposure_us == 90000 and cam.gain_db == pytest.approx(1.83) and cam.gamma == pytest.approx(0.8)
    assert (cam.white_balance.red, cam.white_balance.blue) == pytest.approx((1.58, 1.79))
    assert cam.focal_length_35mm == 96  # floor(36 * 35 / 13.1)
    assert cam.lens_make == "Computar" and cam.serial == "18290456"
    assert cfg.stacking.sharpness_threshold == 10 and cfg.masking.min_speck_fraction == pytest.approx(2000 / 1500**2)
    assert cfg.hardware.geometry.calibrated is False
    assert cfg.hardware.x_angle_at_home_deg == pytest.approx(-42.75)
    assert any("geometry" in n for n in result.assumptions)
    # The converted file is a normal, loadable scan.yaml.
    out = save_config(cfg, tmp_path / "scan.yaml")
    assert load_config(out) == cfg


def test_import_reference_dslr_shutter_speed(tmp_path):
    doc = {k: dict(v) for k, v in REFERENCE_FLIR.items()}
    doc["general"]["camera_type"] = "DSLR"
    doc["camera_settings"] = {"shutterspeed": "1/50", "aperture": "f/8", "iso": 100, "whitebalance": "Daylight",
                              "compression": "RAW"}
    cfg = import_reference_config(write_yaml(tmp_path / "dslr.yaml", doc)).config
    assert cfg.camera.backend.value == "gphoto2"
    assert cfg.camera.exposure_us == pytest.approx(20000)
    assert cfg.camera.aperture_f == 8
    assert cfg.camera.dslr["iso"] == "100"


SHIPPED_CONFIGS = sorted((Path(__file__).resolve().parents[1] / ".." / "shared" / "real-data" / "scant-configs")
                         .glob("*.yaml"))


@pytest.mark.skipif(not SHIPPED_CONFIGS, reason="../shared/real-data/scant-configs/ is not beside this checkout")
@pytest.mark.parametrize("src", SHIPPED_CONFIGS, ids=lambda p: p.name)
def test_every_config_the_reference_scanner_ships_imports(src, tmp_path):
    """Both branches' FLIR and DSLR examples: the dev branch's `flash` section is named and left out,
    the DSLR files' empty FLIR fields ('') mean not set, and the result is a loadable scan.yaml."""
    import yaml

    raw = yaml.safe_load(src.read_text())
    result = import_reference_config(src)
    cfg = result.config
    assert (cfg.scan.x.min_deg, cfg.scan.x.max_deg) == pytest.approx((-42.75, -42.75 + raw["scanner_settings"]["x_max"] * 0.225))
    assert len(cfg.slices()) == 25
    for extra in set(raw) - {"general", "camera_settings", "scanner_settings", "stacking", "masking", "exif_data"}:
        assert any(n.startswith(f"{extra} (") for n in result.not_imported), (extra, result.not_imported)
    cam_in = raw["camera_settings"]
    if raw["general"]["camera_type"] == "DSLR":
        assert cfg.camera.backend.value == "gphoto2"
        assert cfg.camera.exposure_us == pytest.approx(1e6 / 50)  # shutterspeed 1/50
        assert cfg.camera.aperture_f == pytest.approx(3.5) and cfg.camera.dslr["iso"] == str(cam_in["iso"])
        assert cfg.camera.gain_db == ScanConfig().camera.gain_db  # '' is not set: the default stays
        assert any("DSLR" in n for n in result.assumptions)
    else:
        assert cfg.camera.backend.value == "spinnaker"
        assert cfg.camera.exposure_us == pytest.approx(cam_in["exposure_time"])
        assert cfg.camera.gain_db == pytest.approx(cam_in["gain_level"])
    assert load_config(save_config(cfg, tmp_path / "scan.yaml")) == cfg


def test_import_reference_empty_strings_are_not_set_but_junk_is_an_error(tmp_path):
    doc = {k: dict(v) for k, v in REFERENCE_FLIR.items()}
    doc["camera_settings"]["gamma"] = ""
    doc["extra_section_from_a_fork"] = {"a": 1}
    result = import_reference_config(write_yaml(tmp_path / "blank.yaml", doc))
    assert result.config.camera.gamma == ScanConfig().camera.gamma
    assert any(n.startswith("extra_section_from_a_fork (a)") for n in result.not_imported)
    doc["camera_settings"]["gamma"] = "bright"
    with pytest.raises(ConfigError, match=r"camera_settings\.gamma: must be a number \(got 'bright'\)"):
        import_reference_config(write_yaml(tmp_path / "junk.yaml", doc))


def test_import_reference_rejects_bad_values(tmp_path):
    doc = {k: dict(v) for k, v in REFERENCE_FLIR.items()}
    doc["scanner_settings"]["z_step"] = "five hundred"
    src = write_yaml(tmp_path / "bad.yaml", doc)
    with pytest.raises(ConfigError) as exc:
        import_reference_config(src)
    assert exc.value.lines == [f"{src}: scanner_settings.z_step: must be a number (got 'five hundred')"]
    doc["scanner_settings"]["z_step"] = 500
    doc["scanner_settings"]["z_max"] = 4000  # beyond the Z switch at 0
    with pytest.raises(ConfigError, match=r"scan\.z\.max_mm: 10 is outside hardware\.z soft limits"):
        import_reference_config(write_yaml(tmp_path / "bad2.yaml", doc))


def test_cross_section_errors_are_one_line_each(tmp_path):
    doc = _doc_with(("scan", "z"), {"min_mm": -200.0, "max_mm": 5.0, "step_mm": 1.0})
    path = write_yaml(tmp_path / "scan.yaml", doc)
    with pytest.raises(ConfigError) as exc:
        load_config(path)
    assert exc.value.lines == [
        f"{path}: scan.z.min_mm: -200 is outside hardware.z soft limits (allowed range [-112.5, 0] mm)",
        f"{path}: scan.z.max_mm: 5 is outside hardware.z soft limits (allowed range [-112.5, 0] mm)",
    ]


def test_staggered_rows_look_from_every_yaw_and_pair_with_their_neighbours():
    from types import SimpleNamespace

    from scant_core.refine import RefineOptions, neighbour_pairs

    cfg = ScanConfig()
    plain = cfg.views()
    cfg.scan.stagger_y = True
    views = cfg.views()
    # Three rows of eight yaws, each row turned on by a third of the 45-degree step: 24 yaws.
    assert len(views) == len(plain) == 24 and len({y for _, y in views}) == 24
    assert sorted({y for _, y in views}) == [15.0 * k for k in range(24)]
    assert [x for x, _ in views] == [x for x, _ in plain]
    cfg.scan.y.max_deg = 180.0  # not a full turn: nothing to stagger
    assert cfg.views() == [(x, y) for x in cfg.scan.x.values() for y in cfg.scan.y.values()]

    def pairs_of(vs):
        result = SimpleNamespace(views=[SimpleNamespace(x_deg=x, y_deg=y) for x, y in vs])
        return {(vs[a], vs[b]) for a, b in neighbour_pairs(result, RefineOptions())}

    # The plain grid: each view with the 8 round it (row and diagonals: 24 pairs in the rows, 48
    # between them); staggered: 2 in its row
    # (45 degrees on) and 2 in each row beside it (15 and 30 degrees round).
    assert len(pairs_of(plain)) == 3 * 8 + 2 * 8 * 3 and ((-30.0, 0.0), (-30.0, 45.0)) in pairs_of(plain)
    staggered = pairs_of(views)
    assert ((-30.0, 0.0), (-30.0, 45.0)) in staggered and ((-30.0, 0.0), (0.0, 15.0)) in staggered
    assert ((-30.0, 0.0), (0.0, 330.0)) in staggered and ((-30.0, 0.0), (0.0, 60.0)) not in staggered
    assert ((-30.0, 0.0), (30.0, 30.0)) not in staggered  # two rows apart
    assert len(staggered) == 3 * 8 + 2 * 8 * 2
