"""The extension is built per platform (Linux x86-64, Windows x64, macOS arm64): which wheels each zip gets,
its manifest, the lock's versions, and Blender's extension tool accepting every zip. Without downloads;
the real per-platform download is the slow test at the end."""

import importlib.util
import shutil
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def build_addon():
    spec = importlib.util.spec_from_file_location("build_addon", ROOT / "tools" / "build_addon.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["build_addon"] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


# Wheel names as the package index has them: one per platform, one that runs on all, two macOS forms.
WHEELS = {
    "scant-0.1.0-py3-none-any.whl": {"linux-x64", "windows-x64", "macos-arm64"},
    "scipy-1.15.3-cp311-cp311-manylinux_2_17_x86_64.manylinux2014_x86_64.whl": {"linux-x64"},
    "scipy-1.15.3-cp311-cp311-win_amd64.whl": {"windows-x64"},
    "scipy-1.15.3-cp311-cp311-macosx_14_0_arm64.whl": {"macos-arm64"},
    "opencv_contrib_python_headless-4.11.0.86-cp37-abi3-macosx_13_0_arm64.whl": {"macos-arm64"},
    "rawpy-0.25.0-cp311-cp311-macosx_11_0_universal2.whl": {"macos-arm64"},
    "pymeshlab-2025.7-cp311-cp311-manylinux_2_35_x86_64.whl": {"linux-x64"},
    "colorama-0.4.6-py2.py3-none-any.whl": {"linux-x64", "windows-x64", "macos-arm64"},
}


def test_each_wheel_goes_to_the_platforms_it_runs_on(build_addon):
    for name, platforms in WHEELS.items():
        assert build_addon.wheel_platforms(name) & set(build_addon.PLATFORMS) == platforms, name
        assert build_addon.wheel_runs_on_python(name), name
    assert not build_addon.wheel_runs_on_python("scipy-1.15.3-cp312-cp312-win_amd64.whl")
    # The oldest system a set of wheels runs on: the newest floor among them.
    mac = [w for w, p in WHEELS.items() if "macos-arm64" in p]
    assert build_addon.os_floor(mac) == "macOS 14.0 or newer"
    linux = [w for w, p in WHEELS.items() if "linux-x64" in p]
    assert build_addon.os_floor(linux) == "glibc 2.35 or newer"
    assert build_addon.os_floor(linux[:2]) == "glibc 2.17 or newer"  # manylinux2014 = glibc 2.17
    assert build_addon.wheels_for("windows-x64", list(WHEELS)) == [w for w, p in WHEELS.items() if "windows-x64" in p]
    with pytest.raises(ValueError, match="not a wheel"):
        build_addon.wheel_platforms("scipy.tar.gz")


def test_downloads_are_pinned_to_the_lock_for_each_platform(build_addon):
    check_lock = build_addon._check_lock()
    pins, _ = check_lock.read_lock(ROOT / "requirements.lock")
    scipy = pins["scipy"][0][0]
    for platform in build_addon.PLATFORMS:
        text, extra = build_addon.locked_constraints(platform)
        assert f"scipy=={scipy}\n" in text and f"pymeshlab=={pins['pymeshlab'][0][0]}\n" in text
        # Windows-only pins are named (pip would judge their markers by this Linux machine and skip them).
        assert (f"colorama=={pins['colorama'][0][0]}" in extra) == (platform == "windows-x64")
        args = build_addon.pip_download_args(platform, ["scipy>=1.11", "gphoto2>=2.5"], Path("c.txt"), Path("w"))
        tags = [args[i + 1] for i, a in enumerate(args) if a == "--platform"]
        assert tags == list(build_addon.PLATFORMS[platform].pip_tags)
        assert args[args.index("--python-version") + 1] == "3.11" and "--only-binary=:all:" in args
        assert ("gphoto2>=2.5" in args) == (platform != "windows-x64")  # no Windows build of libgphoto2
    assert "macosx_11_0_arm64" in build_addon.PLATFORMS["macos-arm64"].pip_tags
    assert build_addon.PLATFORMS["windows-x64"].pip_tags == ("win_amd64",)


def _stage(tmp_path, build_addon, wheels):
    stage = tmp_path / "scant"
    shutil.copytree(ROOT / "blender_addon", stage, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    (stage / "wheels").mkdir()
    for name in wheels:
        (stage / "wheels" / name).write_bytes(b"")  # the tool packs wheels by name; their content is pip's
    text = (stage / "blender_manifest.toml").read_text()
    platforms = list(build_addon.PLATFORMS)
    (stage / "blender_manifest.toml").write_text(
        build_addon.manifest_with(text, platforms, [f"./wheels/{w}" for w in wheels]))
    return stage


def test_one_zip_per_platform_with_its_wheels_checked_by_blender(build_addon, tmp_path):
    stage = _stage(tmp_path, build_addon, list(WHEELS))
    made = build_addon.build_zips(stage, tmp_path / "dist", list(build_addon.PLATFORMS))
    assert sorted(p.name for p in made.values()) == ["scant-0.1.0-linux_x64.zip", "scant-0.1.0-macos_arm64.zip",
                                                     "scant-0.1.0-windows_x64.zip"]
    for platform, path in made.items():
        manifest = build_addon.check_zip(path, platform)
        assert manifest["platforms"] == [platform]
        inside = sorted(Path(n).name for n in zipfile.ZipFile(path).namelist() if n.startswith("wheels/"))
        assert inside == sorted(w for w, p in WHEELS.items() if platform in p)
        assert sorted(Path(w).name for w in manifest["wheels"]) == inside
        # Permissions: files and the camera, no network; a maintainer with an address. No website until a
        # public page exists (Blender opens it as a URL: a placeholder would be a dead link).
        assert set(manifest["permissions"]) == {"files", "camera"}
        assert "website" not in manifest and "<" in manifest["maintainer"]


def test_a_wheel_for_another_python_is_refused(build_addon, tmp_path):
    stage = _stage(tmp_path, build_addon, ["scant-0.1.0-py3-none-any.whl", "scipy-1.15.3-cp312-cp312-win_amd64.whl"])
    with pytest.raises(SystemExit, match="scipy-1.15.3-cp312-cp312-win_amd64.whl is not a windows-x64 wheel"):
        build_addon.build_zips(stage, tmp_path / "dist", ["windows-x64"])
    with pytest.raises(SystemExit, match="platform 'windows-arm64': choose from linux-x64, windows-x64, macos-arm64"):
        build_addon.build_zips(stage, tmp_path / "dist", ["windows-arm64"])


@pytest.mark.slow
@pytest.mark.parametrize("platform", ["windows-x64", "macos-arm64"])
def test_the_real_zip_for_another_platform(build_addon, platform, tmp_path):
    """`make addon` for one platform: every dependency's wheel from the package index (~300 MB)."""
    made = build_addon.build(tmp_path / "dist", deps=True, platforms=[platform])
    manifest = build_addon.check_zip(made[platform], platform)
    names = {Path(w).name.split("-")[0].lower() for w in manifest["wheels"]}
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    wanted = {d.split(">")[0].split("<")[0].split("[")[0].split("=")[0].strip().lower().replace("-", "_")
              for d in deps} - {"numpy"} - set(build_addon.PLATFORMS[platform].unavailable)
    assert wanted <= {n.replace("-", "_") for n in names}
    assert not any(n == "numpy" for n in names)
