"""``fr3d teacher inspect`` on the presets and on official checkpoints of other sizes, through the real command
line entry point."""

from __future__ import annotations

import argparse

import pytest
import torch

from fr3d_core.teacher.checkpoint import save_teacher
from fr3d_core.teacher.config import CUT3R_TINY
from pipeline.cli import build_parser, main

from tests.fr3d_core.teacher.helpers import (
    CUT3R_512_STRING,
    official_key_shapes,
    save_official_checkpoint,
    tiny_teacher,
    with_official_wrapping,
)


@pytest.fixture(scope="module")
def tiny_files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("teacher_cli")
    model = tiny_teacher()
    save_teacher(model, folder / "teacher.safetensors")
    torch.save({"model": with_official_wrapping(model.state_dict()), "epoch": 1}, folder / "tiny.pth")
    return folder, model.num_parameters()


def test_inspect_official_preset(tmp_path, capsys):
    # Full-size shapes at no cost: every tensor is a stride-0 view of one stored float.
    one = torch.zeros(1)
    path = tmp_path / "cut3r_512_dpt_4_64.pth"
    torch.save(
        {"model": {f"module.{k}": one.expand(s) for k, s in official_key_shapes().items()}, "epoch": 9}, path
    )
    assert main(["teacher", "inspect", str(path)]) == 0
    out = capsys.readouterr().out
    assert "cut3r-512-dpt" in out and "official torch checkpoint" in out
    assert "793,307,858" in out and "1,236" in out
    assert "336x512 (HxW) -> 21x32 patches" in out
    assert "(1, 768)" in out and "(1, 21, 32, 3328)" in out
    assert main(["teacher", "inspect", str(path), "--size", "144x512"]) == 0
    assert "(1, 9, 32, 3328)" in capsys.readouterr().out


def test_inspect_tiny_safetensors_and_pth(tiny_files, capsys):
    folder, n_params = tiny_files
    assert main(["teacher", "inspect", str(folder / "teacher.safetensors"), "--sha256"]) == 0
    out = capsys.readouterr().out
    assert "cut3r-tiny" in out and "fr3d safetensors" in out and f"{n_params:,}" in out
    assert f"(1, 9, 14, {CUT3R_TINY.spatial_dim})" in out and f"(1, {CUT3R_TINY.dec_dim})" in out
    assert "weights sha256" in out
    assert (
        main(["teacher", "inspect", str(folder / "tiny.pth"), "--preset", "cut3r-tiny", "--size", "48x80"])
        == 0
    )
    assert f"(1, 3, 5, {CUT3R_TINY.spatial_dim})" in capsys.readouterr().out


def test_inspect_errors_are_one_line(tmp_path, tiny_files, capsys):
    folder, _ = tiny_files
    cut = tmp_path / "cut.pth"
    cut.write_bytes((folder / "tiny.pth").read_bytes()[:1000])
    assert main(["teacher", "inspect", str(cut), "--preset", "cut3r-tiny"]) == 2
    err = capsys.readouterr().err
    assert "cut.pth: not a readable torch checkpoint" in err and "Traceback" not in err
    assert main(["teacher", "inspect", str(folder / "tiny.pth")]) == 2  # tiny weights, official preset
    assert "does not match preset 'cut3r-512-dpt'" in capsys.readouterr().err
    st = str(folder / "teacher.safetensors")
    assert main(["teacher", "inspect", st, "--preset", "cut3r-512-dpt"]) == 2
    assert "holds preset 'cut3r-tiny'" in capsys.readouterr().err
    assert main(["teacher", "inspect", st, "--size", "50x80"]) == 2
    assert "multiples of the patch size 16" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["teacher", "inspect", st, "--size", "wide"])


def test_every_teacher_option_has_help():
    def subparsers(parser):
        return next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))

    teacher = subparsers(build_parser()).choices["teacher"]
    inspect = subparsers(teacher).choices["inspect"]
    for action in inspect._actions:
        assert action.help, f"fr3d teacher inspect {action.option_strings or action.dest} has no help"
    assert {"--size", "--preset", "--sha256"} <= {o for a in inspect._actions for o in a.option_strings}


@pytest.mark.parametrize("name, head, tensors, params, spatial", [
    ("dpt-small", "dpt", "600", "58,210,418", "(1, 3, 4, 160)"),
    ("linear-small", "linear", "420", "1,225,511", "(1, 3, 4, 160)"),
])
def test_inspect_prints_the_sizes_an_official_checkpoint_states(parity_checkpoints, capsys, name, head, tensors,
                                                               params, spatial):
    assert main(["teacher", "inspect", str(parity_checkpoints[name]), "--size", "48x64"]) == 0
    out = capsys.readouterr().out
    lines = dict(line.split(None, 1) if "  " not in line else [s.strip() for s in line.split("  ", 1)]
                 for line in out.strip().splitlines())
    assert lines["preset"] == f"cut3r-64-{head}-custom" and lines["sizes from"] == "its args.model"
    assert lines["head"] == f"{head}; input long side 64 px"
    assert lines["encoder"] == "64 wide, 3 blocks, 2 heads; ray-map encoder 2 blocks, 16 heads"
    assert lines["decoders"] == "32 wide, 4 blocks, 2 heads (state decoder 4); heads read dec[0, 2, 3, 4]"
    assert lines["state"] == "28 tokens; pose memory 8 tokens x 64, 2 heads, 2 read / 2 write"
    assert lines["tensors"] == tensors and lines["parameters"] == params
    assert lines["spatial tokens"].startswith(spatial) and lines["pose token"] == "(1, 32)"


def _official_tiny(path, model_string):
    """The tiny teacher's weights in the official layout, with ``model_string`` as its args.model."""
    return save_official_checkpoint(path, with_official_wrapping(tiny_teacher().state_dict()), model_string)


def test_inspect_refuses_bad_official_files_in_one_line(tmp_path, capsys):
    bad = _official_tiny(tmp_path / "malformed.pth", CUT3R_512_STRING.replace("enc_depth=24", "enc_depth='24'"))
    mismatch = _official_tiny(tmp_path / "mismatch.pth", CUT3R_512_STRING)  # tiny keys, 512 string
    cut = tmp_path / "cut.pth"
    cut.write_bytes(mismatch.read_bytes()[: mismatch.stat().st_size // 2])
    for path, rule in (
        (bad, "args.model: enc_depth: expected a positive int, got '24'"),
        (mismatch, "does not match preset 'cut3r-512-dpt' (sizes from its args.model): "),
        (cut, "not a readable torch checkpoint (truncated or corrupt?)"),
    ):
        assert main(["teacher", "inspect", str(path)]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"fr3d teacher: error: {path}: {rule}") and "\n" not in err, err
