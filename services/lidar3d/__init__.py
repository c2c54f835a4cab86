"""3D LiDAR driver: KITTI ``.bin`` scans and PCD files → PointCloud (float32 N×4)."""
