"""The motion curriculum's teacher becomes the default: ``fr3d ship-teacher``.

1. It finds the curriculum's four run folders as ``fr3d train-teacher-curriculum`` keyed them (its settings
   are this command's: :class:`ShipTeacherConfig` extends :class:`pipeline.teacher_curriculum.CurriculumConfig`)
   and refuses unless each stage is finished; or, with ``final_run``, from the last stage's folder back along
   each stage's ``init`` (a curriculum that finished under code or data whose keys have changed since).
2. It scores the previous default teacher and the new one alike: ``fr3d eval-teacher`` on ``splits`` and on
   ``val`` rendered with world seed ``other_seed`` (towns nobody tuned on, rendered and ingested into a folder of
   its own), and ``fr3d diagnose motion`` on ``val``. The previous weights are copied into the work folder first,
   so a rerun after the swap still compares against them; each score is a file of its own there, kept.
3. It writes each stage's curves (``loss.csv``, ``val.csv``, ``progress.png`` / ``loss.png``) to
   ``weights/<name>-curves/`` (removing the previous teacher's loose ``<name>-*loss.*`` files), the card
   ``weights/<name>.md`` (commands, stages, steps, data, training time, and the old and new scores side by side),
   and last the final stage's weights as ``weights/<name>.safetensors``.

Stores and students keyed by the old teacher's hash are stale from then on and rebuild on their next run (the
teacher's hash is in their keys); ``make reproduce`` re-ships the students on the new teacher's tokens.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path

from cache_schema.errors import ValidationError
from pipeline.infra import paths
from pipeline.infra.atomic import atomic_path, read_json, write_json
from pipeline.teacher_curriculum import CurriculumConfig

CURVE_FILES = ("loss.csv", "val.csv", "progress.png", "loss.png")
STAGES = ("pairs", "recurrent", "joint", "readout")  # the curriculum's, in order


@dataclass
class ShipTeacherConfig(CurriculumConfig):
    """Settings of ``fr3d ship-teacher``: the curriculum's (to find its runs) and the scoring's."""

    previous: str | None = None  # weights scored beside the new ones (None: the default teacher before the swap)
    splits: tuple[str, ...] = ("val", "zs-wide", "zs-12hz")  # synthetic splits of $FR3D_CACHE scored
    other_world: str = "default"  # world preset whose val split is rendered with other_seed
    other_seed: int = 7  # its world seed (the default world's is 0)
    probe_pairs: int = 48_000  # pairs the motion diagnosis' encoder probe is fitted on
    name: str = "cut3r-tiny-synthetic"  # file stem in the weights folder
    weights_dir: str | None = None  # where the weights, curves and card go (None: the checkout's weights/)
    work: str | None = None  # previous weights and scores (None: $FR3D_CACHE/ship-teacher/<new sha256[:12]>)
    # the last stage's run folder (readout; or joint, for a curriculum run before stage 4 existed), the others found
    # back along each one's init (None: every stage found by the curriculum's keys)
    final_run: str | None = None


def stage_runs(cfg: CurriculumConfig) -> dict[str, Path]:
    """Each finished stage's run folder, in order; a stage not yet finished is a :class:`ValidationError`."""
    runs: dict[str, Path] = {}
    weights = None
    configs = {"pairs": lambda _: cfg.pair(), "recurrent": cfg.recurrent, "joint": cfg.joint, "readout": cfg.readout}
    for stage in STAGES:
        run = configs[stage](weights).run_dir()
        _require_finished(stage, run, "; run `make teacher-curriculum` until it is (same FR3D_CACHE and flags), or, "
                                      "for a curriculum that finished under code or data keyed otherwise, name its "
                                      "last stage's run folder with --final-run")
        runs[stage], weights = run, str(run / "teacher.safetensors")
    return runs


