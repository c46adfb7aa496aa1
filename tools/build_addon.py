"""Build the scant Blender extension zips: the add-on, scant_core and its dependencies as wheels, one zip per platform.

    python tools/build_addon.py [--out dist] [--platforms linux-x64,windows-x64,macos-arm64] [--no-deps]

Blender 4.2+ extensions carry their Python dependencies as wheels listed in
``blender_manifest.toml``; Blender installs them into the extension's own
site-packages. Compiled wheels are platform-specific, so each platform gets
its own zip (``scant-0.1.0-linux_x64.zip``, ``-windows_x64``, ``-macos_arm64``):
every platform's wheels (CPython 3.11, Blender's Python) are downloaded from
the package index at the versions in ``requirements.lock``, listed in one
manifest with ``platforms``, and Blender's extension tool splits them
(``build --split-platforms``): each zip holds the wheels for its platform and
a manifest naming only that platform. numpy is left out: Blender ships its
own (1.26 for 5.0), which the core library is pinned to. ``--no-deps``
bundles only scant itself, for machines that already have the dependencies
(and the tests, which must not download a gigabyte).

The staged manifest and every zip are checked by Blender's own extension tool
(the ``blender_ext.py`` the bpy wheel bundles: ``validate``), and each zip
again here: its manifest names its one platform, and every wheel in it is for
that platform and for CPython 3.11.
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
import tempfile
import tomllib
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# Blender provides these itself; bundling a second numpy breaks bpy.
PROVIDED = {"numpy", "bpy"}
PYTHON = "3.11"  # Blender 4.2 to 5.0's Python


@dataclass(frozen=True)
class Target:
    """A Blender platform: the wheel tags pip may take for it, and the marker environment it has."""

    pip_tags: tuple[str, ...]
    env: dict = field(hash=False)
    # Dependencies with no wheel for this platform, and what the add-on does without them there.
    unavailable: dict = field(default_factory=dict, hash=False)


_MARKER_ENV = {"python_version": PYTHON, "python_full_version": PYTHON + ".0", "implementation_name": "cpython",
               "platform_python_implementation": "CPython"}
PLATFORMS = {
    # The manylinux tags up to glibc 2.35: pymeshlab 2025 ships only manylinux_2_35 wheels, so the
    # zip needs a 2022-or-newer distribution (Debian 12, Ubuntu 22.04), not Blender's glibc 2.28 floor.
    "linux-x64": Target(
        ("manylinux1_x86_64", "manylinux2010_x86_64", "manylinux2014_x86_64",
         *(f"manylinux_2_{minor}_x86_64" for minor in (17, 24, 27, 28, 31, 34, 35))),
        {**_MARKER_ENV, "sys_platform": "linux", "platform_system": "Linux", "os_name": "posix",
         "platform_machine": "x86_64"}),
    "windows-x64": Target(
        ("win_amd64",),
        {**_MARKER_ENV, "sys_platform": "win32", "platform_system": "Windows", "os_name": "nt",
         "platform_machine": "AMD64"},
        {"gphoto2": "libgphoto2 has no Windows build: DSLRs are not offered there (UVC, FLIR and the "
                    "simulated camera are)"}),
    # Apple silicon, macOS 11 (Blender's floor) to 15; pip takes each tag as given, so all are named.
    "macos-arm64": Target(
        tuple(f"macosx_{major}_0_{arch}" for major in (11, 12, 13, 14, 15) for arch in ("arm64", "universal2")),
        {**_MARKER_ENV, "sys_platform": "darwin", "platform_system": "Darwin", "os_name": "posix",
         "platform_machine": "arm64"}),
}
_WHEEL = re.compile(r"^(?P<name>[^-]+)-(?P<version>[^-]+)(-\d[^-]*)?-(?P<python>[^-]+)-(?P<abi>[^-]+)-(?P<platform>[^-]+)\.whl$")


def extension_tool() -> Path:
    import bpy  # the tool ships inside the bpy wheel

    return Path(bpy.utils.system_resource("SCRIPTS")) / "addons_core" / "bl_pkg" / "cli" / "blender_ext.py"


def wheel_platforms(filename: str) -> set[str]:
    """The Blender platforms a wheel runs on, from its file name's platform tag (``any``: every one).

    The same mapping as Blender's extension tool: manylinux/musllinux -> linux, win -> windows, macosx ->
    macos; x86_64/amd64 -> x64, aarch64 -> arm64; universal2 -> both macOS machines.
    """
    m = _WHEEL.match(Path(filename).name)
    if not m:
        raise ValueError(f"{filename}: not a wheel file name (name-version-python-abi-platform.whl)")
    out = set()
    for tag in m["platform"].split("."):
        if tag == "any":
            return set(PLATFORMS)
        system = ("linux" if tag.startswith(("manylinux", "musllinux", "linux")) else
                  "windows" if tag.startswith("win") else "macos" if tag.startswith("macosx") else tag)
        machine = tag.rsplit("_", 1)[-1] if not tag.endswith("x86_64") else "x86_64"
        machine = {"x86_64": "x64", "amd64": "x64", "aarch64": "arm64", "win32": "x86"}.get(machine, machine)
        out |= {f"{system}-x64", f"{system}-arm64"} if machine == "universal2" else {f"{system}-{machine}"}
    return out


def wheel_runs_on_python(filename: str, version: str = PYTHON) -> bool:
    """A wheel's python and ABI tags accept CPython ``version`` (cp311, abi3 from an older cp3x, py3)."""
    m = _WHEEL.match(Path(filename).name)
    if not m:
        raise ValueError(f"{filename}: not a wheel file name")
    minor = int(version.split(".")[1])
    for py in m["python"].split("."):
        if py in ("py3", f"py3{minor}") or py == f"cp3{minor}":
            return True
        if m["abi"] == "abi3" and py.startswith("cp3") and int(py[3:]) <= minor:
            return True
    return False


