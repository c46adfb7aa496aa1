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


def test_ground_truth_is_read_only_where_it_is_truth():
    """The ground truth (``ProjectPaths.ground_truth``, ``gt_*``) is read by `scant evaluate`, benchmarks
    and tests that say so. In the library and the add-on, only these modules name it, each for the
    reason given; a stage whose output is missing is named, never filled in from ground_truth/."""
    allowed = {
        "scant_core/project.py": "the path contract",
        "scant_core/evaluate.py": "scant evaluate: the scores against the truth",
        "scant_core/evaluate_pin.py": "pin removal scored against the truth: benchmarks and tests only",
        "scant_core/synthetic/": "the synthetic scanner writes it",
        "scant_core/poses.py": "estimate_poses(inputs='ground_truth'): benchmarks and tests only",
        "scant_core/reconstruct/model.py": "ReconstructOptions(inputs='ground_truth'): benchmarks and tests only",
        "scant_core/batch.py": "runs scant evaluate on a synthetic project",
        "scant_core/cli/demo.py": "lists what the synthetic scan wrote",
        "blender_addon/postprocess/rig.py": "use_ground_truth=True ('Synthetic ground truth')",
        "blender_addon/postprocess/measure.py": "use_ground_truth=True ('Synthetic ground truth')",
        "scant_core/synthdata/generate.py": "synth-data MODEL: a synthetic project's true rig (issue 21's input)",
        "blender_addon/helpers/synth_prepare.py": "synth-data MODEL: rigs the model from the project's true joints",
        "scant_core/kinematics/job.py": "animate PROJECT: a synthetic project's true rig where scant rig has not run",
    }
    pattern = re.compile(r'\.(ground_truth|gt_[a-z_]+)\b|/\s*"ground_truth"')
    offenders = []
    for p in SOURCES:
        rel = str(p.relative_to(ROOT))
        if any(rel == a or (a.endswith("/") and rel.startswith(a)) for a in allowed):
            continue
        for i, line in enumerate(p.read_text().splitlines(), 1):
            if pattern.search(line):
                offenders.append(f"{rel}:{i}: {line.strip()}")
    assert not offenders, offenders
