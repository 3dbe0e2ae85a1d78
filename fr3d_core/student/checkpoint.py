"""Student weights as safetensors, with the :class:`StudentConfig`, the variant and the teacher the tokens
came from in the header metadata. The token statistics are buffers, so they travel with the weights."""

from __future__ import annotations

import json
import os

from safetensors import SafetensorError
from safetensors.torch import load_file

from fr3d_core.student.config import StudentConfig
from fr3d_core.student.model import Forecaster
from fr3d_core.weights import CheckpointError, read_safetensors_header, write_safetensors

FORMAT_NAME = "fr3d-student"
FORMAT_VERSION = "1"


def save_student(model: Forecaster, path: str | os.PathLike, info: dict | None = None) -> None:
    """Write weights + config (+ ``info``: variant, teacher weights hash, ...) atomically."""
    write_safetensors(model, path, FORMAT_NAME, FORMAT_VERSION, info=json.dumps(info or {}, sort_keys=True))


def read_student_header(path: str | os.PathLike) -> tuple[StudentConfig, dict]:
    """Config and info of a student file, without reading the tensors."""
    meta, _ = read_safetensors_header(path, FORMAT_NAME)
    try:
        return StudentConfig.from_dict(json.loads(meta["config"])), json.loads(meta.get("info", "{}"))
    except (ValueError, TypeError) as e:
        raise CheckpointError(path, f"bad student config in the metadata: {e}") from e


def load_student(path: str | os.PathLike) -> tuple[Forecaster, dict]:
    """The forecaster (eval mode) and its info dict; strict: any missing or extra tensor is an error."""
    config, info = read_student_header(path)
    model = Forecaster(config)
    try:
        sd = load_file(str(path))
    except (SafetensorError, OSError) as e:
        raise CheckpointError(path, f"not a readable safetensors file: {e}") from e
    try:
        model.load_state_dict(sd, strict=True)
    except RuntimeError as e:
        raise CheckpointError(path, f"weights do not fit the config in its header: {e}") from e
    return model.eval(), info