def os_floor(wheels: list[str]) -> str:
    """The oldest system the wheels all run on, from their tags: glibc for Linux, macOS for Macs ("" if none)."""
    glibc, macos = (0, 0), (0, 0)
    legacy = {"manylinux1": (2, 5), "manylinux2010": (2, 12), "manylinux2014": (2, 17)}
    for w in wheels:
        tags = _WHEEL.match(Path(w).name)["platform"].split(".")
        # A wheel with several tags runs where its oldest tag does.
        lin = [tuple(map(int, m.groups())) for t in tags if (m := re.match(r"manylinux_(\d+)_(\d+)_", t))]
        lin += [v for t in tags for k, v in legacy.items() if t.startswith(k + "_")]
        mac = [tuple(map(int, m.groups())) for t in tags if (m := re.match(r"macosx_(\d+)_(\d+)_", t))]
        glibc, macos = max(glibc, min(lin, default=(0, 0))), max(macos, min(mac, default=(0, 0)))
    if macos > (0, 0):
        return f"macOS {macos[0]}.{macos[1]} or newer"
    if glibc > (0, 0):
        return f"glibc {glibc[0]}.{glibc[1]} or newer"
    return ""


def wheels_for(platform: str, wheels: list[str]) -> list[str]:
    """The wheels of ``wheels`` that a ``platform`` zip carries."""
    return [w for w in wheels if platform in wheel_platforms(w)]


def _check_lock():
    import importlib.util

    spec = importlib.util.spec_from_file_location("check_lock", ROOT / "tools" / "check_lock.py")
    check_lock = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(check_lock)
    return check_lock


