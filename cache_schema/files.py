"""Cheap integrity checks of input files, done without decoding them.

A full decode of every frame would dominate ingest time on real datasets; checking the container's
start and end markers catches the usual damage (truncated copies, zero-length files, wrong type).
"""

from __future__ import annotations

from pathlib import Path, PurePosixPath

from cache_schema.errors import ValidationError

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_IEND = b"IEND\xaeB`\x82"
_JPEG_SOI = b"\xff\xd8"
_JPEG_EOI = b"\xff\xd9"


def check_image_file(path: Path, where: str | None = None) -> None:
    """Raise ValidationError unless ``path`` is a complete PNG or JPEG file.

    Args:
        path: the file to check.
        where: the name to put in the error (default: the path itself).
    """
    where = where or str(path)
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        raise ValidationError(where, "file does not exist") from None
    if size == 0:
        raise ValidationError(where, "empty file")
    with open(path, "rb") as f:
        head = f.read(8)
        f.seek(max(0, size - 16))
        tail = f.read()
    suffix = path.suffix.lower()
    if suffix == ".png":
        if head != _PNG_SIGNATURE:
            raise ValidationError(where, "not a PNG file (bad signature)")
        if not tail.endswith(_PNG_IEND):
            raise ValidationError(where, "truncated PNG (no IEND chunk at the end)")
    elif suffix in (".jpg", ".jpeg"):
        if not head.startswith(_JPEG_SOI):
            raise ValidationError(where, "not a JPEG file (no SOI marker)")
        # Some encoders pad after EOI; look for it in the last bytes rather than exactly at the end.
        if _JPEG_EOI not in tail:
            raise ValidationError(where, "truncated JPEG (no EOI marker at the end)")
    else:
        raise ValidationError(where, f"unsupported image type {suffix!r} (expected .png, .jpg or .jpeg)")


def join_under(root: Path, rel: str, where: str, what: str = "dataset root") -> Path:
    """``root / rel``, refused unless ``rel`` stays under ``root`` by its spelling alone.

    Manifest and derived paths are relative and never climb: an absolute path or a ``..`` part would
    read another dataset's file (or write over one) without any error. The check is lexical on purpose:
    datasets are often assembled from several disks with symlinks inside the root, and those are followed.

    Args:
        root: the folder ``rel`` must stay in.
        rel: a POSIX-style relative path from a manifest or an adapter.
        where: the name to put in the error (the frame, or the file the path came from).
        what: how the error calls ``root``.
    """
    text = str(rel)
    parts = PurePosixPath(text).parts
    if not text or text.startswith("/") or ".." in parts:
        raise ValidationError(where, f"path {text!r} leaves the {what} (absolute, or with '..')")
    return Path(root) / text
