"""Bad-input corpus: inputs that must never give a silently wrong result.

Each case feeds one bad file or setting to the real entry point of its stage (the function the command and
the flow call, or the command itself where its exit code and one-line message matter) and checks three
things: the error is one line naming the file (or the frame) and the rule, what the stage wrote before is
intact, and nothing is written where it must not be. Several cases were silently wrong before the rule they
check existed (a path that climbs out of the dataset root was read, a deleted token chunk read as zeros, a
frame re-extracted at another size was used with the old intrinsics); they say so in their docstring.

Stages: ``ingest`` (adapters and the manifest write), ``manifest`` (reading a manifest), ``frames`` (decoding
a manifest's files), ``tokens`` (opening a token store), ``weights`` (teacher and student files).
The real full-disk case (a tiny tmpfs in a user namespace) is ``exhaustive``: ``FR3D_FAULTS=full``.
"""

from __future__ import annotations

import errno
import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from tests.fixtures.nuscenes import VERSION, write_nuscenes
from tests.fixtures.re10k import DRE_CLIP, write_dre10k
from safetensors.torch import save_file

from cache_schema import constants as C
from cache_schema import token_store as TS
from cache_schema.errors import ValidationError
from cache_schema.manifest import FrameRecord, records_to_table
from fr3d_core.student.checkpoint import load_student, save_student
from fr3d_core.student.config import StudentConfig
from fr3d_core.student.model import Forecaster
from fr3d_core.teacher.checkpoint import load_checkpoint, load_teacher, save_teacher
from fr3d_core.weights import CheckpointError
from pipeline import cli
from pipeline.data import images
from pipeline.data.frames import load_sequences
from pipeline.stages.ingest import ingest_frames
from pipeline.data.manifests import dataset_root_of, load_manifest, manifest_path
from pipeline.data.token_windows import TokenWindows
from tests.factories import fake_token_store, micro_teacher_file

quiet = {"log": lambda *_: None}
REPO = Path(__file__).resolve().parents[2]


def _digest(folder: Path) -> dict[str, str]:
    """sha256 of every file under ``folder``: "earlier outputs intact" means this is unchanged."""
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(Path(folder).rglob("*")) if p.is_file()}


def _one_line(e: BaseException | str, *parts: str) -> str:
    msg = str(e.value if hasattr(e, "value") else e).strip()
    assert "\n" not in msg, msg
    for part in parts:
        assert part in msg, f"{part!r} not in {msg!r}"
    return msg


# --- a hand-made dataset and its manifest, written as the ingest stage writes one ----------------------

W, H = 8, 6


def _frame(root: Path, i: int, *, ext: str = "png", size=(W, H), depth=True, motion=True, seq="s") -> FrameRecord:
    rng = np.random.default_rng(i)
    img = rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8)
    rel = f"{seq}/rgb/{i}.{ext}"
    (root / rel).parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(root / rel), img)
    rec = FrameRecord(dataset="hand", split="val", sequence_id=seq, frame_index=i, timestamp_ns=i * 100_000_000,
                      image_path=rel, width=size[0], height=size[1], fx=10.0, fy=10.0, cx=3.5, cy=2.5,
                      cam_to_world=np.eye(4))
    if depth:
        rec.depth_path, rec.depth_kind = f"{seq}/depth/{i}.png", "dense"
        images.write_depth(root / rec.depth_path, np.full((size[1], size[0]), 5.0))
    if motion:
        rec.motion_mask_path = f"{seq}/motion/{i}.png"
        images.write_mask(root / rec.motion_mask_path, np.eye(size[1], size[0], dtype=bool))
    return rec


def _write_manifest(cache: Path, records: list[FrameRecord], root: Path) -> Path:
    """The records as the split's manifest (unvalidated: writing bad manifests is the point)."""
    table = records_to_table(records)
    meta = {**table.schema.metadata, C.META_DATASET_ROOT: str(root).encode()}
    path = manifest_path("hand", "val", cache)
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table.replace_schema_metadata(meta), path)
    return path


