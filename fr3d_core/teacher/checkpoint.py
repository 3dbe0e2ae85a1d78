"""Loading and saving teacher weights: the official CUT3R ``.pth`` (read only) and our safetensors files.

The official file is a torch zip pickle holding ``model`` (the state dict), ``args`` (an OmegaConf object)
and ``epoch``. It is read with ``torch.load(weights_only=True)``: torch's restricted unpickler only
rebuilds tensors and plain containers, and every other global the pickle names (found beforehand by
static disassembly, nothing executed) is bound to an inert :class:`OpaqueObject` subclass, so
``args`` comes back as a placeholder and no class of the file's choosing ever runs. Globals from
``os``/``sys`` are refused outright by torch.

The sizes come from the file: ``args.model``, the constructor string upstream would ``eval``, is dug out of the
placeholder's recorded state and parsed without running it (:mod:`fr3d_core.teacher.official`). A file
without one is taken as the 512 release (preset ``cut3r-512-dpt``); a config passed in overrides both.

Mapping is strict: a ``module.`` prefix (on every key) is stripped and the DPT ``scratch.layer_rn.{0..3}``
aliases are folded onto ``scratch.layer{1..4}_rn``; any missing, unexpected or mis-shaped key is a
:class:`CheckpointError` that names the file and lists the keys.

Our own files are safetensors with the :class:`TeacherConfig` as JSON in the header metadata.
Together with :mod:`fr3d_core.weights` (the header I/O both models share), the only module of the teacher
package that touches files.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import pickle
import re
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import NamedTuple

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file
from torch import Tensor, nn

from fr3d_core.teacher.config import CUT3R_512_DPT, TeacherConfig
from fr3d_core.teacher.model import Teacher
from fr3d_core.teacher.official import ModelStringError, config_from_model_string
from fr3d_core.weights import CheckpointError, read_safetensors_header, write_safetensors

FORMAT_NAME = "fr3d-teacher"
FORMAT_VERSION = "1"
_ALIAS = re.compile(r"^(downstream_head\.dpt_(?:self|cross|rgb)\.scratch)\.layer_rn\.([0-3])\.weight$")
_LIST_LIMIT = 12  # keys listed per kind of problem in an error message
_PICKLE_PROTO = b"\x80"  # first byte of a pickle of protocol 2 or later; torch zip checkpoints start "PK"


class OpaqueObject:
    """Inert stand-in for a pickled object whose class is never imported (e.g. the OmegaConf ``args``).

    It only records what the pickle handed it: constructor arguments and ``__setstate__`` state.
    """

    pickled_name = "?"

    def __new__(cls, *args, **kwargs):
        obj = super().__new__(cls)
        obj.args, obj.state = args, None
        return obj

    def __init__(self, *args, **kwargs):
        pass

    def __setstate__(self, state) -> None:
        self.state = state

    def __repr__(self) -> str:
        return f"<opaque {self.pickled_name}>"


def _stand_in(full_name: str) -> type:
    return type(full_name.rpartition(".")[2] or "Opaque", (OpaqueObject,), {"pickled_name": full_name})


def safe_torch_load(path: str | os.PathLike) -> object:
    """Load a torch zip checkpoint with ``weights_only=True``; unknown globals become :class:`OpaqueObject`.

    Tensors are memory-mapped on the CPU.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(path, "no such file")
    with open(path, "rb") as f:
        head = f.read(2)
    if head[:1] == _PICKLE_PROTO:
        # A plain pickle (or a pre-1.6 torch.save) can only be read by running its pickle unrestricted.
        raise CheckpointError(path, "not a torch zip checkpoint (a plain pickle or a legacy torch.save file?); "
                                    "refused unread, since only zip checkpoints load without running code")
    try:
        unknown = torch.serialization.get_unsafe_globals_in_checkpoint(str(path))
        with torch.serialization.safe_globals([(_stand_in(name), name) for name in unknown]):
            return torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except pickle.UnpicklingError as e:
        raise CheckpointError(
            path, f"refused: the pickle asks for code that is never run: {_reason(e)}"
        ) from e
    except (RuntimeError, ValueError, EOFError, OSError) as e:
        raise CheckpointError(path, f"not a readable torch checkpoint (truncated or corrupt?): {e}") from e


