"""Readers for recorded data sets (KITTI, CARMEN, ...): plain functions, no zenoh."""


class DatasetError(ValueError):
    """A data file is missing or malformed; the message names the file (and line)."""