def locked_constraints(platform: str) -> tuple[str, list[str]]:
    """requirements.lock for ``platform``: ``name==version`` constraint lines (pip refuses hashes there),
    and the pins that only this platform's markers select (colorama on Windows), as requirements.

    pip evaluates the dependencies' markers for the machine it runs on, not for ``--platform``: a
    dependency only Windows needs would be missed from a Linux build, so it is named explicitly.
    """
    check_lock = _check_lock()
    env = PLATFORMS[platform].env
    linux = PLATFORMS["linux-x64"].env
    pins, _ = check_lock.read_lock(ROOT / "requirements.lock")
    lines, only_here = [], []
    for name, versions in sorted(pins.items()):
        for v, marker in versions:
            if marker is None or check_lock.Marker(marker).evaluate(env):
                lines.append(f"{name}=={v}\n")
                if marker is not None and not check_lock.Marker(marker).evaluate(linux):
                    only_here.append(f"{name}=={v}")
    return "".join(lines), only_here


def pip_download_args(platform: str, requirements: list[str], constraints: Path, dest: Path) -> list[str]:
    """The ``pip download`` arguments for ``platform``'s binary wheels of ``requirements``."""
    target = PLATFORMS[platform]
    tags = [arg for t in target.pip_tags for arg in ("--platform", t)]
    skip = set(target.unavailable)
    reqs = [r for r in requirements if re.split(r"[\s<>=!~\[;]", r, maxsplit=1)[0].lower() not in skip]
    return ["download", "--quiet", "--only-binary=:all:", *tags, "--python-version", PYTHON, "--implementation",
            "cp", "--dest", str(dest), "-c", str(constraints), *reqs]


def _wheels(stage: Path, deps: bool, platforms: list[str]) -> list[str]:
    wheels = stage / "wheels"
    wheels.mkdir(parents=True)
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check"]
    subprocess.run([*pip, "wheel", "--quiet", "--no-deps", "--wheel-dir", str(wheels), str(ROOT)], check=True)
    if deps:
        reqs = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
        constraints = stage / "constraints.txt"
        for platform in platforms:
            # The versions the suite passed with: every download constrained to requirements.lock.
            text, extra = locked_constraints(platform)
            constraints.write_text(text)
            run = subprocess.run([*pip, *pip_download_args(platform, [*reqs, *extra], constraints, wheels)],
                                 capture_output=True, text=True)
            if run.returncode:
                raise SystemExit(f"pip download for {platform} failed (a dependency without a {platform} wheel "
                                 f"for Python {PYTHON}? add it to PLATFORMS[{platform!r}].unavailable):\n"
                                 f"{run.stdout[-2000:]}{run.stderr[-3000:]}")
        constraints.unlink()
    out = []
    for w in sorted(wheels.glob("*.whl")):
        name = re.split(r"-\d", w.name, maxsplit=1)[0].lower().replace("_", "-")
        if name in PROVIDED:
            w.unlink()
        else:
            out.append(f"./wheels/{w.name}")
    return out


def manifest_with(text: str, platforms: list[str], wheels: list[str]) -> str:
    """The source manifest with ``platforms`` and ``wheels`` added (top-level keys go before the first table)."""
    extra = ("platforms = [" + ", ".join(f'"{p}"' for p in platforms) + "]\n" + "wheels = [\n" +
             "".join(f'  "{w}",\n' for w in wheels) + "]\n\n")
    head, sep, tail = text.partition("\n[")
    return head.rstrip() + "\n" + extra + (sep.lstrip("\n") + tail if sep else "")


def validate(path: Path) -> None:
    """Blender's extension tool accepts ``path`` (a source folder or a zip), or SystemExit with its words."""
    check = subprocess.run([sys.executable, str(extension_tool()), "validate", str(path)], capture_output=True,
                           text=True)
    if check.returncode:
        raise SystemExit(f"{path}: rejected by Blender's extension tool: {check.stdout}{check.stderr}")


