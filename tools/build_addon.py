"""Build the scant Blender extension zip: the add-on, scant_core and its dependencies as wheels.

    python tools/build_addon.py [--out dist] [--no-deps]

Blender 4.2+ extensions carry their Python dependencies as wheels listed in
``blender_manifest.toml``; Blender installs them into the extension's own
site-packages. numpy is left out: Blender ships its own (1.26 for 5.0),
which the core library is pinned to. Wheels are fetched for this platform
(Linux x86-64, CPython 3.11) from the package index; ``--no-deps`` bundles
only scant itself, for machines that already have the dependencies (and the
tests, which must not download half a gigabyte).

The zip is built and checked by Blender's own extension tool (the
``blender_ext.py`` the bpy wheel bundles).
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# Blender provides these itself; bundling a second numpy breaks bpy.
PROVIDED = {"numpy", "bpy"}


def extension_tool() -> Path:
    import bpy  # the tool ships inside the bpy wheel

    return Path(bpy.utils.system_resource("SCRIPTS")) / "addons_core" / "bl_pkg" / "cli" / "blender_ext.py"


def _locked_constraints() -> str:
    """requirements.lock as plain ``name==version`` lines for Linux (pip refuses hashes in constraints)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("check_lock", ROOT / "tools" / "check_lock.py")
    check_lock = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(check_lock)
    pins, _ = check_lock.read_lock(ROOT / "requirements.lock")
    return "".join(f"{name}=={v}\n" for name, versions in sorted(pins.items()) for v, marker in versions
                   if marker is None or check_lock.Marker(marker).evaluate(check_lock.TARGET_ENV))


def _wheels(stage: Path, deps: bool) -> list[str]:
    wheels = stage / "wheels"
    wheels.mkdir(parents=True)
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check"]
    subprocess.run([*pip, "wheel", "--quiet", "--no-deps", "--wheel-dir", str(wheels), str(ROOT)], check=True)
    if deps:
        import tomllib

        reqs = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
        # The manylinux tags up to glibc 2.35: pymeshlab 2025 ships only manylinux_2_35 wheels, so the
        # zip needs a 2022-or-newer distribution (Debian 12, Ubuntu 22.04), not Blender's glibc 2.28 floor.
        tags = ["manylinux1_x86_64", "manylinux2010_x86_64", "manylinux2014_x86_64"] + [
            f"manylinux_2_{minor}_x86_64" for minor in (17, 24, 27, 28, 31, 34, 35)]
        platform = [arg for t in tags for arg in ("--platform", t)]
        # The versions the suite passed with: every download constrained to requirements.lock.
        constraints = stage / "constraints.txt"
        constraints.write_text(_locked_constraints())
        subprocess.run([*pip, "download", "--quiet", "--only-binary=:all:", *platform, "--python-version", "3.11",
                        "--implementation", "cp", "--dest", str(wheels), "-c", str(constraints), *reqs], check=True)
        constraints.unlink()
    out = []
    for w in sorted(wheels.glob("*.whl")):
        name = re.split(r"-\d", w.name, maxsplit=1)[0].lower().replace("_", "-")
        if name in PROVIDED:
            w.unlink()
        else:
            out.append(f"./wheels/{w.name}")
    return out


def build(out: Path, deps: bool = True) -> Path:
    stage = ROOT / "build" / "addon" / "scant"
    if stage.exists():
        shutil.rmtree(stage)
    shutil.copytree(ROOT / "blender_addon", stage, ignore=shutil.ignore_patterns("__pycache__", "*.pyc", "wheels"))
    wheels = _wheels(stage, deps)
    text = (stage / "blender_manifest.toml").read_text()
    # Top-level keys go before the first table ([permissions]). Wheels are platform-specific: say
    # which platform this zip is for.
    extra = 'platforms = ["linux-x64"]\n' + "wheels = [\n" + "".join(f'  "{w}",\n' for w in wheels) + "]\n\n"
    head, sep, tail = text.partition("\n[")
    (stage / "blender_manifest.toml").write_text(head.rstrip() + "\n" + extra + (sep.lstrip("\n") + tail if sep else ""))
    out.mkdir(parents=True, exist_ok=True)
    tool = extension_tool()
    check = subprocess.run([sys.executable, str(tool), "validate", str(stage)], capture_output=True, text=True)
    if check.returncode:
        raise SystemExit(f"{stage / 'blender_manifest.toml'}: rejected by Blender: {check.stdout}{check.stderr}")
    run = subprocess.run([sys.executable, str(tool), "build", "--source-dir", str(stage), "--output-dir", str(out)],
                         check=True, capture_output=True, text=True)
    zips = sorted(out.glob("scant-*.zip"), key=lambda p: p.stat().st_mtime)
    if not zips:
        raise SystemExit(f"blender_ext build wrote no zip:\n{run.stdout}{run.stderr}")
    return zips[-1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "dist", help="where the zip goes (default: dist/)")
    ap.add_argument("--no-deps", action="store_true", help="bundle only scant's own wheel")
    args = ap.parse_args(argv)
    path = build(args.out, deps=not args.no_deps)
    print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
