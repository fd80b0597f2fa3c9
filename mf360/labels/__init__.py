"""Categorical per-point labels: gathered onto panoramas by the winning point, carried back to points."""

from mf360.labels.gather import (
    IGNORE,
    LabelPanorama,
    carry_to_points,
    gather_labels,
    point_pixels,
)

__all__ = ["IGNORE", "LabelPanorama", "carry_to_points", "gather_labels", "point_pixels"]
