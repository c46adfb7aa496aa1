"""requirements.lock against pyproject.toml: the check `make` runs before installing."""

import importlib.util
import os
import re
import shutil
import subprocess
import sys
import tomllib
from importlib import metadata
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

ROOT = Path(__file__).resolve().parent.parent
spec = importlib.util.spec_from_file_location("check_lock", ROOT / "tools" / "check_lock.py")
check_lock = importlib.util.module_from_spec(spec)
spec.loader.exec_module(check_lock)


@pytest.fixture
def copies(tmp_path):
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    shutil.copy(ROOT / "requirements.lock", tmp_path / "requirements.lock")
    return tmp_path / "pyproject.toml", tmp_path / "requirements.lock"


def _run(pyproject, lock):
    return subprocess.run([sys.executable, str(ROOT / "tools" / "check_lock.py"), "--pyproject", str(pyproject),
                           "--lock", str(lock)], capture_output=True, text=True)


def test_the_committed_lock_matches_pyproject():
    assert check_lock.disagreements(ROOT / "pyproject.toml", ROOT / "requirements.lock") == []


def test_a_dependency_added_without_relocking_fails(copies):
    pyproject, lock = copies
    text = pyproject.read_text()
    pyproject.write_text(text.replace('"pyusb>=1.2",', '"pyusb>=1.2",\n    "tqdm>=4",', 1))
    r = _run(pyproject, lock)
    assert r.returncode == 1
    assert "tqdm" in r.stderr and "make lock" in r.stderr


def test_a_range_that_excludes_the_locked_version_fails(copies):
    pyproject, lock = copies
    pins, _ = check_lock.read_lock(lock)
    (numpy_version, _), = pins["numpy"]
    text = pyproject.read_text()
    pyproject.write_text(text.replace('"numpy>=1.26,<2"', f'"numpy>{numpy_version}"', 1))
    r = _run(pyproject, lock)
    assert r.returncode == 1 and f"numpy=={numpy_version}" in r.stderr


def test_a_dependency_dropped_from_pyproject_but_still_locked_fails(copies):
    pyproject, lock = copies
    text = pyproject.read_text()
    pyproject.write_text(re.sub(r'\n\s*"rich>=[^"]*",', "", text, count=1))
    r = _run(pyproject, lock)
    assert r.returncode == 1 and "rich" in r.stderr


def test_every_locked_hash_guards_a_pin():
    """Each pin carries at least one sha256 (pip's --require-hashes refuses the file otherwise)."""
    blocks = re.split(r"\n(?=[A-Za-z0-9])", (ROOT / "requirements.lock").read_text())
    pins = [b for b in blocks if re.match(r"[A-Za-z0-9][\w.-]*==", b)]
    assert len(pins) > 40
    assert all("--hash=sha256:" in b for b in pins)


@pytest.mark.skipif(os.environ.get("SCANT_LATEST") == "1", reason="make test-latest runs on the newest releases")
def test_the_installed_environment_is_the_lock():
    """The venv the suite runs in has exactly the locked version of every direct dependency."""
    pins, _ = check_lock.read_lock(ROOT / "requirements.lock")
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs = [Requirement(r) for r in project["dependencies"]]
    reqs += [Requirement(r) for group in project["optional-dependencies"].values() for r in group]
    for req in reqs:
        name = canonicalize_name(req.name)
        locked = {str(v) for v, m in pins[name] if m is None or check_lock.Marker(m).evaluate(check_lock.TARGET_ENV)}
        assert metadata.version(req.name) in locked, f"{req.name} {metadata.version(req.name)} not the locked {locked}"
