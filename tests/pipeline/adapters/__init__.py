"""Tests of the real-dataset adapters (KITTI, nuScenes, Waymo, RE10K, D-RE10K)."""