@pytest.fixture
def hand(tmp_path):
    """(dataset root, cache, records of 3 good frames); the manifest is written by each test."""
    root, cache = tmp_path / "data" / "hand", tmp_path / "cache"
    return root, cache, [_frame(root, i) for i in range(3)]


def _load(cache: Path, **kw):
    """What the extract and evaluate stages do: read the manifest, then decode its frames."""
    table = load_manifest("hand", "val", cache=cache)
    return load_sequences(table, dataset_root_of(table), derived_root=cache / C.DERIVED_DIR / "hand", **kw)[0]


# --- ingest ----------------------------------------------------------------------------------------------


@pytest.fixture
def dre(tmp_path):
    """A Dynamic-RE10K tree ingested once (split ``test``): (root, cache, manifest path, its bytes)."""
    root = write_dre10k(tmp_path / "data")
    cache = tmp_path / "cache"
    ingest_frames("dre10k", root=str(root), cache=cache, splits=["test"], **quiet)
    path = manifest_path("dre10k", "test", cache)
    return root, cache, path, path.read_bytes()


@pytest.mark.bad_input("dre10k scene name escapes the derived root")
def test_dre10k_scene_name_with_dotdot_writes_nothing_outside(dre, tmp_path):
    """Was silently wrong: the scene name is a folder of the derived masks, so ``../`` wrote them outside
    $FR3D_CACHE/derived (over anything there)."""
    root, cache, path, good = dre
    meta = root / "test" / "metadata" / f"{DRE_CLIP}.json"
    data = json.loads(meta.read_text())
    data["scene_name"] = "../../../../escaped"
    meta.write_text(json.dumps(data))
    # the clip's mask folder is named after the scene: put the masks where that name points
    shutil.copytree(root / "test" / "binary_masks" / DRE_CLIP, tmp_path / "escaped")
    with pytest.raises(ValidationError) as e:
        ingest_frames("dre10k", root=str(root), cache=cache, splits=["test"], **quiet)
    _one_line(e, "dre10k: derived file 'test/../../../../escaped/motion/", "leaves the derived root")
    assert path.read_bytes() == good
    assert not list(tmp_path.rglob("escaped/motion"))


@pytest.fixture
def nusc(tmp_path):
    root = tmp_path / "data" / "nuscenes"
    write_nuscenes(root)
    cache = tmp_path / "cache"
    ingest_frames("nuscenes", root=str(root), cache=cache, splits=["mini_val"], **quiet)
    path = manifest_path("nuscenes", "mini_val", cache)
    return root, cache, path, path.read_bytes()


def _edit_table(root: Path, name: str, edit) -> None:
    path = root / VERSION / f"{name}.json"
    rows = json.loads(path.read_text())
    edit(rows)
    path.write_text(json.dumps(rows))


@pytest.mark.bad_input("nuscenes camera channel escapes the derived root")
def test_nuscenes_channel_with_dotdot_writes_nothing_outside(nusc, tmp_path):
    """Was silently wrong: the sequence id ``<scene>_<channel>`` is a folder of the derived depth and masks."""
    root, cache, path, good = nusc
    channel = "CAM_FRONT/../../../../escaped"

    def rename(rows):
        next(r for r in rows if r["channel"] == "CAM_FRONT")["channel"] = channel

    _edit_table(root, "sensor", rename)
    with pytest.raises(ValidationError) as e:
        ingest_frames("nuscenes", root=str(root), cache=cache, splits=["mini_val"], options={"camera": channel},
                      **quiet)
    _one_line(e, "nuscenes: derived file 'scene-0103_CAM_FRONT/../../../../escaped/", "leaves the derived root")
    assert path.read_bytes() == good
    assert not (tmp_path / "escaped").exists()


