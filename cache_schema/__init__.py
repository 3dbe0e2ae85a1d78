"""Schemas and validators for every on-disk artefact of fr3d (manifests, token stores, codecs, the world).

Nothing here knows how an artefact is produced; producers and readers both validate through it.
"""

# Imported for its side effect: registers the token store's lossy codecs with zarr (pyproject.toml declares
# them as zarr.codecs entry points too, for processes that never import fr3d).
from cache_schema import codecs  # noqa: F401
from cache_schema.errors import ValidationError
from cache_schema.manifest import (
    MANIFEST_SCHEMA,
    MANIFEST_SCHEMA_VERSION,
    FrameRecord,
    records_to_table,
    table_to_records,
    validate_manifest,
)

__all__ = [
    "MANIFEST_SCHEMA",
    "MANIFEST_SCHEMA_VERSION",
    "FrameRecord",
    "ValidationError",
    "records_to_table",
    "table_to_records",
    "validate_manifest",
]
