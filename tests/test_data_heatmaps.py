"""Gaussian heatmap targets: size from the space, peak placement, visibility, sigma."""

from __future__ import annotations

import numpy as np
import pytest

from archtools.data.heatmaps import gaussian_heatmaps, heatmap_weights
from archtools.errors import ArchtoolsError
from archtools.geometry import heatmap_stride
from archtools.space import propagate


@pytest.mark.parametrize(("h", "w"), [(64, 64), (33, 45), (96, 160)])
def test_size_is_the_head_size(h: int, w: int) -> None:
    assert gaussian_heatmaps(np.zeros((3, 2)), h, w).shape == (3, *propagate(h, w).head_hw)


def test_peak_value_and_place() -> None:
    s = heatmap_stride()
    kp = np.array([[3 * s, 5 * s], [2.5 * s, 1.0 * s]], dtype=float)
    hm = gaussian_heatmaps(kp, 64, 64, sigma=2.0, dtype=np.float64)
    assert hm[0, 5, 3] == 1.0 and hm[0].max() == 1.0
    # Between two cells the two are equal.
    assert hm[1, 1, 2] == pytest.approx(hm[1, 1, 3])
    r, c = 7, 9
    expected = np.exp(-((c - 3) ** 2 + (r - 5) ** 2) / (2 * 2.0**2))
    assert hm[0, r, c] == pytest.approx(expected)


def test_invisible_and_non_finite_keypoints_get_empty_maps() -> None:
    kp = np.array([[10.0, 10.0], [20.0, 20.0], [np.nan, 3.0]])
    hm = gaussian_heatmaps(kp, 64, 64, visibility=np.array([True, False, True]))
    assert hm[0].max() > 0.5 and hm[1].max() == 0 and hm[2].max() == 0
    assert heatmap_weights(np.array([True, False])).tolist() == [1.0, 0.0]


def test_sigma_must_be_positive() -> None:
    with pytest.raises(ArchtoolsError, match="sigma"):
        gaussian_heatmaps(np.zeros((1, 2)), 64, 64, sigma=0.0)
