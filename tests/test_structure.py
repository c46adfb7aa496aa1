"""The structure rules of docs/architecture.md that a test can hold."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SOURCES = sorted([*(ROOT / "scant_core").rglob("*.py"), *(ROOT / "blender_addon").rglob("*.py")])


def test_no_module_is_over_600_lines():
    long = {str(p.relative_to(ROOT)): n for p in SOURCES if (n := len(p.read_text().splitlines())) > 600}
    assert SOURCES and not long, f"split these by task: {long}"


def test_the_core_library_neither_imports_bpy_nor_reaches_into_the_addon():
    offenders = []
    for p in (ROOT / "scant_core").rglob("*.py"):
        for i, line in enumerate(p.read_text().splitlines(), 1):
            if re.match(r"\s*(import|from)\s+(bpy|bmesh|mathutils|blender_addon)\b", line) or "blender_addon/" in line:
                offenders.append(f"{p.relative_to(ROOT)}:{i}: {line.strip()}")
    assert not offenders, offenders


def test_project_folder_names_are_spelled_only_by_project_paths():
    """Stage folders are named in scant_core/project.py alone (the one path contract)."""
    pattern = re.compile(r'/\s*"(edof|masks|cutouts|cameras|model|report|wings)"')
    offenders = []
    for p in SOURCES:
        if p.name in ("project.py", "refine_worker.py") and p.parent.name == "scant_core":
            continue  # the contract itself; pycolmap's scratch folder (not a project) has its own "masks"
        for i, line in enumerate(p.read_text().splitlines(), 1):
            if pattern.search(line):
                offenders.append(f"{p.relative_to(ROOT)}:{i}: {line.strip()}")
    assert not offenders, offenders


def test_the_command_line_starts_without_the_heavy_libraries():
    """`scant stack` and every other command start in well under a second: the command modules
    import trimesh, Embree, Dask and the renderer only inside the commands that need them."""
    import subprocess
    import sys

    code = ("import sys, scant_core.cli; heavy = ('trimesh', 'embreex', 'dask', 'distributed', 'pycolmap', "
            "'pymeshlab', 'skimage', 'scant_core.synthetic', 'scant_core.reconstruct'); "
            "print(sorted(m for m in heavy if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]", r.stdout
