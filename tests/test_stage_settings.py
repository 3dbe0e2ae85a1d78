"""Every stage setting is declared once, as a field of the stage's config dataclass.

For each stage this walks every field of its config against its ``fr3d`` subcommand and its Prefect flow:
(a) the command has a flag (or positional) whose ``dest`` is the field, and parsing the command with no
arguments builds the dataclass default; (b) the flow has a parameter of that name with the same default
(tuples and lists compare equal: Prefect hands tuples over as JSON lists); (c) neither the command nor the
flow has a stage setting the config lacks: anything beside the fields is on a short, explained list.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import inspect
from dataclasses import dataclass, field
from typing import Any

import pytest

from pipeline.infra.config_args import config_from_args

# Destinations every command may have that are no stage setting: argparse's own and the dispatch target.
ARGPARSE_DESTS = frozenset({"help", "func"})


@dataclass(frozen=True)
class Stage:
    """One stage: its config, its ``fr3d`` subcommand and its flow, and what either sets otherwise."""

    id: str
    config: str  # "module:ConfigClass"
    command: str  # fr3d subcommand
    flow: str | None  # "module:flow_object"; None: the stage has no flow of its own
    argv: tuple[str, ...] = ()  # the least the command needs to parse (positionals)
    argv_fields: dict[str, Any] = field(default_factory=dict)  # the fields those arguments set
    # fields the command does not take as one flag of their own, each for a reason given at the stage
    cli_sets: frozenset[str] = frozenset()
    flow_sets: frozenset[str] = frozenset()  # likewise for the flow
    # names beside the fields that the command / flow may have: runner and display options, not settings
    cli_extra: frozenset[str] = frozenset()
    flow_extra: frozenset[str] = frozenset()
    # fields a named schedule sets: the flow parameter defaults to None (the schedule's value) and the flag is
    # absent from the parsed arguments unless given
    from_schedule: frozenset[str] = frozenset()


# A free dict and a nested dataclass of loss weights have no flag and no JSON-friendly flow parameter; tests and
# ablation scripts set them from Python, so the trainers' commands and flows leave them out.
PROGRAMMATIC = frozenset({"model_overrides", "loss"})
# Display options of a command: how it reports, not what the stage computes.
DISPLAY = frozenset({"no_progress", "verbose"})

STAGES = [
    Stage("render", "pipeline.stages.render:RenderConfig", "render", "flows.data:render_world_flow", cli_extra=DISPLAY),
    Stage("ingest", "pipeline.stages.ingest:IngestConfig", "ingest", "flows.data:ingest_frames_flow"),
    Stage(
        "extract", "pipeline.stages.extract:ExtractConfig", "extract", "flows.tokens:extract_tokens_flow",
        # the command extracts several splits, one config per split, from its --splits list
        cli_sets=frozenset({"split"}),
        cli_extra=DISPLAY | {"splits"},
    ),
    Stage(
        "train-student", "pipeline.training.student_runs:StudentTrainConfig", "train-student",
        "flows.student:train_student_flow",
        # one config per variant, from the --variants list; the loss weights are --loss-* flags
        cli_sets=frozenset({"model_overrides", "variant"}),
        flow_sets=PROGRAMMATIC | {"variant"},
        # variants: the list looped over; schedule: a named recipe that sets steps, batch, lr, ... (the fields
        # it sets are still each a flag); nproc: how many torchrun processes share one run, at_once: how many
        # runs share the machine; neither is what a run trains
        cli_extra=DISPLAY | {"variants", "schedule", "nproc", "at_once"},
        flow_extra=frozenset({"variants", "schedule", "nproc", "at_once"}),
        from_schedule=frozenset({"steps", "batch", "lr", "warmup_steps", "min_lr_ratio"}),
    ),
    Stage(
        "train-teacher", "pipeline.stages.train_teacher:TeacherTrainConfig", "train-teacher",
        "flows.teacher:train_teacher_flow",
        cli_sets=frozenset({"model_overrides"}),  # the loss weights are --loss-* flags
        flow_sets=PROGRAMMATIC,
        cli_extra=DISPLAY,
        # evaluate: whether the flow scores the trained teacher afterwards (eval-teacher's own stage)
        flow_extra=frozenset({"evaluate"}),
    ),
    Stage("evaluate", "pipeline.stages.evaluate:EvalConfig", "evaluate", "flows.evaluate:evaluate_rollouts_flow",
          cli_extra=DISPLAY),
    # No flow of its own: a diagnosis is read at a terminal. what: which diagnosis; out: where its rows go
    Stage("diagnose", "pipeline.studies.diagnose:DiagnoseConfig", "diagnose probe", None,
          cli_extra=frozenset({"out", "verbose"})),
    Stage("diagnose-motion", "pipeline.studies.motion_diagnosis:MotionDiagnosisConfig", "diagnose motion", None,
          argv=("teacher.safetensors",), argv_fields={"weights": "teacher.safetensors"},
          cli_extra=frozenset({"verbose"})),
    # No flows of their own yet: the curriculum's stages are hours-long runs started at a terminal (make
    # teacher-pairs), each resumed by its own command.
    Stage("train-teacher-pairs", "pipeline.stages.teacher_motion:PairStageConfig", "train-teacher-pairs", None,
          cli_extra=DISPLAY),
    Stage("train-teacher-recurrent", "pipeline.stages.teacher_motion:RecurrentStageConfig", "train-teacher-recurrent",
          None, argv=("pairs.safetensors",), argv_fields={"init": "pairs.safetensors"}, cli_extra=DISPLAY),
    Stage("train-teacher-curriculum", "pipeline.teacher_curriculum:CurriculumConfig", "train-teacher-curriculum",
          None, cli_extra=DISPLAY),
    # No flow of its own: an export is one window's files for a viewer, made at a terminal or in a notebook.
    Stage("export", "pipeline.tools.export:ExportConfig", "export", None),
    # No flow of its own: a forecast of one clip is made at a terminal. input: the positional INPUT
    Stage("forecast", "pipeline.tools.forecast:ForecastConfig", "forecast", None, argv=("clip",),
          argv_fields={"input": "clip"}, cli_extra=frozenset({"no_progress"})),
    # No flow of its own: the train-teacher flow scores the teacher it has just trained.
    Stage("eval-teacher", "pipeline.stages.eval_teacher:EvalTeacherConfig", "eval-teacher", None,
          argv=("teacher.safetensors",), argv_fields={"weights": "teacher.safetensors"}),
    # No flow of its own: shipping writes into the checkout's weights/ (make reproduce), not a pipeline stage.
    Stage("ship-students", "pipeline.studies.ship:ShipConfig", "ship-students", None),
    Stage("ship-teacher", "pipeline.studies.ship_teacher:ShipTeacherConfig", "ship-teacher", None),
    # No flow of its own: a study is read at a terminal. student_fields: the tests' model sizes, no flag.
    Stage("cache-study", "pipeline.studies.cache_study:CacheStudyConfig", "cache study", None, argv=("val.zarr",),
          argv_fields={"store": "val.zarr"}, cli_sets=frozenset({"student_fields"}),
          cli_extra=frozenset({"quiet", "no_progress"})),
]

def _load(ref: str):
    module, name = ref.split(":")
    return getattr(importlib.import_module(module), name)


def _subcommand(parser: argparse.ArgumentParser, name: str) -> argparse.ArgumentParser:
    """The parser of ``name``: a command, or a command and its subcommand ("cache study")."""
    for part in name.split():
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        parser = sub.choices[part]
    return parser


def _default(f: dataclasses.Field):
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return inspect.Parameter.empty


def _same(a, b) -> bool:
    """Equal values, a tuple and a list of equal items included (but not False and 0, nor "x" and Path("x"))."""
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, bool) or isinstance(b, bool):
        return type(a) is type(b) and a == b
    return a == b


# ------------------------------------------------------------------------ the checks (each returns problems)


def cli_problems(cls, p: argparse.ArgumentParser, argv=(), argv_fields=None, sets=frozenset()) -> list[str]:
    """Fields without a flag, and flags whose default is not the field's default."""
    dests = {a.dest.split(".", 1)[0] for a in p._actions}  # "loss.beta": a flag of the nested field loss
    problems = [f"no flag for {f.name}" for f in dataclasses.fields(cls) if f.name not in dests | sets]
    args = p.parse_args(list(argv))
    built = config_from_args(cls, args)
    for f in dataclasses.fields(cls):
        if f.name in sets or f.name not in dests:
            continue
        want = (argv_fields or {}).get(f.name, _default(f))
        got = getattr(built, f.name)
        if not _same(got, want):
            problems.append(f"{f.name}: command default {got!r} != config default {want!r}")
    return problems


