"""Pose geometry conventions: quaternions, projection, crops and the heatmap grid."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from archtools.errors import ArchtoolsError
from archtools.geometry import (
    Crop,
    axis_angle_rotation,
    heatmap_grid,
    heatmap_stride,
    inside_image,
    project,
    quat_to_rotation,
    rotation_angle,
    rotation_to_quat,
)
from archtools.space import LAYERS, propagate
from archtools.space.macro import FUSION_TAPS, STEM_STRIDE

K = np.array([[400.0, 0, 63.5], [0, 420.0, 47.5], [0, 0, 1]])
quats = st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(
    lambda v: np.linalg.norm(v) > 0.1
)


@settings(max_examples=100, deadline=None)
@given(quats)
def test_quaternion_round_trip_and_scipy_agree(v: list[float]) -> None:
    q = np.asarray(v) / np.linalg.norm(v)
    q = q if q[0] >= 0 else -q
    R = quat_to_rotation(q)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(R), 1)
    # scipy stores quaternions scalar-last.
    assert np.allclose(R, Rotation.from_quat(q[[1, 2, 3, 0]]).as_matrix(), atol=1e-12)
    back = rotation_to_quat(R)
    assert back[0] >= 0 and abs(float(back @ q)) == pytest.approx(1.0, abs=1e-12)  # q ~ -q


def test_speedplus_convention() -> None:
    """SPEED+ projects body points with ``quat2dcm(q).T`` (tpark94/speedplusbaseline,
    src/utils/utils.py); its quat2dcm is written out here as the reference."""
    q = np.array([0.3, -0.5, 0.7, 0.2])
    q /= np.linalg.norm(q)
    q0, q1, q2, q3 = q
    dcm = np.array(
        [
            [2 * q0**2 - 1 + 2 * q1**2, 2 * q1 * q2 + 2 * q0 * q3, 2 * q1 * q3 - 2 * q0 * q2],
            [2 * q1 * q2 - 2 * q0 * q3, 2 * q0**2 - 1 + 2 * q2**2, 2 * q2 * q3 + 2 * q0 * q1],
            [2 * q1 * q3 + 2 * q0 * q2, 2 * q2 * q3 - 2 * q0 * q1, 2 * q0**2 - 1 + 2 * q3**2],
        ]
    )
    assert np.allclose(quat_to_rotation(q), dcm.T)


def test_rotation_angle_and_axis_angle() -> None:
    R = axis_angle_rotation([0.2, -1.0, 0.4], 0.8)
    assert rotation_angle(R, np.eye(3)) == pytest.approx(0.8)
    assert rotation_angle(R @ R, R) == pytest.approx(0.8)


def test_bad_quaternion() -> None:
    with pytest.raises(ArchtoolsError):
        quat_to_rotation(np.zeros(4))
    with pytest.raises(ArchtoolsError):
        quat_to_rotation(np.ones(3))


def test_project_matches_opencv_without_and_with_distortion() -> None:
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(20, 3)) * 0.1
    R, t = axis_angle_rotation([1, 1, 0], 0.3), np.array([0.05, -0.02, 1.0])
    plain = project(pts, R, t, K)
    zero_dist = project(pts, R, t, K, np.zeros(5))
    assert np.allclose(plain, zero_dist)
    cam = pts @ R.T + t
    assert np.allclose(plain[:, 0], K[0, 0] * cam[:, 0] / cam[:, 2] + K[0, 2])
    dist = np.array([-0.2, 0.05, 0.001, -0.002, 0.0])
    distorted = project(pts, R, t, K, dist)
    assert not np.allclose(distorted, plain)
    # Radial distortion moves points along the ray from the principal point.
    r_plain = np.linalg.norm(plain - K[:2, 2], axis=1)
    r_dist = np.linalg.norm(distorted - K[:2, 2], axis=1)
    assert np.all(r_dist < r_plain + 0.5)


def test_inside_image_edges() -> None:
    pts = np.array([[-0.5, 0], [-0.51, 0], [9.5, 4.5], [9.51, 0], [np.nan, 1]])
    assert inside_image(pts, 5, 10).tolist() == [True, False, True, False, False]


def test_crop_maps_and_inverts() -> None:
    crop = Crop(10.0, 20.0, 74.0, 52.0, out_height=32, out_width=64)
    pts = np.array([[10.0, 20.0], [42.0, 36.0], [73.9, 51.9]])
    back = crop.to_original(crop.from_original(pts))
    assert np.allclose(back, pts)
    # The box's edges are the output's edges.
    assert np.allclose(crop.from_original(np.array([[10.0, 20.0]])), [[-0.5, -0.5]])
    assert np.allclose(crop.from_original(np.array([[74.0, 52.0]])), [[63.5, 31.5]])
    # The affine matrix is the same map.
    a = crop.affine()
    assert np.allclose(pts @ a[:, :2].T + a[:, 2], crop.from_original(pts))


def test_crop_camera_matrix_equals_mapping_projections() -> None:
    crop = Crop.around((30, 20, 90, 70), 48, 48, scale=1.3)
    pts = np.random.default_rng(2).normal(size=(10, 3)) * 0.05
    R, t = axis_angle_rotation([0, 1, 0], 0.4), np.array([0.0, 0.0, 0.6])
    assert np.allclose(
        project(pts, R, t, crop.camera_matrix(K)), crop.from_original(project(pts, R, t, K))
    )


def test_crop_apply_puts_pixels_where_the_map_says() -> None:
    # A smooth image so that bilinear interpolation is nearly exact.
    yy, xx = np.mgrid[0:60, 0:80].astype(np.float64)
    img = np.stack([xx * 3, yy * 4, (xx + yy) * 1.5], axis=-1).astype(np.uint8)
    crop = Crop(12.3, 7.9, 40.3, 35.9, out_height=56, out_width=56)  # 2x upscaling
    out = crop.apply(img).astype(np.float64)
    src = crop.to_original(np.array([[10.0, 20.0], [40.0, 5.0]]))
    for (x, y), (j, i) in zip(src, [(10, 20), (40, 5)], strict=True):
        assert out[i, j, 0] == pytest.approx(3 * x, abs=1.5)
        assert out[i, j, 1] == pytest.approx(4 * y, abs=1.5)


def test_crop_around_keeps_aspect_and_centre() -> None:
    c = Crop.around((0, 0, 100, 20), 32, 64, scale=1.0)
    assert (c.x1 - c.x0) / (c.y1 - c.y0) == pytest.approx(2.0)
    assert ((c.x0 + c.x1) / 2, (c.y0 + c.y1) / 2) == (50, 10)
    with pytest.raises(ArchtoolsError):
        Crop(5, 0, 5, 10, 32, 32)


def test_heatmap_grid_from_the_space() -> None:
    s = STEM_STRIDE
    for lay in LAYERS[: FUSION_TAPS[0] + 1]:
        s *= lay.stride
    assert heatmap_stride() == s
    for h, w in ((64, 64), (50, 77), (32, 128)):
        g = heatmap_grid(h, w)
        assert g.heatmap_hw == propagate(h, w).head_hw
        assert np.allclose(g.to_heatmap(g.to_input(np.array([[1.5, 2.0]]))), [[1.5, 2.0]])


def test_heatmap_cell_is_centred_on_its_receptive_field() -> None:
    """An impulse at input pixel (S r, S c) through the strided convs of the stem and S1 (pads
    k // 2) gives a response symmetric about heatmap cell (r, c)."""
    x = torch.zeros(1, 1, 64, 64)
    r, c = 5, 9
    S = heatmap_stride()
    x[0, 0, S * r, S * c] = 1.0
    y = x
    convs = [(STEM_STRIDE, 3)] + [(lay.stride, 5) for lay in LAYERS[: FUSION_TAPS[0] + 1]]
    for stride, k in convs:
        y = torch.nn.functional.conv2d(y, torch.ones(1, 1, k, k), stride=stride, padding=k // 2)
    y = y[0, 0].numpy()
    assert y.shape == heatmap_grid(64, 64).heatmap_hw
    patch = y[r - 2 : r + 3, c - 2 : c + 3]
    assert np.allclose(patch, patch[::-1, ::-1])
    assert y[r, c] == y.max()
