"""CLI conventions: every command says what it does and writes, --json is machine-readable, exit codes differ."""

import json

import numpy as np

from scant_core.cli import _describe, build_parser, main as scant


def commands(parser, prefix=()):
    for action in parser._subparsers._group_actions if parser._subparsers else []:
        for name, sp in action.choices.items():
            yield (*prefix, name), sp
            yield from commands(sp, (*prefix, name))


def test_every_command_help_opens_with_what_it_does():
    parser = _describe(build_parser())
    found = list(commands(parser))
    assert len(found) > 15
    for name, sp in found:
        if sp._subparsers:  # a group (scant config): its commands carry the descriptions
            continue
        assert sp.description and len(sp.description) > 20, name
    helps = {n[-1]: sp.description for n, sp in found}
    for cmd, where in (("batch", "batch/"), ("report", "report/index.html"), ("poses", "cameras/cameras.json"),
                       ("reconstruct", "model/specimen.glb"), ("process", "edof/")):
        assert where in helps[cmd], cmd


def test_json_output_is_one_parseable_line(tmp_path, capsys):
    from scant_core.project import write_image

    rng = np.random.default_rng(0)
    files = []
    for i in range(3):
        img = (rng.random((64, 80, 3)) * 255).astype(np.uint8)
        files.append(write_image(tmp_path / f"s{i}.tif", img))
    capsys.readouterr()
    assert scant(["stack", *map(str, files), "--output", str(tmp_path / "e.tif"), "--json"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1 and json.loads(out[0])["slices"] == 3


def test_exit_codes_tell_bad_input_from_hardware_faults(tmp_path, capsys):
    (tmp_path / "bad.yaml").write_text("camera: {gain_db: 99}\n")
    assert scant(["config", "validate", str(tmp_path / "bad.yaml")]) == 2
    # No Tic on this machine's USB: a hardware fault, exit 3, naming what is missing.
    from scant_core.config import ScanConfig, save_config

    cfg = ScanConfig()
    cfg.camera.backend = "opencv"
    save_config(ScanConfig.model_validate(cfg.model_dump()), tmp_path / "real.yaml")
    capsys.readouterr()
    assert scant(["home", "--config", str(tmp_path / "real.yaml")]) == 3
    err = capsys.readouterr().err
    assert "Tic" in err or "libusb" in err
