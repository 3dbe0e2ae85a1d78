"""``make smoke``: that an install works, in about 20 s on 2 cores: every module imports, every command's help
renders, and a one-sequence pipeline (render -> ingest -> extract -> train -> evaluate) runs through the ``fr3d`` command
in a scratch folder. For the whole suite, ``make test``."""

from __future__ import annotations

import argparse
import importlib
import os
import pkgutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

PACKAGES = ("cache_schema", "fr3d_core", "pipeline", "flows")


def module_names() -> list[str]:
    """Every module of the project's packages."""
    names = []
    for package in PACKAGES:
        root = importlib.import_module(package)
        names.append(package)
        names += [m.name for m in pkgutil.walk_packages(root.__path__, prefix=f"{package}.")
                  if not m.name.endswith(".__main__")]  # importing one runs its command
    return sorted(names)


def check_imports() -> int:
    """Import every module; an ImportError names the module. Returns how many."""
    names = module_names()
    for name in names:
        if name != __name__:
            importlib.import_module(name)
    return len(names)


def check_help() -> int:
    """Render the help of ``fr3d`` and of every command. Returns how many commands."""
    from flows.cli import build_parser

    parser = build_parser()
    parser.format_help()
    commands = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    subparsers = {name: p for action in commands for name, p in action.choices.items()}
    for p in subparsers.values():
        p.format_help()
    return len(subparsers)


def pipeline_steps(scratch: Path) -> list[tuple[str, list[str]]]:
    """The one-sequence pipeline: the tiny world's val split (12 frames), a student of a few steps on it."""
    students = scratch / "students"
    return [
        ("render", ["render", "--world", "tiny", "--splits", "val", "--workers", "1", "--no-progress"]),
        ("ingest", ["ingest", "--dataset", "synthetic"]),
        ("extract", ["extract", "--splits", "val", "--workers", "1", "--no-progress"]),
        ("train", ["train-student", "--variants", "A6", "--train", "synthetic/val", "--steps", "4", "--batch", "2",
                   "--max-horizon", "2", "--out", str(students), "--no-progress"]),
        ("evaluate", ["evaluate", "--splits", "val", "--students", "A6={student}", "--no-shipped", "--horizons",
                      "frames:1,3", "--baselines", "oracle", "copy-last", "--no-runtime", "--tag", "smoke",
                      "--no-progress"]),
    ]


def run_pipeline(scratch: Path, log=print) -> None:
    """Each step as a user runs it (the venv's ``fr3d``), FR3D_DATA and FR3D_CACHE in ``scratch``."""
    fr3d = Path(sys.executable).parent / "fr3d"
    env = {**os.environ, "FR3D_DATA": str(scratch / "data"), "FR3D_CACHE": str(scratch / "cache")}
    for name, args in pipeline_steps(scratch):
        if any("{student}" in a for a in args):
            student = next((scratch / "students").glob("A6/*/student.safetensors"))
            args = [a.replace("{student}", str(student)) for a in args]
        t0 = time.perf_counter()
        done = subprocess.run([str(fr3d), *args], env=env, capture_output=True, text=True, check=False)
        if done.returncode != 0:
            raise SystemExit(f"smoke: `fr3d {' '.join(args)}` failed (exit {done.returncode}):\n"
                             f"{(done.stdout + done.stderr)[-3000:]}")
        log(f"  {name:<9} {time.perf_counter() - t0:5.1f} s")


def main() -> int:
    t0 = time.perf_counter()
    print(f"smoke: {check_imports()} modules import; ", end="", flush=True)
    print(f"{check_help()} commands' help renders ({time.perf_counter() - t0:.1f} s)", flush=True)
    with tempfile.TemporaryDirectory(prefix="fr3d-smoke-") as scratch:
        print("smoke: a one-sequence pipeline", flush=True)
        run_pipeline(Path(scratch), log=lambda line: print(line, flush=True))
    print(f"smoke passed in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
