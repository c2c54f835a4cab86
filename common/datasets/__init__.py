"""Readers for recorded data sets (KITTI, CARMEN, ...): plain functions, no zenoh."""