def runs_from_final(final: Path) -> dict[str, Path]:
    """The stage runs that led to the run folder ``final``, each found from the next one's ``init``: ``final`` is
    the readout stage's (it trains the ray-map path alone), or the joint stage's where a curriculum ended there."""
    config = final / "config.json"
    if not config.is_file():
        raise ValidationError(str(config), "no stage config here; name a run folder of the curriculum")
    last = read_json(config)
    if "window_lengths" not in last or "pairs_per_step" in last or "window_steps" in last:
        raise ValidationError(str(config), "not a joint or readout run folder; name the curriculum's last run "
                                           "(readout, or joint where it ended there)")
    stages = STAGES if last.get("ray_path_only") else STAGES[:-1]
    runs = {stages[-1]: final}
    for stage, after in zip(stages[-2::-1], stages[:0:-1]):
        config = runs[after] / "config.json"
        if not config.is_file():
            raise ValidationError(str(config), "no stage config here; name a run folder of the curriculum")
        runs[stage] = Path(read_json(config)["init"]).parent
    for stage, run in runs.items():
        _require_finished(stage, run)
    return {k: runs[k] for k in stages}


def _require_finished(stage: str, run: Path, hint: str = "") -> None:
    if not (run / "teacher.safetensors").is_file():
        raise ValidationError(str(run), f"curriculum stage {stage!r} is not finished (no teacher.safetensors){hint}")


def _find_runs(cfg: ShipTeacherConfig, target: Path) -> tuple[dict[str, Path], ShipTeacherConfig]:
    """The stage runs, and the config (its ``init`` the curriculum's, hashed as it was before the swap) that finds
    them. After the swap the curriculum's default init (the default teacher's file, ``target``) is the new teacher,
    so the runs are found through the previous teacher kept in the work folder named after the teacher in place."""
    from pipeline.data.stores import teacher_identity

    previous = None
    if target.is_file():
        work = Path(cfg.work) if cfg.work else paths.artefact("teacher-ship") / teacher_identity(target).sha256[:12]
        previous = work / "previous.safetensors" if (work / "previous.safetensors").is_file() else None
    if cfg.final_run:
        runs = runs_from_final(Path(cfg.final_run))
        init = Path(read_json(runs["pairs"] / "config.json")["init"])
        final = teacher_identity(final_weights(runs)).sha256
        if previous and init.is_file() and teacher_identity(init).sha256 == final:
            init = previous  # the init was the default file, which now holds the new teacher
        return runs, dataclasses.replace(cfg, init=str(init))
    try:
        return stage_runs(cfg), cfg
    except ValidationError as missing:
        if previous is None:
            raise
        alt = dataclasses.replace(cfg, init=str(previous))
        try:
            return stage_runs(alt), alt
        except ValidationError:
            raise missing from None


def _scores_key(cfg: ShipTeacherConfig, weights: Path) -> str:
    from pipeline.data.stores import teacher_identity

    from pipeline.reporting.teacher_quality import READOUT_S

    d = {k: getattr(cfg, k) for k in ("splits", "other_world", "other_seed", "probe_pairs", "seed")}
    d["readout_s"] = READOUT_S  # scores kept from before the readout was scored lack it: scored again
    d["weights"] = teacher_identity(weights).sha256  # a work folder reused across curricula scores each teacher
    return hashlib.sha256(json.dumps(d, sort_keys=True, default=list).encode()).hexdigest()[:8]


def _kept(path: Path, compute) -> dict:
    """The JSON that ``compute()`` writes (atomically) to ``path``, computed only if it is not there yet."""
    if not path.is_file():
        compute(path)
    return read_json(path)


def _other_world_cache(cfg: ShipTeacherConfig, work: Path, log) -> Path:
    """Render and ingest ``other_world``'s val with ``other_seed`` into ``work``; the cache root of its manifest."""
    from pipeline.stages.ingest import IngestConfig, ingest_frames
    from pipeline.stages.render import RenderConfig, render_world

    root = work / f"{cfg.other_world}-seed{cfg.other_seed}"
    render_world(RenderConfig(world=cfg.other_world, seed=cfg.other_seed, splits=("val",),
                              out=str(root / "synthetic")), progress=False, log=log)
    ingest_frames(IngestConfig(dataset="synthetic", root=str(root / "synthetic"), splits=("val",)),
                  cache=root / "cache", log=log)
    return root / "cache"


