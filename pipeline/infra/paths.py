"""Where things live: one data root and one cache root, both overridable by environment, and the catalogue of
what the pipeline writes under them (:data:`CATALOGUE`, listed in docs/architecture.md): every artefact's
folder comes from :func:`artefact`."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType

from cache_schema import constants as C


def data_root() -> Path:
    """Raw datasets: ``$FR3D_DATA`` (default ``./data``)."""
    return Path(os.environ.get(C.ENV_DATA_ROOT, C.DEFAULT_DATA_ROOT)).absolute()


def cache_root() -> Path:
    """Derived artefacts: ``$FR3D_CACHE`` (default ``./cache``)."""
    return Path(os.environ.get(C.ENV_CACHE_ROOT, C.DEFAULT_CACHE_ROOT)).absolute()


def manifests_dir(cache: Path | None = None) -> Path:
    return artefact("manifests", cache)


def manifest_dataset_dir(dataset: str, cache: Path | None = None) -> Path:
    return manifests_dir(cache) / f"{C.COL_DATASET}={dataset}"


def manifest_split_dir(dataset: str, split: str, cache: Path | None = None) -> Path:
    return manifest_dataset_dir(dataset, cache) / f"{C.COL_SPLIT}={split}"


def tokens_dir(cache: Path | None = None) -> Path:
    return artefact("tokens", cache)


def results_dir(cache: Path | None = None) -> Path:
    return (cache or cache_root()) / C.RESULTS_DIR


@dataclass(frozen=True)
class Artefact:
    """One kind of thing the pipeline writes: its folder under a root, what lies inside, who writes it."""

    name: str
    root: str  # "data", "cache" or "results"
    folder: str
    layout: str  # inside the folder, by the artefact's keys
    writer: str  # the module that writes it

    def path(self, cache: Path | None = None) -> Path:
        if self.root == "data":
            return data_root() / self.folder
        return (results_dir(cache) if self.root == "results" else cache or cache_root()) / self.folder


CATALOGUE = MappingProxyType({a.name: a for a in (
    Artefact("synthetic-world", "data", "synthetic", "<split>/seq_NNNN/{rgb,depth,motion,instance}/frame_NNNN.png, "
             "meta.json; <split>/_split.json", "pipeline.stages.render"),
    Artefact("manifests", "cache", C.MANIFESTS_DIR, "dataset=<d>/split=<s>/part-0.parquet; dataset=<d>/_ingest.json",
             "pipeline.stages.ingest"),
    Artefact("tokens", "cache", C.TOKENS_DIR, "<d>/<s>/<teacher>-<sha>/<H>x<W>-<codec>.zarr", "pipeline.stages.extract"),
    Artefact("teacher-identities", "cache", "teacher-identities.json", "weights file key -> config, sha256",
             "pipeline.data.stores"),
    Artefact("teacher-runs", "cache", "teacher", "<preset>-<hash>/ (checkpoints, loss.csv, teacher.safetensors)",
             "pipeline.stages.train_teacher"),
    Artefact("teacher-motion-runs", "cache", "teacher-motion", "pair-<key>/, recurrent-<key>/, joint/, "
             "readout/, encoder-tokens/<key>/", "pipeline.stages.teacher_motion"),
    Artefact("teacher-ship", "cache", "ship-teacher", "<new sha[:12]>/ (previous.safetensors, <role>-<key>/ scores, "
             "<world>-seed<S>/ val world and manifest)", "pipeline.studies.ship_teacher"),
    Artefact("student-runs", "cache", "students", "<variant>/<preset>-<key>/ (config.json, checkpoints, loss.csv, "
             "student.safetensors)", "pipeline.stages.train_student"),
    Artefact("cache-study", "cache", "cache-study", "<dataset>-<split>-<store>/", "pipeline.studies.cache_study"),
    Artefact("rollouts", "results", "rollouts", "<tag>/ (results.parquet, paired.csv, claims.csv, report.md, PNG)",
             "pipeline.stages.evaluate"),
    Artefact("records", "results", "records", "per sequence and method, keyed by inputs and code",
             "pipeline.data.record_cache"),
    Artefact("teacher-scores", "results", "teacher", "<weights>.json, <weights>-motion.json",
             "pipeline.stages.eval_teacher"),
    Artefact("diagnose", "results", "diagnose", "<what>-<split>.csv", "pipeline.cli.diagnose"),
    Artefact("export", "results", "export", "<d>-<s>-<seq>-<start>/ (PLY, GLB, PNG, rollout.json, forecast.html)",
             "pipeline.tools.export"),
    Artefact("forecast", "results", "forecast", "<input>-<start>/ (depth PNG/npy, PLY, scene.glb, forecast.json, "
             "forecast.html)", "pipeline.tools.forecast"),
)})


def artefact(name: str, cache: Path | None = None) -> Path:
    """The folder (or file) of the catalogue's artefact ``name``."""
    return CATALOGUE[name].path(cache)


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
SHIPPED_STUDENTS = MappingProxyType({"A2-shipped": "fr3d-tiny-A2-full.safetensors", "A6-shipped": "fr3d-tiny-A6-full.safetensors"})


def shipped_students() -> dict[str, Path]:
    """Method id -> weights of the shipped students present in this checkout (or wheel)."""
    return {sid: WEIGHTS_DIR / name for sid, name in SHIPPED_STUDENTS.items() if (WEIGHTS_DIR / name).is_file()}