@pytest.mark.bad_input("nuscenes image outside the dataset root")
def test_nuscenes_image_path_outside_the_root_is_refused(nusc):
    """Was silently wrong: ``../`` in a sample_data filename put another folder's image in the manifest."""
    root, cache, path, good = nusc
    moved = []

    def climb(rows):
        for sd in rows:
            if sd["filename"].startswith("sweeps/CAM_FRONT/"):
                moved.append((sd["filename"], "../elsewhere/" + Path(sd["filename"]).name))
                sd["filename"] = moved[-1][1]

    _edit_table(root, "sample_data", climb)
    (root.parent / "elsewhere").mkdir()
    for src, dst in moved:
        shutil.copy(root / src, root / dst)
    with pytest.raises(ValidationError) as e:
        ingest_frames("nuscenes", root=str(root), cache=cache, splits=["mini_val"], **quiet)
    _one_line(e, "nuscenes/mini_val/scene-0103_CAM_FRONT/frame 1: path '../elsewhere/", "leaves the dataset root")
    assert path.read_bytes() == good


def _full_disk_write(table, where, **kw):
    """pyarrow's write on a full disk: part of the file, then ENOSPC naming no file."""
    Path(where).write_bytes(b"PAR1 part of a file")
    raise OSError(errno.ENOSPC, "Error writing bytes to file. Detail: [errno 28] No space left on device")


@pytest.mark.bad_input("disk full while ingesting (simulated ENOSPC)")
def test_ingest_on_a_full_disk_is_one_line_and_keeps_the_manifest(roots, monkeypatch, capsys):
    root, cache = write_dre10k(roots[0]), roots[1]
    assert cli.main(["ingest", "--dataset", "dre10k", "--root", str(root), "--splits", "test"]) == 0
    path = manifest_path("dre10k", "test", cache)
    before = _digest(path.parent)
    capsys.readouterr()
    monkeypatch.setattr(pq, "write_table", _full_disk_write)
    assert cli.main(["ingest", "--dataset", "dre10k", "--root", str(root), "--splits", "test", "--force"]) == 2
    _one_line(capsys.readouterr().err, f"fr3d ingest: error: {path}: no space left on device",
              "earlier outputs are intact")
    assert _digest(path.parent) == before  # the old manifest, and no temporary beside it


_TMPFS_SCRIPT = """
set -u
mount -t tmpfs -o size=3m tmpfs "$CACHE" || exit 90
export FR3D_CACHE="$CACHE"
"$PY" -m pipeline.cli ingest --dataset dre10k --root "$ROOT" --splits test > /dev/null || exit 91
sha256sum "$MANIFEST" > "$OUT/before"
dd if=/dev/zero of="$CACHE/filler" bs=64k 2> /dev/null
"$PY" -m pipeline.cli ingest --dataset dre10k --root "$ROOT" --splits test --force 2> "$OUT/err"
echo $? > "$OUT/rc"
sha256sum -c --quiet "$OUT/before" && echo intact > "$OUT/intact"
ls -a "$(dirname "$MANIFEST")" > "$OUT/listing"
"""


@pytest.mark.exhaustive
@pytest.mark.bad_input("disk full while ingesting (tmpfs)")
def test_ingest_on_a_real_full_tmpfs(tmp_path):
    """A real full disk: a 3 MB tmpfs as $FR3D_CACHE in a user and mount namespace, filled up."""
    if not shutil.which("unshare") or subprocess.run(["unshare", "-r", "-m", "true"], check=False).returncode:
        pytest.skip("no unprivileged user/mount namespaces here to mount a tmpfs")
    root = write_dre10k(tmp_path / "data")
    cache, out = tmp_path / "cache", tmp_path / "out"
    cache.mkdir()
    out.mkdir()
    manifest = manifest_path("dre10k", "test", cache)
    env = {"PATH": "/usr/bin:/bin", "PY": sys.executable, "CACHE": str(cache), "ROOT": str(root),
           "MANIFEST": str(manifest), "OUT": str(out)}
    r = subprocess.run(["unshare", "-r", "-m", "sh", "-c", _TMPFS_SCRIPT], env=env, cwd=REPO, timeout=120,
                       check=False)
    assert r.returncode == 0, r.returncode
    assert (out / "rc").read_text().strip() == "2"
    _one_line((out / "err").read_text(), "fr3d ingest: error: ", "no space left on device")
    assert (out / "intact").is_file()  # the manifest of the first run, byte for byte
    assert not [n for n in (out / "listing").read_text().split() if n.endswith(".tmp")]


