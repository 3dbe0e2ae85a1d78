"""The artefact catalogue (pipeline/infra/paths.py): one home for where the pipeline writes."""

import importlib.util
import re

from pipeline.infra import paths

ROOT = paths.REPO_ROOT
# an artefact folder made in place: a literal joined onto a root instead of paths.artefact(NAME)
BUILT_IN_PLACE = re.compile(r"(cache_root|results_dir|data_root)\(\)\s*/\s*[\"']")


def test_every_artefact_has_its_own_place_under_its_root(tmp_path, monkeypatch):
    monkeypatch.setenv("FR3D_DATA", str(tmp_path / "data"))
    monkeypatch.setenv("FR3D_CACHE", str(tmp_path / "cache"))
    where = {name: paths.artefact(name) for name in paths.CATALOGUE}
    assert len(set(where.values())) == len(where)
    for name, path in where.items():
        a = paths.CATALOGUE[name]
        root = tmp_path / ("data" if a.root == "data" else "cache")
        assert path.is_relative_to(root) and path != root, name
        assert importlib.util.find_spec(a.writer) is not None, f"{name}: no module {a.writer}"
    other = tmp_path / "elsewhere"
    assert paths.artefact("rollouts", other) == other / "results" / "rollouts"
    assert paths.tokens_dir() == where["tokens"] and paths.manifests_dir() == where["manifests"]


def test_no_module_builds_an_artefact_folder_outside_the_catalogue():
    found = [f"{f.relative_to(ROOT)}:{n}: {line.strip()}"
             for pkg in ("pipeline", "flows") for f in sorted((ROOT / pkg).rglob("*.py"))
             if f != ROOT / "pipeline" / "infra" / "paths.py"
             for n, line in enumerate(f.read_text().splitlines(), 1) if BUILT_IN_PLACE.search(line)]
    assert not found, "use paths.artefact(NAME) (add the artefact to paths.CATALOGUE):\n" + "\n".join(found)
