"""The HTML report: self-contained, every section there, and it renders in headless Chromium."""

import re
import shutil
import subprocess

import cv2
import pytest

from scant_core.cli import main as scant
from scant_core.project import ProjectPaths


def chromium():
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        pytest.fail("chromium is not installed: `make test` installs it as root (apt-get install chromium)")
    return exe


def test_report_has_every_section_and_renders_in_chromium(small_model, tmp_path):
    paths = ProjectPaths(small_model)
    if not paths.evaluation_json.exists():
        assert scant(["evaluate", str(small_model)]) == 0  # as `scant demo` and `scant batch` do
    assert scant(["report", str(small_model)]) == 0
    page = paths.report_html
    text = page.read_text()
    # Self-contained: no file or network references, every picture embedded.
    assert not re.search(r"""src=["'](?!data:)""", text) and "http" not in text.replace("http://www.w3.org", "")
    for heading in ("EDOF images", "Masks", "Focus curves", "Cameras", "Masks against the ground truth",
                    "Model against the ground truth", "Model", "Time per stage"):
        assert f"<h2>{heading}" in text, heading
    assert text.count("<svg") >= 24 + 1  # one focus curve per view and the camera plot
    # Opened from a copy elsewhere (as mailed or archived), in headless Chromium.
    copy = tmp_path / "mailed.html"
    shutil.copy(page, copy)
    dom = subprocess.run([chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--virtual-time-budget=5000",
                          "--dump-dom", copy.as_uri()], capture_output=True, text=True, timeout=120)
    m = re.search(r'<body data-images="(\d+)" data-broken="(\d+)"', dom.stdout)
    assert m, dom.stdout[:500] + dom.stderr[-500:]
    assert int(m.group(1)) >= 3 and int(m.group(2)) == 0  # contact sheets and the preview, all decoded
    shot = tmp_path / "shot.png"
    subprocess.run([chromium(), "--headless", "--no-sandbox", "--disable-gpu", f"--screenshot={shot}",
                    "--window-size=1280,2000", copy.as_uri()], capture_output=True, timeout=120)
    img = cv2.imread(str(shot))
    assert img is not None and img.shape[:2] == (2000, 1280)
    assert img.std() > 20 and (img < 128).mean() > 0.02  # pictures and text, not a blank page


def test_report_on_a_bare_project_and_bad_input(tmp_path, capsys):
    from scant_core.config import ScanConfig, save_config

    save_config(ScanConfig(project_name="empty"), tmp_path / "p" / "scan.yaml")
    assert scant(["report", str(tmp_path / "p"), "--json"]) == 0
    text = ProjectPaths(tmp_path / "p").report_html.read_text()
    assert "<h1>empty</h1>" in text
    assert "<h2>Cameras</h2>" in text and "no cameras/cameras.json" in text  # said, not estimated
    assert scant(["report", str(tmp_path / "nothing")]) == 2
    cap = capsys.readouterr()
    assert "not a scan project" in cap.out + cap.err
