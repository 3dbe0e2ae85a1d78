"""Where things live: one data root and one cache root, both overridable by environment."""

from __future__ import annotations

import os
from pathlib import Path

from cache_schema import constants as C


def data_root() -> Path:
    """Raw datasets: ``$FR3D_DATA`` (default ``./data``)."""
    return Path(os.environ.get(C.ENV_DATA_ROOT, C.DEFAULT_DATA_ROOT)).absolute()


def cache_root() -> Path:
    """Derived artefacts: ``$FR3D_CACHE`` (default ``./cache``)."""
    return Path(os.environ.get(C.ENV_CACHE_ROOT, C.DEFAULT_CACHE_ROOT)).absolute()


def manifests_dir(cache: Path | None = None) -> Path:
    return (cache or cache_root()) / C.MANIFESTS_DIR


def manifest_dataset_dir(dataset: str, cache: Path | None = None) -> Path:
    return manifests_dir(cache) / f"{C.COL_DATASET}={dataset}"


def manifest_split_dir(dataset: str, split: str, cache: Path | None = None) -> Path:
    return manifest_dataset_dir(dataset, cache) / f"{C.COL_SPLIT}={split}"


def tokens_dir(cache: Path | None = None) -> Path:
    return (cache or cache_root()) / C.TOKENS_DIR


def results_dir(cache: Path | None = None) -> Path:
    return (cache or cache_root()) / C.RESULTS_DIR


# The folder holding the packages (pipeline, fr3d_core, ...): the checkout, or site-packages of an install. Child
# processes (``python -m pipeline...``) start here so that they import this code.
REPO_ROOT = Path(__file__).resolve().parents[2]
# The small teacher trained by the project on the synthetic world ships with the code: in a checkout (and an
# editable install) it is the folder weights/ beside the packages; a wheel carries the same files as the package
# data of ``fr3d_weights`` (setup.py), installed beside ``pipeline`` in site-packages.
WEIGHTS_DIR = next((d for d in (REPO_ROOT / "weights", REPO_ROOT / "fr3d_weights") if d.is_dir()), REPO_ROOT / "weights")
DEFAULT_TEACHER = "cut3r-tiny-synthetic.safetensors"


def default_teacher_weights() -> Path:
    return WEIGHTS_DIR / DEFAULT_TEACHER


# Students trained by the project (make reproduce) on the shipped teacher's tokens of the full synthetic world;
# the evaluation shows them next to the students a run trains, as "<variant>-shipped".
SHIPPED_STUDENTS = {"A2-shipped": "fr3d-tiny-A2-full.safetensors", "A6-shipped": "fr3d-tiny-A6-full.safetensors"}


def shipped_students() -> dict[str, Path]:
    """Method id -> weights of the shipped students present in this checkout (or wheel)."""
    return {sid: WEIGHTS_DIR / name for sid, name in SHIPPED_STUDENTS.items() if (WEIGHTS_DIR / name).is_file()}
