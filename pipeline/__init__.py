"""Pipeline stages: plain functions over paths that read/write caches and call fr3d_core."""