def score_teacher(weights: Path, cfg: ShipTeacherConfig, work: Path, role: str, log=print) -> dict:
    """``eval-teacher`` on the splits and the other seed's val, ``diagnose motion`` on val (its whole-sequence
    figures are eval-teacher's on val); each kept in ``work`` as ``<role>-*.json``."""
    from pipeline.stages.eval_teacher import EvalTeacherConfig, evaluate_teacher
    from pipeline.studies.motion_diagnosis import MotionDiagnosisConfig, diagnose_motion

    out = work / f"{role}-{_scores_key(cfg, weights)}"

    def splits(path: Path):
        evaluate_teacher(EvalTeacherConfig(weights=str(weights), splits=tuple(cfg.splits), device=cfg.device,
                                           out=str(path)), log=log)

    def other(path: Path):
        cache = _other_world_cache(cfg, work, log)
        evaluate_teacher(EvalTeacherConfig(weights=str(weights), splits=("val",), device=cfg.device, out=str(path)),
                         log=log, cache=cache)

    def motion(path: Path):
        diagnose_motion(MotionDiagnosisConfig(weights=str(weights), probe_pairs=cfg.probe_pairs, sequences=False,
                                              seed=cfg.seed, out=str(path)), log=log)

    scores = {"splits": _kept(out / "eval-teacher.json", splits)["splits"],
              "other_seed": _kept(out / "eval-teacher-other-seed.json", other)["splits"],
              "motion": _kept(out / "motion-diagnosis.json", motion)}
    if "val" in scores["splits"]:
        scores["motion"]["sequences"] = scores["splits"]["val"]
    return scores


@dataclass(frozen=True)
class TeacherTargets:
    """What the motion curriculum's teacher is for (issue 33's "done when"), checked on the card."""

    fresh_corr: float = 0.9  # fresh val pairs: decoded against true step length, at k = 1 and 3
    step_corr: float = 0.8  # whole sequences, every split scored: decoded against true step length
    ratio: tuple[float, float] = (0.8, 1.25)  # motion ratio (decoded / true path) before and from frame 16
    val_ate: float = 2.0  # val whole-sequence ATE (m)
    val_abs_rel: float = 0.16  # val depth AbsRel under scale and shift
    # val: CUT3R-Prompt's readout a second ahead below Copy Last's (eval-teacher's ``readout``; the demo report scores
    # it on the rollout windows)


def teacher_checks(old: dict, new: dict, targets: TeacherTargets = TeacherTargets()) -> list[dict]:
    """The new teacher's scores against ``targets`` (and, on the splits but val, its depth against the previous
    teacher's): rows of check, value (None where not scored), target and holds."""
    rows = []

    def check(what: str, value: float | None, lo: float | None = None, hi: float | None = None, note: str = ""):
        target = (f"{lo:g} - {hi:g}" if lo is not None and hi is not None else
                  f">= {lo:g}" if lo is not None else f"<= {hi:.3g}{note}")
        holds = value is not None and (lo is None or value >= lo) and (hi is None or value <= hi)
        rows.append({"check": what, "value": value, "target": target, "holds": bool(holds)})

    for k, r in new["motion"]["fresh"].items():
        check(f"fresh val pairs, step-length corr at k = {k[1:]}", r["corr"], lo=targets.fresh_corr)
    scored = {**new["splits"], **{f"{s} (other seed)": v for s, v in new["other_seed"].items()}}
    for split, r in scored.items():
        check(f"{split}: step-length corr", r["motion_corr"], lo=targets.step_corr)
        for part, where in (("early", "before"), ("late", "from")):
            check(f"{split}: motion ratio {where} frame {r['late_from']}", r["motion_ratio"][part], *targets.ratio)
    for split, r in new["splits"].items():
        abs_rel = r["depth"]["scale_shift"]["abs_rel"]
        if split == "val":
            check("val: ATE (m)", r["pose"]["ate"], hi=targets.val_ate)
            check("val: AbsRel s+s", abs_rel, hi=targets.val_abs_rel)
            ro = r.get("readout")
            if ro:
                check(f"val: CUT3R-Prompt AbsRel s+s {ro['seconds']:g} s ahead", ro["prompt"], hi=ro["copy_last"],
                      note=" (Copy Last)")
        elif split in old["splits"]:
            check(f"{split}: AbsRel s+s", abs_rel, hi=old["splits"][split]["depth"]["scale_shift"]["abs_rel"],
                  note=" (previous)")
    return rows


