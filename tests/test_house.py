"""House rules that hold across pipeline/ and flows/ (docs/architecture.md)."""

import ast

from pipeline.infra.paths import REPO_ROOT

MUTABLE = (ast.Dict, ast.DictComp, ast.Set, ast.SetComp)


def test_no_module_level_dict_or_set():
    """Module state a call could change is shared by every caller in the process (and differs between Dask
    workers): a lookup table is a MappingProxyType or a frozenset; a cache is a functools.lru_cache."""
    found = []
    for pkg in ("pipeline", "flows"):
        for f in sorted((REPO_ROOT / pkg).rglob("*.py")):
            for node in ast.parse(f.read_text()).body:
                value = node.value if isinstance(node, (ast.Assign, ast.AnnAssign)) else None
                if isinstance(value, MUTABLE):
                    found.append(f"{f.relative_to(REPO_ROOT)}:{node.lineno}")
    assert not found, "module-level dict or set: " + ", ".join(found)
