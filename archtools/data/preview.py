"""A picture of what training sees: samples and augmented copies of them, keypoints drawn.

Row ``r`` is item ``r`` of a split: its plain input first, then ``copies`` augmented copies
(steps ``step, step + 1, ...`` of rank 0, the very draws a run makes for that item at those
steps). Keypoint ``j`` is a filled dot of colour ``j`` (hollow when marked not visible), so
one can check by eye that the keypoints stay on the object.

Example:
    >>> from archtools.data.synthetic import SyntheticDataset
    >>> from archtools.data.options import AugmentConfig
    >>> grid = augmented_grid(SyntheticDataset(2, 64, 64), AugmentConfig(), copies=2)
    >>> grid.shape, grid.dtype.name
    ((130, 196, 3), 'uint8')
"""

from __future__ import annotations

import colorsys
from collections.abc import Sequence

import cv2
import numpy as np

from archtools.data.augment import augment, item_rng
from archtools.data.options import AugmentConfig
from archtools.data.sample import Sample

_GAP = 2


def _colours(k: int) -> list[tuple[int, int, int]]:
    out = []
    for j in range(k):
        r, g, b = colorsys.hsv_to_rgb(j / max(1, k), 0.9, 1.0)
        out.append((int(r * 255), int(g * 255), int(b * 255)))
    return out


def draw_keypoints(image: np.ndarray, keypoints: np.ndarray, visibility: np.ndarray) -> np.ndarray:
    """A copy of an RGB image with its keypoints drawn (hollow where not visible)."""
    out = np.ascontiguousarray(image.copy())
    radius = max(1, round(min(out.shape[:2]) / 64))
    for (x, y), vis, c in zip(keypoints, visibility, _colours(len(keypoints)), strict=True):
        if not (np.isfinite(x) and np.isfinite(y)):
            continue
        centre = (round(float(x)), round(float(y)))
        cv2.circle(out, centre, radius + 1, (0, 0, 0), -1 if vis else 1, cv2.LINE_AA)
        cv2.circle(out, centre, radius, c, -1 if vis else 1, cv2.LINE_AA)
    return out


def augmented_grid(
    samples: Sequence[Sample],
    cfg: AugmentConfig,
    *,
    gap: bool = False,
    seed: int = 0,
    step: int = 1,
    rows: int = 4,
    copies: int = 3,
) -> np.ndarray:
    """The grid image (RGB uint8) of the module docstring, for the first ``rows`` items."""
    tiles: list[list[np.ndarray]] = []
    for i in range(min(rows, len(samples))):
        s = samples[i]
        row = [draw_keypoints(s.image, s.keypoints_2d, s.visibility)]
        for c in range(copies):
            img, kp, vis = augment(s.image, s.keypoints_2d, s.visibility, cfg,
                                   item_rng(seed, step + c, 0, i), gap=gap)  # fmt: skip
            row.append(draw_keypoints(img, kp, vis))
        tiles.append(row)
    h, w = tiles[0][0].shape[:2]
    n_rows, n_cols = len(tiles), copies + 1
    grid = np.full((n_rows * (h + _GAP) - _GAP, n_cols * (w + _GAP) - _GAP, 3), 255, np.uint8)
    for r, row in enumerate(tiles):
        for c, tile in enumerate(row):
            grid[r * (h + _GAP) : r * (h + _GAP) + h, c * (w + _GAP) : c * (w + _GAP) + w] = tile
    return grid


def encode_png(rgb: np.ndarray) -> bytes:
    """PNG bytes of an RGB image."""
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[:, :, ::-1]))
    assert ok, "PNG encoding failed"
    return bytes(buf)
