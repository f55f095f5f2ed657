"""ADD, ADD-S, their accuracy, the SPEED+ score and 2D errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from archtools.errors import ArchtoolsError
from archtools.geometry import axis_angle_rotation, rotation_angle, rotation_to_quat
from archtools.pose.metrics import (
    SPEED_ORIENTATION_THRESHOLD_DEG,
    SPEED_POSITION_THRESHOLD,
    add,
    add_or_add_s,
    add_s,
    add_s_accuracy,
    projection_2d_error,
    reprojection_error,
    speed_score,
)

RNG = np.random.default_rng(0)
PTS = RNG.normal(size=(300, 3)) * [0.05, 0.03, 0.02]
R0 = axis_angle_rotation([0.3, 1, -0.2], 1.1)
T0 = np.array([0.02, -0.01, 0.7])
K = np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])


def test_identical_poses_have_zero_errors() -> None:
    assert add(R0, T0, R0, T0, PTS) == 0.0
    assert add_s(R0, T0, R0, T0, PTS) == pytest.approx(0.0, abs=1e-9)
    assert projection_2d_error(R0, T0, R0, T0, PTS, K) == 0.0


def test_add_of_a_translation_is_its_length() -> None:
    d = np.array([0.003, -0.004, 0.0])
    assert add(R0, T0 + d, R0, T0, PTS) == pytest.approx(0.005)


def test_add_s_brute_force_and_bounds() -> None:
    R = axis_angle_rotation([1, 0, 0], 0.2)
    t = T0 + np.array([0.004, 0, 0.01])
    est, gt = PTS @ R.T + t, PTS @ R0.T + T0
    brute = np.linalg.norm(gt[:, None] - est[None], axis=2).min(axis=1).mean()
    assert add_s(R, t, R0, T0, PTS, chunk=37) == pytest.approx(brute, rel=1e-9)
    assert add_s(R, t, R0, T0, PTS) <= add(R, t, R0, T0, PTS)


def test_add_s_ignores_a_symmetry_that_add_sees() -> None:
    cube = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * 0.05
    quarter = R0 @ axis_angle_rotation([0, 0, 1], math.pi / 2)  # the cube onto itself
    assert add_s(quarter, T0, R0, T0, cube) == pytest.approx(0.0, abs=1e-12)
    assert add(quarter, T0, R0, T0, cube) > 0.05
    assert add_or_add_s(quarter, T0, R0, T0, cube, symmetric=True) == pytest.approx(0, abs=1e-12)
    assert add_or_add_s(quarter, T0, R0, T0, cube, symmetric=False) > 0.05


def test_add_s_accuracy() -> None:
    errs = [0.5, 1.5, np.nan, 0.99, np.inf]
    assert add_s_accuracy(errs, 10.0) == pytest.approx(2 / 5)
    assert add_s_accuracy(errs, [10.0, 20, 10, 10, 10]) == pytest.approx(3 / 5)
    assert math.isnan(add_s_accuracy([], 1.0))


def test_speed_score_of_identical_poses_is_zero() -> None:
    q = rotation_to_quat(R0)
    s = speed_score(q, T0, q, T0, apply_threshold=False)
    assert (s.e_t, s.e_q, s.e_pose) == (0.0, 0.0, 0.0)
    assert speed_score(-q, T0, q, T0).e_pose == 0.0  # q and -q are one rotation


@pytest.mark.parametrize("deg", [1.0, 10.0, 90.0, 179.0])
def test_speed_score_of_a_rotation_offset_is_its_angle(deg: float) -> None:
    R = axis_angle_rotation([0.4, -0.2, 1.0], math.radians(deg)) @ R0
    s = speed_score(rotation_to_quat(R), T0, rotation_to_quat(R0), T0)
    assert s.e_q_deg == pytest.approx(deg, abs=1e-6)
    assert s.e_q == pytest.approx(math.radians(deg), abs=1e-8)
    assert s.e_pose == pytest.approx(s.e_q)
    assert s.e_q == pytest.approx(rotation_angle(R, R0), abs=1e-6)


def test_speed_score_position_and_thresholds() -> None:
    q = rotation_to_quat(R0)
    t_gt = np.array([0.0, 0.0, 10.0])
    s = speed_score(q, t_gt + np.array([0.3, 0.4, 0.0]), q, t_gt)
    assert (s.e_t, s.e_t_norm, s.e_pose) == pytest.approx((0.5, 0.05, 0.05))
    below = t_gt + np.array([0, 0, 10 * SPEED_POSITION_THRESHOLD * 0.9])
    assert speed_score(q, below, q, t_gt).score_t == 0.0
    assert speed_score(q, below, q, t_gt, apply_threshold=False).score_t > 0
    small = axis_angle_rotation([1, 0, 0], math.radians(SPEED_ORIENTATION_THRESHOLD_DEG * 0.5)) @ R0
    s = speed_score(rotation_to_quat(small), t_gt, q, t_gt)
    assert s.score_q == 0.0 and s.e_q_deg == pytest.approx(SPEED_ORIENTATION_THRESHOLD_DEG * 0.5)
    large = axis_angle_rotation([1, 0, 0], math.radians(SPEED_ORIENTATION_THRESHOLD_DEG * 2)) @ R0
    assert speed_score(rotation_to_quat(large), t_gt, q, t_gt).score_q > 0


def test_speed_score_bad_input() -> None:
    q = np.array([1.0, 0, 0, 0])
    with pytest.raises(ArchtoolsError):
        speed_score(q, [0, 0, 1.0], q, [0, 0, 0.0])
    with pytest.raises(ArchtoolsError):
        speed_score([0, 0, 0, 0], [0, 0, 1.0], q, [0, 0, 1.0])
    with pytest.raises(ArchtoolsError):
        speed_score(q, [0, 1.0], q, [0, 0, 1.0])


def test_reprojection_error() -> None:
    from archtools.geometry import project

    uv = project(PTS, R0, T0, K)
    assert reprojection_error(R0, T0, PTS, uv, K) == pytest.approx(0.0, abs=1e-9)
    assert reprojection_error(R0, T0, PTS, uv + np.array([3.0, 4.0]), K) == pytest.approx(5.0)
    with pytest.raises(ArchtoolsError):
        reprojection_error(R0, T0, PTS, uv[:5], K)
