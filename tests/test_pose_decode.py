"""Heatmap encode -> decode round trips, crops, and decoding errors."""

from __future__ import annotations

import numpy as np
import pytest

from archtools.data.heatmaps import gaussian_heatmaps
from archtools.errors import ArchtoolsError
from archtools.geometry import Crop, heatmap_grid
from archtools.pose.decode import argmax_keypoints, heatmaps_to_keypoints, soft_argmax

SIZES = [(64, 64), (48, 80), (50, 70)]


def _keypoints(h: int, w: int, k: int = 9, seed: int = 0, margin: float = 16.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.stack(
        [rng.uniform(margin, w - 1 - margin, k), rng.uniform(margin, h - 1 - margin, k)], 1
    )


@pytest.mark.parametrize(("h", "w"), SIZES)
@pytest.mark.parametrize("kind", ["heatmap", "logits"])
@pytest.mark.parametrize("method", ["argmax", "soft_argmax"])
def test_round_trip_within_a_fraction_of_a_pixel(h: int, w: int, kind: str, method: str) -> None:
    kp = _keypoints(h, w)  # >= 4 sigma from the border: the Gaussian is not truncated
    hm = gaussian_heatmaps(kp, h, w, sigma=1.0, dtype=np.float64)
    if kind == "logits":
        hm = np.log(hm + 1e-300)  # the logits whose spatial softmax is the normalised target
    xy, conf = heatmaps_to_keypoints(hm, h, w, method=method, kind=kind)  # type: ignore[arg-type]
    assert xy.shape == (9, 2) and conf.shape == (9,)
    assert np.abs(xy - kp).max() < 0.02


@pytest.mark.parametrize(("refine", "bound_cells"), [("quarter", 0.25), ("none", 0.5)])
def test_coarser_refinements_stay_within_their_bounds(refine: str, bound_cells: float) -> None:
    h, w = 64, 64
    kp = _keypoints(h, w, k=50, seed=3)
    hm = gaussian_heatmaps(kp, h, w, sigma=1.5)
    uv, _ = argmax_keypoints(hm, refine=refine)  # type: ignore[arg-type]
    err = np.abs(uv - heatmap_grid(h, w).to_heatmap(kp))
    assert err.max() <= bound_cells + 1e-9
    quad, _ = argmax_keypoints(hm, refine="quadratic")
    assert np.abs(quad - heatmap_grid(h, w).to_heatmap(kp)).max() < err.max()


def test_soft_argmax_window_ignores_far_clutter() -> None:
    h, w = 64, 64
    kp = np.array([[20.0, 24.0]])
    hm = gaussian_heatmaps(kp, h, w, sigma=1.0, dtype=np.float64)
    hm[0, 14, 14] = 0.5  # a spurious blob far from the peak
    glob, _ = soft_argmax(hm, mode="normalize")
    local, _ = soft_argmax(hm, mode="normalize", window=3)
    target = heatmap_grid(h, w).to_heatmap(kp)
    assert np.abs(local - target).max() < 0.01
    assert np.abs(glob - target).max() > 0.5


def test_batched_heatmaps_and_crop_back_to_original() -> None:
    h, w = 64, 64
    crops = [Crop.around((100, 80, 220, 200), h, w), Crop.around((300, 10, 360, 90), h, w)]
    orig = [
        np.array([[120.0, 100.0], [200.0, 190.0], [160.0, 140.0], [105.3, 170.8]]),
        np.array([[310.0, 20.0], [350.0, 85.0], [330.0, 50.0], [340.2, 30.7]]),
    ]
    pairs = list(zip(crops, orig, strict=True))
    hm = np.stack([gaussian_heatmaps(c.from_original(o), h, w) for c, o in pairs])
    assert hm.shape == (2, 4, 16, 16)
    xy, _ = heatmaps_to_keypoints(hm, h, w)
    for i, (c, o) in enumerate(pairs):
        back, _ = heatmaps_to_keypoints(hm[i], h, w, crop=c)
        assert np.abs(back - o).max() < 0.05
        assert np.allclose(c.to_original(xy[i]), back)


def test_peak_on_the_border_is_not_refined_past_it() -> None:
    hm = gaussian_heatmaps(np.array([[0.0, 0.0]]), 64, 64)
    xy, _ = heatmaps_to_keypoints(hm, 64, 64)
    assert np.allclose(xy, [[0.0, 0.0]], atol=1e-6)


def test_decoding_errors() -> None:
    hm = gaussian_heatmaps(np.array([[10.0, 10.0]]), 64, 64)
    with pytest.raises(ArchtoolsError, match="heatmaps are 16x16"):
        heatmaps_to_keypoints(hm, 128, 128)
    bad = hm.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(ArchtoolsError, match="NaN"):
        heatmaps_to_keypoints(bad, 64, 64)
    with pytest.raises(ArchtoolsError, match="shape"):
        heatmaps_to_keypoints(hm[0], 64, 64)
    with pytest.raises(ArchtoolsError, match="unknown decoding"):
        heatmaps_to_keypoints(hm, 64, 64, method="mean")  # type: ignore[arg-type]
    with pytest.raises(ArchtoolsError, match="unknown heatmap kind"):
        heatmaps_to_keypoints(hm, 64, 64, kind="probs")  # type: ignore[arg-type]
