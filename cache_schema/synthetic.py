"""The rendered synthetic world on disk, as the render stage writes it and the synthetic adapter reads it:
``<root>/<split>/_split.json`` (written last: the split is whole) and ``<split>/seq_NNNN/meta.json`` beside
``{rgb,depth,motion,instance}/frame_NNNN.png``."""

SPLIT_RECORD = "_split.json"
META = "meta.json"


def sequence_id(index: int) -> str:
    return f"seq_{index:04d}"


def frame_name(i: int) -> str:
    return f"frame_{i:04d}.png"