@pytest.mark.bad_input("relative dataset root")
def test_a_relative_root_is_recorded_absolute(tmp_path, monkeypatch):
    """Was silently wrong: ``--root data/x`` was recorded as given, so a stage run from another folder read
    the files of whatever ``data/x`` is there."""
    write_dre10k(tmp_path / "data")
    monkeypatch.chdir(tmp_path)
    cache = tmp_path / "cache"
    ingest_frames("dre10k", root="data/dynamic_re10k", cache=cache, splits=["test"], **quiet)
    monkeypatch.chdir(tmp_path / "data")
    table = load_manifest("dre10k", "test", cache=cache)
    assert dataset_root_of(table) == tmp_path / "data" / "dynamic_re10k"
    assert len(load_sequences(table, dataset_root_of(table))[0]) == 4
    with pytest.raises(ValidationError) as e:
        load_sequences(table, Path("dynamic_re10k"))
    _one_line(e, "manifest of dre10k/test: dataset root 'dynamic_re10k' is not an absolute path")


# --- manifest --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("name", "column", "bad", "rule"), [
    pytest.param("manifest path climbs out of the root", C.COL_IMAGE, "../other/rgb/1.png",
                 "path '../other/rgb/1.png' leaves the dataset root", marks=pytest.mark.bad_input("manifest ../ path")),
    pytest.param("absolute manifest path", C.COL_DEPTH, "/etc/hosts.png",
                 "path '/etc/hosts.png' leaves the dataset root", marks=pytest.mark.bad_input("manifest absolute path")),
    pytest.param("derived path climbs out of the derived root", C.COL_MOTION, "derived://../../x/1.png",
                 "path '../../x/1.png' leaves the derived root", marks=pytest.mark.bad_input("manifest derived ../")),
])
def test_manifest_paths_stay_in_their_root(hand, name, column, bad, rule):
    """Was silently wrong: the reader joined any path to the root, so it read a file of another dataset."""
    root, cache, recs = hand
    other = root.parent / "other"
    shutil.copytree(root / "s", other)  # a readable file where the bad path points
    setattr(recs[1], column, bad)
    path = _write_manifest(cache, recs, root)
    before = _digest(root.parent)
    with pytest.raises(ValidationError) as e:
        _load(cache, motion=True)
    _one_line(e, f"{path}: hand/val/s/frame 1: {rule}")
    assert _digest(root.parent) == before


@pytest.mark.bad_input("manifest with a missing column")
def test_manifest_missing_column(hand):
    root, cache, recs = hand
    path = _write_manifest(cache, recs, root)
    t = pq.read_table(path)
    pq.write_table(t.drop_columns([C.COL_FY]), path)
    with pytest.raises(ValidationError) as e:
        load_manifest("hand", "val", cache=cache)
    _one_line(e, f"{path}: manifest: missing columns ['fy']")


@pytest.mark.bad_input("manifest with duplicate (sequence, frame) rows")
def test_manifest_duplicate_frame_rows(hand):
    root, cache, recs = hand
    path = _write_manifest(cache, [*recs, _frame(root, 1)], root)
    with pytest.raises(ValidationError) as e:
        load_manifest("hand", "val", cache=cache)
    _one_line(e, f"{path}: hand/val/s/frame 1: duplicate frame_index 1 in hand/val/s")