def _reason(e: Exception) -> str:
    """The line of torch's weights-only error that says what was refused (it also suggests
    ``weights_only=False``, which is exactly what must not be done here)."""
    lines = [line.strip() for line in str(e).splitlines() if line.strip()]
    telling = [line for line in lines if re.search(r"GLOBAL|global|Can only|reduce|persistent", line)]
    return (telling or lines or [type(e).__name__])[0]


def expected_shapes(config: TeacherConfig) -> dict[str, tuple[int, ...]]:
    """Every state-dict key of a Teacher with this config and its shape (built on the meta device)."""
    return dict(_expected_shapes(config))


@functools.lru_cache(maxsize=8)
def _expected_shapes(config: TeacherConfig) -> tuple[tuple[str, tuple[int, ...]], ...]:
    with torch.device("meta"):
        model = Teacher(config)
    return tuple((k, tuple(v.shape)) for k, v in model.state_dict().items())


def _listing(keys: Iterable[str]) -> str:
    keys = sorted(keys)
    more = f", ... and {len(keys) - _LIST_LIMIT} more" if len(keys) > _LIST_LIMIT else ""
    return ", ".join(keys[:_LIST_LIMIT]) + more


def check_shapes(
    found: Mapping[str, tuple[int, ...]], expected: Mapping[str, tuple[int, ...]], where: str, preset: str,
    source: str = "",
) -> None:
    """Raise a CheckpointError listing missing, unexpected and mis-shaped keys, if there are any.

    ``source`` says where the expected sizes came from, e.g. " (sizes from its args.model)"."""
    missing = expected.keys() - found.keys()
    unexpected = found.keys() - expected.keys()
    misshaped = sorted(k for k in found.keys() & expected.keys() if tuple(found[k]) != tuple(expected[k]))
    problems = []
    if missing:
        problems.append(f"{len(missing)} missing key(s): {_listing(missing)}")
    if unexpected:
        problems.append(f"{len(unexpected)} unexpected key(s): {_listing(unexpected)}")
    if misshaped:
        shown = [f"{k} (file {tuple(found[k])}, model {tuple(expected[k])})" for k in misshaped[:_LIST_LIMIT]]
        more = f", ... and {len(misshaped) - _LIST_LIMIT} more" if len(misshaped) > _LIST_LIMIT else ""
        problems.append(f"{len(misshaped)} mis-shaped tensor(s): {', '.join(shown)}{more}")
    if problems:
        raise CheckpointError(where, f"does not match preset {preset!r}{source}: " + "; ".join(problems))


def _same_values(a: Tensor, b: Tensor) -> bool:
    if a.shape != b.shape:
        return False
    if a.is_meta or b.is_meta or (a.data_ptr() == b.data_ptr() and a.stride() == b.stride()):
        return True  # the same storage (a true alias), or nothing to compare
    return torch.equal(a, b)


def map_official_state_dict(
    raw: Mapping[str, object], config: TeacherConfig = CUT3R_512_DPT, where: str = "<state dict>",
    source: str = "",
) -> dict[str, Tensor]:
    """Official (upstream-named) state dict -> this package's names, checked strictly against ``config``.

    Args:
        raw: key -> tensor, possibly with a ``module.`` prefix on every key and with the DPT
            ``layer_rn.N`` aliases, the canonical ``layerN+1_rn`` keys, or both.
        config: the preset to map onto.
        where: file name for error messages.
        source: where ``config`` came from, for error messages (see :func:`check_shapes`).

    Returns:
        key -> tensor, exactly the keys of ``Teacher(config).state_dict()``.
    """
    not_tensors = [k for k, v in raw.items() if not isinstance(v, Tensor)]
    if not_tensors:
        raise CheckpointError(where, f"state dict holds non-tensor values under {_listing(not_tensors)}")
    sd: dict[str, Tensor] = dict(raw)  # type: ignore[arg-type]
    if sd and all(k.startswith("module.") for k in sd):
        sd = {k[len("module.") :]: v for k, v in sd.items()}
    for key in [k for k in sd if _ALIAS.match(k)]:
        m = _ALIAS.match(key)
        canonical = f"{m.group(1)}.layer{int(m.group(2)) + 1}_rn.weight"
        alias = sd.pop(key)
        if canonical not in sd:
            sd[canonical] = alias
        elif not _same_values(sd[canonical], alias):
            raise CheckpointError(where, f"{key} and its alias {canonical} hold different tensors")
    check_shapes({k: tuple(v.shape) for k, v in sd.items()}, expected_shapes(config), where, config.name, source)
    return sd


