"""Sensor geometry the dataset adapters need: LiDAR projection, KITTI OXTS, Waymo range images, oriented
boxes, quaternions and lens distortion. Pure numpy; nothing here reads files."""