@pytest.mark.bad_input("sequence id with a slash")
def test_manifest_sequence_id_must_be_a_plain_name(hand):
    """Was silently wrong: sequence ids name folders of derived files and results; ``a/b`` nests them."""
    root, cache, _ = hand
    path = _write_manifest(cache, [_frame(root, i, seq="../s") for i in range(2)], root)
    with pytest.raises(ValidationError) as e:
        load_manifest("hand", "val", cache=cache)
    _one_line(e, f"{path}: hand/val/../s/frame 0: sequence_id '../s' must be a plain name")


@pytest.mark.bad_input("truncated manifest parquet")
def test_truncated_manifest_parquet(hand, capsys):
    root, cache, recs = hand
    path = _write_manifest(cache, recs, root)
    path.write_bytes(path.read_bytes()[:300])
    with pytest.raises(ValidationError) as e:
        load_manifest("hand", "val", cache=cache)
    _one_line(e, f"{path}: not a readable Parquet file", "fr3d ingest --dataset hand --force")


# --- frames ----------------------------------------------------------------------------------------------


@pytest.mark.bad_input("frames re-extracted at another size")
def test_images_of_another_size_than_the_manifest(hand):
    """Was silently wrong: frames replaced at another resolution (RE10K frames are extracted by the user)
    were used with the intrinsics of the old size."""
    root, cache, recs = hand
    _write_manifest(cache, recs, root)
    for i in range(3):
        _frame(root, i, size=(16, 12))
    with pytest.raises(ValidationError) as e:
        _load(cache)
    _one_line(e, "hand/val/s/frame 0: s/rgb/0.png: image is 16x12 but the manifest says 8x6")


@pytest.mark.bad_input("one image of another size")
def test_one_image_of_another_size(hand):
    """Before: numpy's "all input arrays must have the same shape", naming no file."""
    root, cache, recs = hand
    _write_manifest(cache, recs, root)
    _frame(root, 2, size=(8, 5))
    with pytest.raises(ValidationError) as e:
        _load(cache)
    _one_line(e, "hand/val/s/frame 2: s/rgb/2.png: image is 8x5 but the manifest says 8x6")


@pytest.mark.bad_input("depth map of another size than its image")
def test_depth_of_another_size(hand):
    """Was silently wrong: depth maps all of another size were stacked and scored against resized images."""
    root, cache, recs = hand
    _write_manifest(cache, recs, root)
    for r in recs:
        images.write_depth(root / r.depth_path, np.full((12, 16), 5.0))
    with pytest.raises(ValidationError) as e:
        _load(cache)
    _one_line(e, "hand/val/s/frame 0: s/depth/0.png: depth_path file is 16x12 but the manifest says 8x6")


@pytest.mark.bad_input("depth on some frames only")
def test_depth_on_some_frames_is_invalid_there_not_dropped(hand):
    """Was silently wrong: a sequence whose first frame had no depth (a LiDAR sweep too far in time) lost the
    depth of every frame; one whose later frame had none failed on ``None.startswith``."""
    root, cache, recs = hand
    recs[0].depth_path, recs[0].depth_kind = None, "none"
    _write_manifest(cache, recs, root)
    s = _load(cache)
    assert s.depth is not None and s.depth.shape == (3, H, W)
    assert (s.depth[0] == 0).all() and (s.depth[1:] == 5.0).all()  # 0 = invalid, the others as stored


@pytest.mark.bad_input("motion masks on some frames only")
def test_motion_masks_on_some_frames_only(dre):
    """Before: ``'NoneType' object has no attribute 'startswith'`` (the test clip's last mask is missing)."""
    _, cache, path, good = dre
    table = load_manifest("dre10k", "test", cache=cache)
    with pytest.raises(ValidationError) as e:
        load_sequences(table, dataset_root_of(table), derived_root=cache / C.DERIVED_DIR / "dre10k", motion=True)
    _one_line(e, f"dre10k/test/{DRE_CLIP}/frame 3: no motion_mask_path: 3 of the sequence's 4 frames have a motion_mask_path")
    assert path.read_bytes() == good


