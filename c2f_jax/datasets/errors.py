"""Errors and warnings of the dataset loaders: each message names the file and the fault."""

from __future__ import annotations


class DatasetError(ValueError):
    """A dataset file exists but its content is wrong (format, counts, values)."""


class DatasetNotFoundError(FileNotFoundError):
    """A root, sequence, or a required file (scans, poses, calib) is missing."""


class DatasetWarning(UserWarning):
    """Recoverable problems: dropped points, empty scans, skipped frames, assumed values."""
