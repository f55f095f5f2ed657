"""6DoF pose from keypoint heatmaps: decoding, PnP, metrics, geometry (torch-free).

:mod:`~archtools.geometry` holds the conventions (quaternions scalar-first, pixel centres at
integers, crops, the heatmap grid); :mod:`~archtools.pose.decode` turns heatmaps into keypoints;
:mod:`~archtools.pose.pnp` solves the pose; :mod:`~archtools.pose.metrics` scores it (ADD,
ADD-S, SPEED+). :mod:`archtools.pose.evaluate` runs all of it over a data set (import it by
name; it depends on :mod:`archtools.data`), and :mod:`archtools.pose.model` (torch) wraps a
checkpoint as the heatmap function it takes.

Example:
    >>> import numpy as np
    >>> from archtools.pose import quat_to_rotation, speed_score
    >>> q = np.array([1.0, 0.0, 0.0, 0.0])
    >>> speed_score(q, [0, 0, 5.0], q, [0, 0, 5.0]).e_pose
    0.0
"""

from archtools.geometry import (
    Crop,
    HeatmapGrid,
    axis_angle_rotation,
    heatmap_grid,
    heatmap_stride,
    project,
    quat_to_rotation,
    rotation_angle,
    rotation_to_quat,
    transform,
)
from archtools.pose.decode import argmax_keypoints, heatmaps_to_keypoints, soft_argmax
from archtools.pose.metrics import (
    ADD_THRESHOLD,
    SpeedScore,
    add,
    add_or_add_s,
    add_s,
    add_s_accuracy,
    projection_2d_error,
    reprojection_error,
    speed_score,
)
from archtools.pose.pnp import solve

__all__ = [
    "ADD_THRESHOLD",
    "Crop",
    "HeatmapGrid",
    "SpeedScore",
    "add",
    "add_or_add_s",
    "add_s",
    "add_s_accuracy",
    "argmax_keypoints",
    "axis_angle_rotation",
    "heatmap_grid",
    "heatmap_stride",
    "heatmaps_to_keypoints",
    "project",
    "projection_2d_error",
    "quat_to_rotation",
    "reprojection_error",
    "rotation_angle",
    "rotation_to_quat",
    "soft_argmax",
    "solve",
    "speed_score",
    "transform",
]
