"""The fr3d command: stage subcommands, help on every option, bad input as a one-line error."""

from __future__ import annotations

import pytest

from flows.cli import build_parser, main


def test_every_option_has_help():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    assert {"render", "ingest", "demo"} <= set(sub.choices)
    for name, p in sub.choices.items():
        for action in p._actions:
            if action.dest != "help" and not action.__class__.__name__.endswith("ParsersAction"):
                assert action.help, f"fr3d {name} {action.option_strings or action.dest} has no help"


def test_render_then_ingest_then_error(roots, capsys):
    assert main(["render", "--world", "tiny", "--splits", "val", "--workers", "1", "--no-progress"]) == 0
    assert main(["ingest", "--dataset", "synthetic"]) == 0
    out = capsys.readouterr().out
    assert "val" in out and "12 frames" in out
    png = roots[0] / "synthetic" / "val" / "seq_0000" / "rgb" / "frame_0002.png"
    png.write_bytes(png.read_bytes()[:50])
    assert main(["ingest", "--dataset", "synthetic"]) == 2
    err = capsys.readouterr().err
    assert "frame_0002.png: truncated PNG" in err and "Traceback" not in err


def test_help_exits_cleanly(capsys):
    with pytest.raises(SystemExit) as e:
        main(["ingest", "--help"])
    assert e.value.code == 0
    assert "--dataset" in capsys.readouterr().out