def check_zip(path: Path, platform: str) -> dict:
    """A built zip: Blender's tool accepts it, its manifest names ``platform`` alone, and every wheel in it
    runs there on CPython 3.11. Returns the manifest as Blender reads it (generated lists applied)."""
    validate(path)
    with zipfile.ZipFile(path) as z:
        manifest = tomllib.loads(z.read("blender_manifest.toml").decode())
        names = z.namelist()
    # A split zip keeps the source's lists and adds its own in [build.generated], which Blender reads
    # in their place when it installs the zip.
    manifest.update(manifest.get("build", {}).get("generated", {}))
    if manifest.get("platforms") != [platform]:
        raise SystemExit(f"{path}: manifest platforms {manifest.get('platforms')}, expected [{platform!r}]")
    for w in manifest.get("wheels", []):
        name = Path(w).name
        if w.lstrip("./") not in names:
            raise SystemExit(f"{path}: manifest lists {w}, which is not in the zip")
        if platform not in wheel_platforms(name) or not wheel_runs_on_python(name):
            raise SystemExit(f"{path}: {name} is not a {platform} wheel for CPython {PYTHON}")
    return manifest


def build_zips(stage: Path, out: Path, platforms: list[str]) -> dict[str, Path]:
    """Validate the staged extension, split it into one zip per platform and check each zip."""
    unknown = [p for p in platforms if p not in PLATFORMS]
    if unknown:
        raise SystemExit(f"platform {unknown[0]!r}: choose from {', '.join(PLATFORMS)}")
    validate(stage)
    out.mkdir(parents=True, exist_ok=True)
    manifest = tomllib.loads((stage / "blender_manifest.toml").read_text())
    made = {}
    for p in platforms:
        made[p] = out / f"{manifest['id']}-{manifest['version']}-{p.replace('-', '_')}.zip"
        made[p].unlink(missing_ok=True)
    run = subprocess.run([sys.executable, str(extension_tool()), "build", "--split-platforms", "--source-dir",
                          str(stage), "--output-dir", str(out)], capture_output=True, text=True)
    missing = [z for z in made.values() if not z.exists()]
    if run.returncode or missing:
        raise SystemExit(f"blender_ext build failed{f' (no {missing[0].name})' if missing else ''}:\n"
                         f"{run.stdout}{run.stderr}")
    for p, z in made.items():
        check_zip(z, p)
    return made


def build(out: Path, deps: bool = True, platforms: list[str] | None = None) -> dict[str, Path]:
    platforms = list(platforms or PLATFORMS)
    # A staging folder of its own (not one fixed place under build/): two builds at once (a test and
    # `make addon`, or two test workers) never empty each other's.
    with tempfile.TemporaryDirectory(prefix="scant-addon-") as tmp:
        stage = Path(tmp) / "scant"
        shutil.copytree(ROOT / "blender_addon", stage, ignore=shutil.ignore_patterns("__pycache__", "*.pyc", "wheels"))
        wheels = _wheels(stage, deps, platforms)
        text = (stage / "blender_manifest.toml").read_text()
        (stage / "blender_manifest.toml").write_text(manifest_with(text, platforms, wheels))
        return build_zips(stage, out, platforms)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "dist", help="where the zips go (default: dist/)")
    ap.add_argument("--platforms", default=",".join(PLATFORMS),
                    help=f"comma-separated Blender platforms (default: {','.join(PLATFORMS)})")
    ap.add_argument("--no-deps", action="store_true", help="bundle only scant's own wheel")
    args = ap.parse_args(argv)
    made = build(args.out, deps=not args.no_deps, platforms=[p.strip() for p in args.platforms.split(",") if p.strip()])
    for p, path in made.items():
        with zipfile.ZipFile(path) as z:
            floor = os_floor([n for n in z.namelist() if n.startswith("wheels/")])
        notes = [f"needs {floor}"] if floor else []
        if not args.no_deps:
            notes += [f"without {k}: {v}" for k, v in PLATFORMS[p].unavailable.items()]
        print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB){'; ' + '; '.join(notes) if notes else ''}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
