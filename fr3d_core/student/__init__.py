"""The FR3D student: forecasts the next frame's teacher tokens (pose and spatial streams with information
sharing). ``config`` (presets, ablation variants), ``layers``, ``model`` (:class:`Forecaster`),
``checkpoint`` (safetensors I/O)."""

from fr3d_core.student.config import VARIANTS, StudentConfig, Variant, for_tokens, get_preset, get_variant
from fr3d_core.student.model import Forecaster

__all__ = ["VARIANTS", "Forecaster", "StudentConfig", "Variant", "for_tokens", "get_preset", "get_variant"]
