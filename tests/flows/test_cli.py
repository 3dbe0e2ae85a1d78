"""The fr3d command: stage subcommands, help on every option, bad input as a one-line error."""

from __future__ import annotations

import pytest

from flows.cli import build_parser, main


def test_every_option_has_help():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    assert {"render", "ingest", "eval-teacher", "demo"} <= set(sub.choices)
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


def _eval_teacher_parser():
    """A parser with the derived ``eval-teacher`` (pipeline.cli.teacher.register_eval_teacher) on its own,
    until pipeline/cli/teacher_training.py hands its registration over to it."""
    import argparse

    from pipeline.cli.teacher import register_eval_teacher

    parser = argparse.ArgumentParser(prog="fr3d")
    register_eval_teacher(parser.add_subparsers(dest="command", required=True))
    return parser


def test_render_and_ingest_flags_are_the_config_fields():
    from pipeline.infra.config_args import config_from_args
    from pipeline.stages.ingest import IngestConfig
    from pipeline.stages.render import RenderConfig

    parser = build_parser()
    args = parser.parse_args(["render", "--world", "tiny", "--splits", "val", "train", "--seed", "3",
                              "--out", "x", "--no-progress"])
    assert config_from_args(RenderConfig, args) == RenderConfig(world="tiny", splits=("val", "train"), seed=3,
                                                                out="x")
    args = parser.parse_args(["ingest", "--options", '{"camera": "FRONT", "max_frames": 5}', "--force"])
    # the dataset defaults to the flow's ("synthetic"); JSON options keep their types
    assert config_from_args(IngestConfig, args) == IngestConfig(options={"camera": "FRONT", "max_frames": 5},
                                                                force=True)


def test_help_is_the_comment_beside_the_field(capsys):
    with pytest.raises(SystemExit):
        main(["render", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "parallel render processes (default: 2)" in out and "{default,full,teacher,teacher-mixed,teacher-motion,tiny}" in out


@pytest.mark.parametrize(("argv", "message"), [
    (["render", "--world", "huge"], "invalid choice: 'huge'"),
    (["ingest", "--dataset", "nope"], "invalid choice: 'nope'"),
    (["ingest", "--options", "{camera: FRONT}"], "argument --options: not JSON"),
    (["ingest", "--options", '["FRONT"]'], "argument --options: expected a JSON object"),
])
def test_bad_flags_are_usage_errors(argv, message, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2 and message in capsys.readouterr().err


def test_eval_teacher_arguments_are_the_config_fields():
    from pipeline.infra.config_args import config_from_args
    from pipeline.stages.eval_teacher import EvalTeacherConfig

    parser = _eval_teacher_parser()
    assert config_from_args(EvalTeacherConfig, parser.parse_args(["eval-teacher", "w.safetensors"])) == \
        EvalTeacherConfig(weights="w.safetensors")
    args = parser.parse_args(["eval-teacher", "w.safetensors", "--splits", "val", "--max-sequences", "1",
                              "--max-depth", "50", "--device", "cuda:1", "--out", "r.json"])
    assert config_from_args(EvalTeacherConfig, args) == EvalTeacherConfig(
        weights="w.safetensors", splits=("val",), max_sequences=1, max_depth=50.0, device="cuda:1", out="r.json")


@pytest.mark.skipif(__import__("torch").cuda.is_available(), reason="needs a machine without a CUDA device")
def test_eval_teacher_on_cuda_without_a_gpu_is_a_one_line_error(tiny_world_copy, roots, tmp_path, capsys):
    from pipeline.cli import run
    from tests.factories import micro_teacher_file

    assert main(["ingest", "--splits", "val"]) == 0
    weights = micro_teacher_file(tmp_path / "micro.safetensors")
    capsys.readouterr()
    assert run(_eval_teacher_parser(), ["eval-teacher", str(weights), "--splits", "val", "--device", "cuda"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no CUDA device" in err
    assert not (roots[1] / "results").exists()  # refused before any scoring


@pytest.mark.gpu
@pytest.mark.skipif(not __import__("torch").cuda.is_available(), reason="needs a CUDA device")
def test_eval_teacher_scores_on_cuda_match_cpu(tiny_world_copy, roots, tmp_path):
    import json

    from pipeline.cli import run
    from tests.factories import micro_teacher_file

    assert main(["ingest", "--splits", "val"]) == 0
    weights = str(micro_teacher_file(tmp_path / "micro.safetensors"))
    for device in ("cpu", "cuda"):
        out = str(tmp_path / f"{device}.json")
        assert run(_eval_teacher_parser(), ["eval-teacher", weights, "--splits", "val", "--device", device,
                                            "--out", out]) == 0
    cpu, cuda = (json.loads((tmp_path / f"{d}.json").read_text())["splits"]["val"] for d in ("cpu", "cuda"))
    assert cuda["frames"] == cpu["frames"]
    for align in ("scale_shift", "median", "none"):
        assert cuda["depth"][align]["abs_rel"] == pytest.approx(cpu["depth"][align]["abs_rel"], rel=1e-3, abs=1e-4)
    assert cuda["pose"]["ate"] == pytest.approx(cpu["pose"]["ate"], rel=1e-3, abs=1e-4)
