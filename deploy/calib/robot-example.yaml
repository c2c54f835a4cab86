# sarbot robot calibration (load with common.datasets.calib.load_calibration / --calib).
#
# A small tracked robot: a 640x480 USB camera, a 16-ring spinning LiDAR 12 cm above it and
# 5 cm behind, a 2D LiDAR 30 cm below the camera, all facing forward. Frames (DESIGN §9):
# lidar3d/lidar2d/base x forward, y left, z up; camera optical z forward, x right, y down.
# Transforms are T_<to>_<from> (p_to = T_to_from @ p_from): a 4x4 matrix, or
# {translation: [x, y, z] metres, rpy_deg: [roll, pitch, yaw]} (R = Rz(yaw)·Ry(pitch)·Rx(roll)),
# or {translation, rotation: 3x3}.
camera: front
image_width: 640
image_height: 480
K:                                   # or fx, fy, cx, cy
  - [525.0, 0.0, 319.5]
  - [0.0, 525.0, 239.5]
  - [0.0, 0.0, 1.0]
D: [0.12, -0.24, 0.0, 0.0, 0.0]      # OpenCV k1 k2 p1 p2 k3 (the driver publishes raw frames)
# P defaults to [K | 0]
T_cam_lidar3d:                       # LiDAR axes → optical axes, LiDAR origin 12 cm up, 5 cm back
  rotation:
    - [0.0, -1.0, 0.0]
    - [0.0, 0.0, -1.0]
    - [1.0, 0.0, 0.0]
  translation: [0.0, -0.12, -0.05]
T_cam_lidar2d:
  rotation:
    - [0.0, -1.0, 0.0]
    - [0.0, 0.0, -1.0]
    - [1.0, 0.0, 0.0]
  translation: [0.0, 0.30, 0.0]
T_base_lidar3d:                      # base is the 3D LiDAR's frame on this robot
  translation: [0.0, 0.0, 0.0]
  rpy_deg: [0.0, 0.0, 0.0]
camera_hfov_deg: 62.7                # optional: otherwise from K and the image width
robot_width: 0.45                    # metres: narrower openings are not passable