@pytest.mark.bad_input("JPEG truncated after ingest")
def test_truncated_jpeg_at_read_time(hand):
    """Was silently wrong: OpenCV decodes a truncated JPEG with grey rows and only a warning on stderr."""
    root, cache, _ = hand
    recs = [_frame(root, i, ext="jpg") for i in range(3)]
    _write_manifest(cache, recs, root)
    jpg = root / recs[1].image_path
    jpg.write_bytes(jpg.read_bytes()[: jpg.stat().st_size // 2])
    with pytest.raises(ValidationError) as e:
        _load(cache)
    _one_line(e, f"{jpg}: truncated JPEG (no EOI marker at the end)")


@pytest.mark.bad_input("PNG with corrupt data")
def test_corrupt_png_at_read_time(hand):
    root, cache, recs = hand
    _write_manifest(cache, recs, root)
    png = root / recs[2].image_path
    data = bytearray(png.read_bytes())
    data[40:60] = bytes(20)  # inside the image data: signature and IEND intact, CRC wrong
    png.write_bytes(bytes(data))
    with pytest.raises(ValidationError) as e:
        _load(cache)
    _one_line(e, f"{png}: cannot decode image (corrupt or truncated)")


# --- tokens ----------------------------------------------------------------------------------------------


@pytest.fixture
def store(tmp_path):
    path = fake_token_store(tmp_path / "val.zarr", [6, 5])
    return path, _digest(path)


@pytest.mark.bad_input("token store with a missing spatial chunk")
def test_store_with_a_deleted_spatial_chunk(store):
    """Was silently wrong: zarr reads a missing chunk as its fill value, so training got zero tokens."""
    path, before = store
    (path / "spatial" / "c" / "3" / "0" / "0" / "0").unlink()
    with pytest.raises(ValidationError) as e:
        TokenWindows([path], max_length=5)
    _one_line(e, f"{path}/spatial: chunk c/3/0/0/0 (frames 3..3) is missing", "fr3d extract --overwrite")
    assert _digest(path) == {k: v for k, v in before.items() if k != "spatial/c/3/0/0/0"}


@pytest.mark.bad_input("token store with a missing pose chunk")
def test_store_with_a_deleted_pose_chunk(store):
    path, _ = store
    (path / "pose" / "c" / "0" / "0").unlink()
    with pytest.raises(ValidationError) as e:
        TS.validate_token_store(path)
    _one_line(e, f"{path}/pose: chunk c/0/0 (frames 0..10) is missing")


@pytest.mark.bad_input("token store with an edited schema_version")
def test_store_with_an_edited_schema_version(store):
    path, _ = store
    meta = json.loads((path / "zarr.json").read_text())
    meta["attributes"]["schema_version"] = "2.0"
    (path / "zarr.json").write_text(json.dumps(meta))
    with pytest.raises(ValidationError) as e:
        TokenWindows([path], max_length=5)
    _one_line(e, f"{path}: token store schema 2.0 is incompatible with this code (1.0)")


# --- weights ---------------------------------------------------------------------------------------------

SMALL_STUDENT = StudentConfig(name="t", pose_dim=12, spatial_dim=20, grid=(3, 4), spatial_hidden=16,
                              spatial_layers=1, spatial_heads=2, pose_hidden=8, pose_layers=1, pose_heads=2,
                              cross_layers=1)


@pytest.mark.bad_input("student weights given as the teacher")
def test_student_file_given_as_teacher_weights(tmp_path):
    """Before: "no fr3d-teacher config in the safetensors metadata", which sends one looking for damage."""
    path = tmp_path / "student.safetensors"
    save_student(Forecaster(SMALL_STUDENT), path, {"variant": "A6"})
    r = subprocess.run([sys.executable, "-m", "pipeline.cli", "teacher", "inspect", str(path)],
                       cwd=REPO, capture_output=True, text=True, timeout=120, check=False)
    assert r.returncode == 2, r.stderr
    _one_line(r.stderr, f"fr3d teacher: error: {path}: is a fr3d-student file, not a fr3d-teacher file")


@pytest.mark.bad_input("teacher weights given as a student")
def test_teacher_file_given_as_a_student(tmp_path):
    path = micro_teacher_file(tmp_path / "teacher.safetensors")
    with pytest.raises(CheckpointError) as e:
        load_student(path)
    _one_line(e, f"{path}: is a fr3d-teacher file, not a fr3d-student file")


def _teacher_with(tmp_path: Path, name: str, config_edit=None, tensor_edit=None) -> Path:
    """The micro teacher's tensors and config in a safetensors file, one of them edited."""
    good = load_teacher(micro_teacher_file(tmp_path / "good.safetensors"))
    sd = {k: v.contiguous().clone() for k, v in good.state_dict().items()}
    config = good.config.to_dict()
    (config_edit or (lambda c: None))(config)
    (tensor_edit or (lambda s: None))(sd)
    path = tmp_path / name
    save_file(sd, str(path), metadata={"format": "fr3d-teacher", "format_version": "1", "config": json.dumps(config)})
    return path


@pytest.mark.bad_input("teacher config with a wrongly typed field")
def test_teacher_config_with_a_string_for_an_int(tmp_path):
    """Before: a TypeError from deep inside the model build (``range("2")``), naming no file."""
    path = _teacher_with(tmp_path, "typed.safetensors", config_edit=lambda c: c.update(dec_depth="2"))
    with pytest.raises(CheckpointError) as e:
        load_checkpoint(path)
    _one_line(e, f"{path}: bad teacher config in the metadata: TeacherConfig field dec_depth must be int, got str")


@pytest.mark.bad_input("teacher weights holding NaN")
def test_teacher_weights_with_nan(tmp_path):
    """Was silently wrong: every token, depth and pose came out NaN, far from the file."""
    def poison(sd):
        sd["enc_norm.weight"][3] = float("nan")

    path = _teacher_with(tmp_path, "nan.safetensors", tensor_edit=poison)
    with pytest.raises(CheckpointError) as e:
        load_checkpoint(path)
    _one_line(e, f"{path}: 1 tensor(s) hold NaN or inf: enc_norm.weight")


class _Payload:
    """Unpickling this runs ``touch <marker>``: it must never happen."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (subprocess.call, (["touch", str(self.marker)],))


@pytest.mark.bad_input("plain pickle handed as weights")
def test_plain_pickle_given_as_weights(tmp_path):
    """Before: "not a readable torch checkpoint (truncated or corrupt?)", for a file that is neither."""
    import pickle

    marker = tmp_path / "ran"
    path = tmp_path / "weights.pt"
    path.write_bytes(pickle.dumps({"model": {"w": _Payload(marker)}}, protocol=4))
    legacy = tmp_path / "legacy.pt"
    torch.save({"model": {"w": torch.zeros(2)}}, legacy, _use_new_zipfile_serialization=False)
    for p in (path, legacy):
        with pytest.raises(CheckpointError) as e:
            load_checkpoint(p)
        _one_line(e, f"{p}: not a torch zip checkpoint (a plain pickle or a legacy torch.save file?)")
    assert not marker.exists()


@pytest.mark.bad_input("disk full while saving teacher weights")
def test_saving_weights_on_a_full_disk_keeps_the_old_file(tmp_path, monkeypatch):
    """Before: the safetensors error named no file and left the half-written temporary beside the weights."""
    import fr3d_core.weights as fw

    path = micro_teacher_file(tmp_path / "teacher.safetensors")
    before = _digest(tmp_path)

    def full(sd, where, metadata=None):
        Path(where).write_bytes(b"part of a file")
        raise fw.SafetensorError("Error while serializing: I/O error: No space left on device (os error 28)")

    monkeypatch.setattr(fw, "save_file", full)
    with pytest.raises(OSError) as e:
        save_teacher(load_teacher(path), path)
    assert e.value.errno == errno.ENOSPC and e.value.filename == str(path)
    _one_line(e, f"cannot write {path}: No space left on device")
    assert _digest(tmp_path) == before  # the old weights, and no temporary beside them


def _official_with(path: Path, model: str | None, cut: bool = False) -> Path:
    """The micro teacher's weights saved as the official trainer saves a checkpoint, with ``model`` as its
    args.model; ``cut``: only the first half of the file."""
    from tests.fr3d_core.teacher.helpers import save_official_checkpoint, with_official_wrapping

    sd = load_teacher(micro_teacher_file(path.with_suffix(".safetensors"))).state_dict()
    save_official_checkpoint(path, with_official_wrapping(dict(sd)), model)
    if cut:
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    return path


@pytest.mark.parametrize("name, model, cut, rule", [
    pytest.param("malformed.pth", "ARCroco3DStereo(ARCroco3DStereoConfig(enc_depth=6 +))", False,
                 "args.model: not a Python expression", marks=pytest.mark.bad_input("official model string malformed")),
    pytest.param("mismatch.pth", "CUT3R_512", False, "does not match preset 'cut3r-512-dpt' (sizes from its args.model)",
                 marks=pytest.mark.bad_input("official weights unlike their model string")),
    pytest.param("cut.pth", "CUT3R_512", True, "not a readable torch checkpoint (truncated or corrupt?)",
                 marks=pytest.mark.bad_input("official checkpoint truncated")),
])
def test_bad_official_checkpoint_given_to_extract(roots, capsys, name, model, cut, rule):
    """The official file's sizes come from its model string: one that cannot be read, weights that do not
    match it, or a cut file stop ``fr3d extract`` with one line naming the file, before any store exists."""
    from tests.fr3d_core.teacher.helpers import CUT3R_512_STRING

    root, cache = write_dre10k(roots[0]), roots[1]
    assert cli.main(["ingest", "--dataset", "dre10k", "--root", str(root), "--splits", "test"]) == 0
    weights = _official_with(roots[0] / name, CUT3R_512_STRING if model == "CUT3R_512" else model, cut)
    before = _digest(cache)
    capsys.readouterr()
    assert cli.main(["extract", "--dataset", "dre10k", "--splits", "test", "--weights", str(weights),
                     "--no-progress"]) == 2
    _one_line(capsys.readouterr().err, f"fr3d extract: error: {weights}: {rule}")
    assert _digest(cache) == before and not (cache / C.TOKENS_DIR).exists()  # no store, no identity memo


@pytest.mark.bad_input("evaluation horizons longer than every sequence")
def test_evaluate_with_no_window_that_fits_names_the_store(tiny_trained, roots, capsys):
    """Horizons no sequence is long enough for used to end in a KeyError deep in the report: now one line
    naming the store, the sequence lengths and a way out, with no table or report written."""
    teacher, student = tiny_trained
    out = roots[1] / "no-window"
    assert cli.main(["evaluate", "--splits", "val", "--students", f"A6={student}", "--teacher-weights", str(teacher),
                     "--no-shipped", "--horizons", "frames:30", "--no-pictures", "--no-runtime",
                     "--out", str(out), "--no-progress"]) == 2
    _one_line(capsys.readouterr().err, "fr3d evaluate: error: ", ".zarr: no evaluation window fits in any sequence (",
              "--horizons frames:1,3")
    assert not (out / "report.md").exists() and not (out / "results.csv").exists()


@pytest.mark.bad_input("token store named without its dataset")
def test_a_store_spec_without_a_dataset_is_one_line(tiny_trained, roots, capsys):
    """``--train val`` (not ``synthetic/val``) used to end in a tuple-unpacking traceback."""
    out = roots[1] / "students-bad"
    assert cli.main(["train-student", "--train", "val", "--steps", "1", "--out", str(out), "--no-progress"]) == 2
    _one_line(capsys.readouterr().err, "fr3d train-student: error: val: a token store is named dataset/split")
    assert not out.exists()