def flow_problems(cls, fn, sets=frozenset(), from_schedule=frozenset()) -> list[str]:
    """Fields that are no flow parameter, and parameters whose default is not the field's default (None for
    the fields a schedule sets)."""
    params = inspect.signature(fn).parameters
    problems = []
    for f in dataclasses.fields(cls):
        if f.name in sets:
            continue
        if f.name not in params:
            problems.append(f"no flow parameter {f.name}")
        elif f.name in from_schedule:
            if params[f.name].default is not None:
                problems.append(f"{f.name}: flow default {params[f.name].default!r}, not None (the schedule's)")
        elif not _same(params[f.name].default, _default(f)):
            problems.append(f"{f.name}: flow default {params[f.name].default!r} != config default {_default(f)!r}")
    return problems


def extra_problems(cls, dests: set[str], allowed: frozenset[str], where: str) -> list[str]:
    """Settings of the command or flow that the config lacks (runner and display options are ``allowed``)."""
    fields = {f.name for f in dataclasses.fields(cls)}
    return [f"{where} has {n!r}, not a field of {cls.__name__}" for n in sorted(dests - fields - allowed)]


# ------------------------------------------------------------------------------------------------ the tests


def _cases(stages=STAGES) -> list:
    return [pytest.param(s, id=s.id) for s in stages]


