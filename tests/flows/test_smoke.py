"""flows/smoke.py: its import and help checks cover every module and every command (the one-sequence pipeline
is `make smoke` itself; its stages have their own tests)."""

from __future__ import annotations

from pathlib import Path

from flows import smoke

REPO = Path(__file__).resolve().parents[2]


def test_every_module_of_the_packages_is_imported():
    on_disk = {".".join(p.relative_to(REPO).with_suffix("").parts).removesuffix(".__init__")
               for package in smoke.PACKAGES for p in (REPO / package).rglob("*.py") if p.name != "__main__.py"}
    assert set(smoke.module_names()) == on_disk
    assert smoke.check_imports() == len(on_disk)


def test_every_command_help_renders():
    from flows.cli import build_parser

    parser = build_parser()
    listed = parser.format_help()
    n = smoke.check_help()
    assert n >= 17
    for command in ("render", "ingest", "extract", "train-student", "evaluate", "demo", "forecast"):
        assert command in listed