def model_string(args: object, where: str | os.PathLike = "<args>") -> str | None:
    """``args.model`` of an official checkpoint, or None if it has none.

    ``args`` is a plain mapping, or an object the safe loader left as an :class:`OpaqueObject` holding the
    state it was pickled with: an argparse namespace's attributes, or an OmegaConf DictConfig's, which keep
    the entries under ``_content``, each wrapped in a node that keeps its value under ``_val``.
    """
    state = args.state if isinstance(args, OpaqueObject) else args
    if isinstance(state, Mapping) and isinstance(state.get("_content"), Mapping):
        state = state["_content"]
    value = state.get("model") if isinstance(state, Mapping) else None
    if isinstance(value, OpaqueObject):
        value = value.state.get("_val") if isinstance(value.state, Mapping) else value
    if value is not None and not isinstance(value, str):
        raise CheckpointError(where, f"args.model is a {type(value).__name__}, not a model string")
    return value


SIZES_FROM_STRING = "its args.model"
SIZES_FROM_DEFAULT = "no model string in the file: the 512 release's"
SIZES_GIVEN = "the config given"


class OfficialCheckpoint(NamedTuple):
    """An official-format checkpoint read and mapped strictly onto its config."""

    config: TeacherConfig
    state_dict: dict[str, Tensor]
    sizes_from: str  # SIZES_FROM_STRING, SIZES_FROM_DEFAULT or SIZES_GIVEN


def official_config(obj: object, where: str | os.PathLike) -> tuple[TeacherConfig, str]:
    """The config a loaded official checkpoint describes and where it came from: its ``args.model``
    (SIZES_FROM_STRING), else the 512 release's preset (SIZES_FROM_DEFAULT)."""
    text = model_string(obj.get("args"), where) if isinstance(obj, Mapping) else None
    if text is None:
        return CUT3R_512_DPT, SIZES_FROM_DEFAULT
    try:
        return config_from_model_string(text), SIZES_FROM_STRING
    except ModelStringError as e:
        raise CheckpointError(where, f"args.model: {e}") from None


def read_official(path: str | os.PathLike, config: TeacherConfig | None = None) -> OfficialCheckpoint:
    """Safely read an official-format ``.pth`` and map its state dict strictly onto ``config`` or, where that
    is None, onto the file's own config (:func:`official_config`). Tensors are memory-mapped."""
    obj = safe_torch_load(path)
    raw = _raw_state_dict(obj, path)
    sizes_from = SIZES_GIVEN
    if config is None:
        config, sizes_from = official_config(obj, path)
    source = "" if sizes_from == SIZES_GIVEN else f" (sizes from {sizes_from})"
    return OfficialCheckpoint(config, map_official_state_dict(raw, config, str(path), source), sizes_from)


def read_official_state_dict(
    path: str | os.PathLike, config: TeacherConfig | None = None
) -> dict[str, Tensor]:
    """:func:`read_official`'s state dict."""
    return read_official(path, config).state_dict