@pytest.fixture(scope="module")
def fr3d_parser():
    from flows.cli import build_parser

    return build_parser()


@pytest.mark.parametrize("stage", _cases())
def test_every_field_is_a_flag_with_the_config_default(stage: Stage, fr3d_parser):
    p = _subcommand(fr3d_parser, stage.command)
    assert cli_problems(_load(stage.config), p, stage.argv, stage.argv_fields, stage.cli_sets) == []


@pytest.mark.parametrize("stage", _cases([s for s in STAGES if s.flow]))
def test_every_field_is_a_flow_parameter_with_the_config_default(stage: Stage):
    pytest.importorskip("prefect")
    assert flow_problems(_load(stage.config), _load(stage.flow).fn, stage.flow_sets, stage.from_schedule) == []


@pytest.mark.parametrize("stage", _cases())
def test_no_setting_outside_the_config(stage: Stage, fr3d_parser):
    cls = _load(stage.config)
    dests = {a.dest.split(".", 1)[0] for a in _subcommand(fr3d_parser, stage.command)._actions} - ARGPARSE_DESTS
    problems = extra_problems(cls, dests, stage.cli_extra, f"fr3d {stage.command}")
    if stage.flow:
        pytest.importorskip("prefect")
        params = set(inspect.signature(_load(stage.flow).fn).parameters)
        problems += extra_problems(cls, params, stage.flow_extra, f"flow of {stage.id}")
    assert problems == []


def test_every_stage_command_and_flow_is_walked(fr3d_parser):
    """A new stage command or served flow must get a row in STAGES."""
    sub = next(a for a in fr3d_parser._actions if isinstance(a, argparse._SubParsersAction))
    # teacher: `teacher inspect` reads a checkpoint, no stage; demo: the whole pipeline (flows/demo.py)
    assert set(sub.choices) - {s.command.split()[0] for s in STAGES} == {"teacher", "demo"}
    pytest.importorskip("prefect")
    import flows.serve
    from prefect import Flow

    served = {v.name for v in vars(flows.serve).values() if isinstance(v, Flow)}
    assert served == {_load(s.flow).name for s in STAGES if s.flow}


def test_the_checks_catch_a_drifted_command_and_flow():
    """The walkers above report a missing flag, a different default and a stray setting."""
    from pipeline.infra.config_args import add_config_arguments

    @dataclass
    class Demo:
        size: int = 3  # how big
        names: tuple[str, ...] = ("a",)  # which

    p = argparse.ArgumentParser()
    add_config_arguments(p, Demo, skip=("names",))
    p.add_argument("--colour", default="red", help="a setting Demo lacks")
    assert cli_problems(Demo, p) == ["no flag for names"]
    p.set_defaults(size=4)
    assert cli_problems(Demo, p) == ["no flag for names", "size: command default 4 != config default 3"]
    assert extra_problems(Demo, {"size", "colour"}, frozenset(), "cmd") == ["cmd has 'colour', not a field of Demo"]

    def flow_fn(size: int = 3, names: list[str] = ["b"]):  # noqa: B006  (a drifted default, on purpose)
        pass

    assert flow_problems(Demo, flow_fn) == ["names: flow default ['b'] != config default ('a',)"]

    def good_flow(size: int = 3, names: list[str] = ["a"]):  # noqa: B006
        pass

    assert flow_problems(Demo, good_flow) == []