def _value_text(v: float | None) -> str:
    return "-" if v is None else f"{v:.3f}"


def final_weights(runs: dict[str, Path]) -> Path:
    """The weights the curriculum ends with: its last stage's."""
    return runs[list(runs)[-1]] / "teacher.safetensors"


def _stage_rows(runs: dict[str, Path]) -> list[dict]:
    """Per stage: steps, batch, wall time over its sessions, data and last val scores."""
    from pipeline.training.training_run import MetricsLog

    rows = []
    for stage, run in runs.items():
        c = read_json(run / "config.json")
        loss = MetricsLog.read(run / "loss.csv")
        val = MetricsLog.read(run / "val.csv")
        batch = (f"{c['pairs_per_step']} pairs" if stage == "pairs" else f"{c['frames_per_step']} frames")
        rows.append({"stage": stage, "run": run.name, "steps": c["steps"], "batch": batch, "lr": c["lr"],
                     "data": data_text(c["data"]), "seconds": MetricsLog.wall_seconds(loss),
                     "val": {k: v for k, v in (val[-1] if val else {}).items() if k != "step"},
                     "windows": c.get("window_lengths")})
    return rows


def data_text(specs: list[str]) -> str:
    """The ``dataset/split`` manifests a stage read, each with its sequence and frame counts as ingested now (a
    split not ingested here is named alone)."""
    from pipeline.data.frames import sequence_ids
    from pipeline.data.manifests import load_manifest

    parts = []
    for spec in specs:
        try:
            table = load_manifest(*spec.split("/", 1))
        except ValidationError:
            parts.append(spec)
            continue
        parts.append(f"{spec} ({len(sequence_ids(table)):,} sequences, {table.num_rows:,} frames)")
    return ", ".join(parts)


def _curve_files(runs: dict[str, Path]) -> list[tuple[Path, str]]:
    """Each stage's curve files, with their names in the curves folder (``<stage>-<file>``)."""
    return [(run / f, f"{stage}-{f}") for stage, run in runs.items() for f in CURVE_FILES if (run / f).is_file()]


def _copy_curves(files: list[tuple[Path, str]], dest: Path) -> None:
    dest.mkdir(parents=True, exist_ok=True)
    for source, name in files:
        with atomic_path(dest / name) as tmp:
            shutil.copyfile(source, tmp)


def curriculum_flags(cfg: CurriculumConfig) -> str:
    """The flags of ``make teacher-curriculum`` / ``make ship-teacher`` (``CURRICULUM_FLAGS``) that give ``cfg``'s
    curriculum: its fields that differ from the defaults, but where it ran (threads, device)."""
    default = CurriculumConfig()
    flags = []
    for f in dataclasses.fields(CurriculumConfig):
        value = getattr(cfg, f.name)
        if f.name in ("threads", "device") or value == getattr(default, f.name):
            continue
        values = value if isinstance(value, (tuple, list)) else (value,)
        flags.append(f"--{f.name.replace('_', '-')} " + " ".join(map(str, values)))
    return " ".join(flags)


