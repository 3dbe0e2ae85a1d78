"""Packaging as a user meets it: the wheel carries the shipped teacher; pyproject, lock and Makefile agree."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import sysconfig
import tomllib
from pathlib import Path

import pytest
from packaging.markers import default_environment
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

REPO = Path(__file__).resolve().parents[1]
PACKAGE_DIRS = ("fr3d_core", "pipeline", "flows", "cache_schema", "weights")
LOCKED_EXTRAS = ("test", "notebook")  # the extras `make venv` installs and `make lock` resolves


def _locked() -> dict[str, Version]:
    pins = {}
    for line in (REPO / "requirements.lock").read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            name, version = line.split("==")
            pins[canonicalize_name(name)] = Version(version)
    return pins


def _requirements() -> list[Requirement]:
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    reqs = list(project["dependencies"])
    for extra in LOCKED_EXTRAS:
        reqs += project["optional-dependencies"][extra]
    return [Requirement(r) for r in reqs]


def test_the_lock_satisfies_pyproject_and_pins_the_makefiles_torch():
    """What CI installs (the lock) is what pyproject allows, and torch is the same version in all three."""
    pins, env = _locked(), default_environment()
    problems = []
    for req in _requirements():
        if req.marker is not None and not req.marker.evaluate(env):
            continue
        got = pins.get(canonicalize_name(req.name))
        if got is None or not req.specifier.contains(got, prereleases=True):
            problems.append(f"{req}: lock has {got}")
    assert problems == [], "requirements.lock is stale for pyproject.toml; run `make lock`"

    makefile = (REPO / "Makefile").read_text()
    torch = Version(re.search(r"^TORCH\s*:?=\s*(\S+)", makefile, re.M).group(1))
    assert pins["torch"] == torch
    assert re.search(r"install .*torch==\$\(TORCH\)", makefile), "the first install step pins torch exactly"
    spec = next(r.specifier for r in _requirements() if r.name == "torch")
    assert str(spec) != f"=={torch}", "pyproject is to allow a user's other torch build, not pin CI's"


def _copy_source(dst: Path) -> Path:
    """The files a wheel is built from, away from the checkout (the build writes build/ and *.egg-info)."""
    dst.mkdir()
    for name in ("pyproject.toml", "setup.py", "README.md"):
        if (REPO / name).exists():
            shutil.copy2(REPO / name, dst / name)
    for name in PACKAGE_DIRS:
        shutil.copytree(REPO / name, dst / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    return dst


CHECK = """
import json, sys
import pipeline
from fr3d_core.teacher.checkpoint import load_teacher
from pipeline.infra.paths import default_teacher_weights

path = default_teacher_weights()
teacher = load_teacher(path)
print(json.dumps({"pipeline": pipeline.__file__, "weights": str(path), "teacher": teacher.config.name}))
"""


@pytest.mark.slow
def test_a_wheel_in_a_fresh_venv_finds_and_loads_the_shipped_teacher(tmp_path):
    """``pip install .`` (not editable) into a new venv: the teacher resolves inside it and loads.

    The venv sees this environment's packages through a .pth line (torch is not installed again) and the
    wheel goes in with --no-deps; it runs away from the checkout, so nothing is found through the repo.
    """
    src, dist, venv = _copy_source(tmp_path / "src"), tmp_path / "dist", tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w",
                    str(dist), str(src)], check=True, capture_output=True, text=True)
    (wheel,) = dist.glob("fr3d-*.whl")
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    site = Path(subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               check=True, capture_output=True, text=True).stdout.strip())
    outer = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}
    (site / "outer_env.pth").write_text("\n".join(sorted(outer)) + "\n")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    # --ignore-installed: the outer environment's (editable) fr3d is visible through the .pth line
    subprocess.run([str(python), "-m", "pip", "install", "-q", "--no-deps", "--ignore-installed", str(wheel)],
                   check=True, capture_output=True, text=True, env=env, cwd=tmp_path)

    out = subprocess.run([str(python), "-c", CHECK], capture_output=True, text=True, env=env, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert Path(got["pipeline"]).is_relative_to(site)
    weights = Path(got["weights"])
    assert weights.is_relative_to(site) and weights.parent.name == "fr3d_weights"
    assert weights.read_bytes() == (REPO / "weights" / weights.name).read_bytes()
    assert got["teacher"] == "cut3r-tiny"
    assert (weights.parent / "cut3r-tiny-synthetic.md").is_file()  # its model card travels with it

    cli = subprocess.run([str(venv / "bin" / "fr3d"), "--help"], capture_output=True, text=True, env=env,
                         cwd=tmp_path)
    assert cli.returncode == 0 and "demo" in cli.stdout, cli.stderr[-3000:]
