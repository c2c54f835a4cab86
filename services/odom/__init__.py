"""Odometry driver: KITTI raw OXTS, CARMEN ODOM, or a robot standing at the site origin."""