def card_text(cfg: ShipTeacherConfig, weights: Path, runs: dict[str, Path], old: dict, new: dict,
              previous: Path, curves: list[str], init_sha: str, flags: str = "") -> str:
    """The new default teacher's card (``init_sha``: the curriculum's init, hashed before the swap; ``flags``: the
    curriculum's, as :func:`curriculum_flags` gives them)."""
    from fr3d_core.teacher.checkpoint import load_teacher
    from pipeline.data.stores import teacher_identity
    from pipeline.infra.machine import machine_description
    from pipeline.stages.eval_teacher import results_markdown
    from pipeline.studies.motion_diagnosis import motion_markdown

    model = load_teacher(weights)  # the new teacher, before it replaces the default (``cfg.name``'s file)
    shipped = f"{cfg.name}.safetensors"
    mc = model.config
    n_params = sum(t.numel() for t in model.state_dict().values())
    stages = _stage_rows(runs)
    lineage = ", ".join(f"a {k.removesuffix('s')} stage" for k in runs)  # pairs -> "a pair stage"
    joint = read_json(runs["joint"] / "config.json")
    warmup = joint.get("head_warmup_steps")
    encoder = ("kept throughout" if joint.get("freeze_encoder") else "kept through stages 1 and 2, trained in stage 3"
               + (f" after its {warmup} heads-only steps" if warmup else ""))
    total = sum(r["seconds"] for r in stages)
    other = f"val of the `{cfg.other_world}` world rendered with world seed {cfg.other_seed}"
    flags = f" CURRICULUM_FLAGS='{flags}'" if flags else ""
    start = (f"the previous default teacher (sha256 `{init_sha[:12]}`)" if init_sha == teacher_identity(previous).sha256
             else f"`{Path(cfg.init).name}` (sha256 `{init_sha[:12]}`)")
    lines = [
        f"# {cfg.name}: the small teacher shipped with fr3d", "",
        f"`{shipped}` holds a `{mc.name}` teacher (the official CUT3R structure at small widths: encoder "
        f"{mc.enc_dim} x {mc.enc_depth} blocks, decoders {mc.dec_dim} x {mc.dec_depth}, {mc.state_size} state tokens; "
        f"{n_params:,} parameters; sha256 `{teacher_identity(weights).sha256[:12]}`), trained by the project's motion curriculum "
        f"(CroCo -> DUSt3R -> CUT3R's lineage: {lineage}; "
        "docs/teacher-curriculum.md). "
        "The model config is in the file's safetensors metadata (`fr3d teacher inspect`).", "",
        "## How it was made", "", "```bash",
        f"FR3D_DATA=$HOME/fr3d-data FR3D_CACHE=$HOME/fr3d-cache make teacher-curriculum{flags}   # resumable: rerun after a stop",
        f"FR3D_DATA=$HOME/fr3d-data FR3D_CACHE=$HOME/fr3d-cache make ship-teacher{flags}   # this card", "```", "",
        "Once this file is in place, the curriculum's default init is this teacher itself; to make it again, start "
        "from the previous one (the file as it was before the commit that brought this one: `git log -- "
        f"weights/{shipped}`), e.g. `git show <that commit>^:weights/{shipped} > previous.safetensors` and "
        "`fr3d train-teacher-curriculum --init previous.safetensors`; to make this card again in a cache that lacks "
        "the previous teacher, `make ship-teacher CURRICULUM_FLAGS='--init previous.safetensors --previous "
        "previous.safetensors'`.", "",
        f"From {start} (its encoder {encoder}), seed {cfg.seed}. Training time is the stages' `loss.csv` "
        "clock summed over sessions (building the encoder-token bank and loading the frames not counted); the "
        f"scores below were computed on {machine_description()['summary']}:", "",
        "| stage | run folder | steps x batch | windows | lr | data | training time | last val scores |",
        "|---|---|---|---|---|---|---|---|"]
    for r in stages:
        val = ", ".join(f"{k} {float(v):.3g}" for k, v in r["val"].items() if v not in ("", None)) or "-"
        # the recurrent stage's windows grow in turn; the joint and readout stages draw one of their lengths per window
        windows = (" -> " if r["stage"] == "recurrent" else ", ").join(map(str, r["windows"])) if r["windows"] else "pairs"
        lines.append(f"| {r['stage']} | `{r['run']}` | {r['steps']:,} x {r['batch']} | {windows} | {r['lr']:g} | "
                     f"{r['data']} | {r['seconds']:,.0f} s ({r['seconds'] / 3600:.1f} h) | {val} |")
    lines += [f"| all | | | | | | {total:,.0f} s ({total / 3600:.1f} h) | |", "",
              f"Curves (each stage's `loss.csv`, `val.csv` and picture): `{cfg.name}-curves/` "
              f"({', '.join(curves)}).", "",
              "## Targets", "",
              "What the curriculum was for (docs/teacher-curriculum.md), on the scores below:", "",
              "| check | this teacher | target | holds |", "|---|---|---|---|",
              *(f"| {c['check']} | {_value_text(c['value'])} | {c['target']} | {'yes' if c['holds'] else '**no**'} |"
                for c in teacher_checks(old, new)), "",
              "## Scores, the previous teacher and this one", "",
              f"Previous: `{previous.name}` (sha256 `{teacher_identity(previous).sha256[:12]}`). `fr3d eval-teacher` "
              f"(whole sequences, state carried; depth beyond 80 m not scored):", "",
              results_markdown(old["splits"], ("new", new["splits"]), label="previous"), "",
              f"The same on {other}:", "",
              results_markdown(old["other_seed"], ("new", new["other_seed"]), label="previous"), "",
              f"`fr3d diagnose motion` on val (probe fitted on {cfg.probe_pairs:,} pairs of `synthetic/train`; the "
              "sequence columns are eval-teacher's on val):", "",
              motion_markdown(old["motion"], ("new", new["motion"]), label="previous")]
    return "\n".join(lines) + "\n"