def _raw_state_dict(obj: object, path: str | os.PathLike) -> Mapping[str, object]:
    """The state dict of a loaded official checkpoint (its ``model``, or the whole file if bare)."""
    if isinstance(obj, Mapping) and "model" in obj:
        raw = obj["model"]
    elif isinstance(obj, Mapping) and obj and all(isinstance(v, Tensor) for v in obj.values()):
        raw = obj  # a bare state dict
    else:
        top = sorted(map(str, obj.keys())) if isinstance(obj, Mapping) else type(obj).__name__
        raise CheckpointError(path, f"expected a dict with a 'model' state dict, found {top}")
    if not isinstance(raw, Mapping):
        raise CheckpointError(path, f"'model' is a {type(raw).__name__}, not a state dict")
    return raw


def check_finite(sd: Mapping[str, Tensor], where: str) -> None:
    """A NaN or inf weight makes every token NaN without an error anywhere near the file: refuse it."""
    bad = [k for k, v in sd.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if bad:
        raise CheckpointError(where, f"{len(bad)} tensor(s) hold NaN or inf: {_listing(bad)}")


def _build(config: TeacherConfig, sd: Mapping[str, Tensor], frozen: bool, where: str) -> Teacher:
    """A Teacher holding exactly these tensors (cast to the model's dtype), without a random init first."""
    check_finite(sd, where)
    with torch.device("meta"):
        model = Teacher(config)
    dtypes = {k: v.dtype for k, v in model.state_dict().items()}
    model.load_state_dict({k: v.to(dtypes[k]) for k, v in sd.items()}, strict=True, assign=True)
    return model.freeze() if frozen else model


def load_official(
    path: str | os.PathLike, config: TeacherConfig | None = None, frozen: bool = True
) -> Teacher:
    """The official checkpoint as a Teacher (frozen: eval mode, no gradients, unless ``frozen=False``), sized
    by ``config`` or, where that is None, by the file itself (:func:`official_config`)."""
    config, sd, _ = read_official(path, config)
    return _build(config, sd, frozen, str(path))


def save_teacher(model: Teacher, path: str | os.PathLike) -> str:
    """Write weights + config to a safetensors file atomically; returns :func:`weights_sha256`."""
    return weights_sha256(write_safetensors(model, path, FORMAT_NAME, FORMAT_VERSION))


def read_teacher_header(path: str | os.PathLike) -> tuple[TeacherConfig, dict[str, tuple[int, ...]]]:
    """Config and tensor shapes of one of our safetensors files, without reading the tensors."""
    meta, shapes = read_safetensors_header(path, FORMAT_NAME)
    try:
        config = TeacherConfig.from_dict(json.loads(meta["config"]))
    except (ValueError, TypeError) as e:
        raise CheckpointError(path, f"bad teacher config in the metadata: {e}") from e
    return config, shapes


def load_teacher(path: str | os.PathLike, frozen: bool = True) -> Teacher:
    """A Teacher from one of our safetensors files (frozen unless ``frozen=False``)."""
    config, shapes = read_teacher_header(path)
    check_shapes(shapes, expected_shapes(config), str(path), config.name)
    try:
        sd = load_file(str(path))
    except (SafetensorError, OSError) as e:
        raise CheckpointError(path, f"not a readable safetensors file (truncated or corrupt?): {e}") from e
    return _build(config, sd, frozen, str(path))


def load_checkpoint(
    path: str | os.PathLike, config: TeacherConfig | None = None, frozen: bool = True
) -> Teacher:
    """``.safetensors`` -> :func:`load_teacher` (its own config); anything else -> :func:`load_official`
    onto ``config`` (default: the sizes the file states)."""
    if Path(path).suffix == ".safetensors":
        return load_teacher(path, frozen)
    return load_official(path, config, frozen)


def weights_sha256(weights: nn.Module | Mapping[str, Tensor]) -> str:
    """SHA-256 over sorted (name, dtype, shape, bytes) of every tensor: equal weights hash equal whatever
    the file format, so it keys caches of teacher outputs."""
    sd = weights.state_dict() if isinstance(weights, nn.Module) else weights
    h = hashlib.sha256()
    for name in sorted(sd):
        t = sd[name].detach().to("cpu").contiguous()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}\n".encode())
        h.update(memoryview(t.reshape(-1).view(torch.uint8).numpy()))
    return h.hexdigest()
