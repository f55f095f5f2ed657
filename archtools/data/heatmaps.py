"""Gaussian heatmap targets at the head's resolution (numpy only).

Keypoint ``(x, y)`` of a ``height x width`` input lands at heatmap coordinates
``(u, v) = (x / S, y / S)`` of a ``propagate(height, width).head_hw`` grid (cell ``(r, c)`` sits
at input pixel ``(S c, S r)``; :class:`archtools.geometry.HeatmapGrid` is the one place
that says so, and :mod:`archtools.pose.decode` inverts it). The target is
``exp(-((c - u)^2 + (r - v)^2) / (2 sigma^2))``: peak 1 at the keypoint, ``sigma`` in heatmap
cells. A keypoint that is not visible gets an all-zero map (``weights`` says which are real).

Example:
    >>> import numpy as np
    >>> hm = gaussian_heatmaps(np.array([[20.0, 12.0]]), 64, 64, sigma=1.0)
    >>> hm.shape, tuple(int(i) for i in np.unravel_index(hm[0].argmax(), hm[0].shape))
    ((1, 16, 16), (3, 5))
"""

from __future__ import annotations

import numpy as np

from archtools.errors import ArchtoolsError
from archtools.geometry import heatmap_grid

DEFAULT_SIGMA = 1.5
"""Default Gaussian standard deviation, in heatmap cells (6 input pixels at stride 4)."""


def gaussian_heatmaps(
    keypoints_2d: np.ndarray,
    height: int,
    width: int,
    sigma: float = DEFAULT_SIGMA,
    visibility: np.ndarray | None = None,
    dtype: type = np.float32,
) -> np.ndarray:
    """Heatmap targets ``(K, h, w)`` for keypoints ``(K, 2)`` of a ``height x width`` input.

    Args:
        keypoints_2d: (x, y) in input-image pixels.
        height: input image height.
        width: input image width.
        sigma: Gaussian standard deviation in heatmap cells (> 0).
        visibility: ``(K,)`` bool; False gives an all-zero map. Default: all visible.
        dtype: output dtype.

    Returns:
        The heatmaps, ``(K, h, w)`` with ``(h, w) = propagate(height, width).head_hw``.
    """
    if not sigma > 0:
        raise ArchtoolsError(f"heatmap sigma must be > 0, got {sigma}")
    kp = np.asarray(keypoints_2d, dtype=np.float64).reshape(-1, 2)
    grid = heatmap_grid(height, width)
    h, w = grid.heatmap_hw
    uv = grid.to_heatmap(kp)
    vis = np.ones(len(kp), bool) if visibility is None else np.asarray(visibility, bool)
    vis = vis & np.isfinite(uv).all(axis=1)
    uv = np.where(vis[:, None], uv, 0.0)
    gx = np.exp(-((np.arange(w)[None, :] - uv[:, :1]) ** 2) / (2 * sigma**2))  # (K, w)
    gy = np.exp(-((np.arange(h)[None, :] - uv[:, 1:]) ** 2) / (2 * sigma**2))  # (K, h)
    out = gy[:, :, None] * gx[:, None, :]
    out[~vis] = 0.0
    return out.astype(dtype)


def heatmap_weights(visibility: np.ndarray) -> np.ndarray:
    """Per-keypoint loss weights ``(K,)`` float32: 1 for a visible keypoint, else 0."""
    return np.asarray(visibility, dtype=np.float32)