def ship_teacher(cfg: ShipTeacherConfig, log=print) -> dict:
    """Score the previous and the new teacher, then put the new one in place with its curves and card."""
    from pipeline.data.stores import teacher_identity

    out_dir = Path(cfg.weights_dir) if cfg.weights_dir else paths.WEIGHTS_DIR
    target = out_dir / f"{cfg.name}.safetensors"
    flags = curriculum_flags(cfg)  # as asked: after the swap _find_runs points init at the kept previous teacher
    runs, cfg = _find_runs(cfg, target)
    final = final_weights(runs)
    sha = teacher_identity(final).sha256
    work = Path(cfg.work) if cfg.work else paths.artefact("teacher-ship") / sha[:12]
    work.mkdir(parents=True, exist_ok=True)
    previous = work / "previous.safetensors"
    if previous.is_file() and cfg.previous and teacher_identity(cfg.previous).sha256 != teacher_identity(previous).sha256:
        raise ValidationError(str(cfg.previous), f"this work folder already keeps another previous teacher ({previous})")
    if not previous.is_file():  # before the swap: the default as it stands, unless told
        source = Path(cfg.previous) if cfg.previous else target
        if not source.is_file():
            raise ValidationError(str(source), "no previous teacher to score beside the new one (--previous)")
        if teacher_identity(source).sha256 == sha:
            raise ValidationError(str(source), "is already the new teacher; name the old one with --previous")
        with atomic_path(previous) as tmp:
            shutil.copyfile(source, tmp)
    init_sha = teacher_identity(cfg.init).sha256
    old = score_teacher(previous, cfg, work, "previous", log)
    new = score_teacher(final, cfg, work, "new", log)
    # the card is built from the new weights before anything in the weights folder changes, and the weights go
    # in last: a failure on the way leaves the previous teacher in place with its own card
    curves = _curve_files(runs)
    text = card_text(cfg, final, runs, old, new, previous, curves=[name for _, name in curves], init_sha=init_sha,
                     flags=flags)
    _copy_curves(curves, out_dir / f"{cfg.name}-curves")
    for stale in (*out_dir.glob(f"{cfg.name}-loss.*"), *out_dir.glob(f"{cfg.name}-finetune-loss.*")):
        stale.unlink()  # the previous teacher's curves, named as if they were the default's
    card = target.with_suffix(".md")
    with atomic_path(card) as tmp:
        tmp.write_text(text)
    with atomic_path(target) as tmp:
        shutil.copyfile(final, tmp)
    write_json(work / "config.json", asdict(cfg))
    log(f"shipped {target} (card {card})")
    return {"weights": str(target), "card": str(card), "work": str(work), "previous": old, "new": new,
            "runs": {k: str(v) for k, v in runs.items()}}
