"""Names shared by writers and readers: columns, folders, depth conventions.

Kept in one place so that no stage spells a column or a folder name on its own.
"""

from __future__ import annotations

# --- environment and roots -------------------------------------------------------------------
ENV_DATA_ROOT = "FR3D_DATA"
ENV_CACHE_ROOT = "FR3D_CACHE"
DEFAULT_DATA_ROOT = "data"
DEFAULT_CACHE_ROOT = "cache"

MANIFESTS_DIR = "manifests"
TOKENS_DIR = "tokens"
RESULTS_DIR = "results"
CHECKPOINTS_DIR = "checkpoints"

# --- manifest columns --------------------------------------------------------------------------
COL_DATASET = "dataset"
COL_SPLIT = "split"
COL_SEQUENCE = "sequence_id"
COL_FRAME = "frame_index"
COL_TIMESTAMP = "timestamp_ns"
COL_IMAGE = "image_path"
COL_WIDTH = "width"
COL_HEIGHT = "height"
COL_FX = "fx"
COL_FY = "fy"
COL_CX = "cx"
COL_CY = "cy"
COL_C2W = "cam_to_world"
COL_DEPTH = "depth_path"
COL_DEPTH_KIND = "depth_kind"
COL_MOTION = "motion_mask_path"
COL_INSTANCE = "instance_path"
COL_EXTRAS = "extras"

DEPTH_KINDS = ("dense", "sparse", "none")

# Depth PNGs follow the KITTI depth benchmark: uint16, metres = value / 256, 0 = invalid.
DEPTH_PNG_SCALE = 256.0
DEPTH_PNG_MAX_M = 65535 / DEPTH_PNG_SCALE

# Manifest paths are relative to the dataset root, except files an adapter derives itself (e.g. LiDAR
# depth projected into the image), which live under $FR3D_CACHE/derived/<dataset>/ and carry this prefix.
DERIVED_PREFIX = "derived://"
DERIVED_DIR = "derived"

# Parquet key-value metadata written into every manifest file.
META_SCHEMA_VERSION = b"fr3d.manifest.schema_version"
META_DATASET_ROOT = b"fr3d.dataset_root"
META_FINGERPRINT = b"fr3d.input_fingerprint"

# File beside the partitions that records a finished ingest (written last).
INGEST_RECORD = "_ingest.json"
