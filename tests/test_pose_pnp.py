"""PnP: ground-truth keypoints recover the pose; degenerate inputs are refused."""

from __future__ import annotations

import numpy as np
import pytest

from archtools.data.synthetic import SyntheticDataset
from archtools.errors import ArchtoolsError
from archtools.geometry import axis_angle_rotation, project, rotation_angle
from archtools.pose.metrics import add
from archtools.pose.pnp import solve

DATA = SyntheticDataset(n=6, height=96, width=128, seed=5)
K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
CUBE = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)


@pytest.mark.parametrize("method", ["epnp", "sqpnp"])
@pytest.mark.parametrize("ransac", [False, True])
def test_ground_truth_keypoints_recover_the_pose(method: str, ransac: bool) -> None:
    for s in DATA:
        assert s.model is not None and s.R is not None and s.t is not None
        R, t = solve(s.model.keypoints_3d, s.keypoints_2d, s.camera_matrix, method=method,  # type: ignore[arg-type]
                     ransac=ransac)  # fmt: skip
        assert rotation_angle(R, s.R) < 1e-5
        assert np.linalg.norm(t - s.t) < 1e-5 * np.linalg.norm(s.t)


def test_refinement_does_not_hurt_noisy_input() -> None:
    s = DATA[0]
    assert s.model is not None and s.R is not None and s.t is not None
    noisy = s.keypoints_2d + np.random.default_rng(0).normal(0, 1.0, s.keypoints_2d.shape)
    res = {}
    for refine in (False, True):
        R, t = solve(s.model.keypoints_3d, noisy, s.camera_matrix, refine=refine)
        reproj = project(s.model.keypoints_3d, R, t, s.camera_matrix)
        res[refine] = float(np.linalg.norm(reproj - noisy))
    assert res[True] <= res[False] + 1e-9


def test_ransac_rejects_an_outlier() -> None:
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(12, 3))
    R0, t0 = axis_angle_rotation([1, 0, 1], 0.5), np.array([0.2, 0.1, 10.0])
    uv = project(pts, R0, t0, K)
    uv[4] += [60.0, -45.0]
    R_plain, t_plain = solve(pts, uv, K)
    R_rob, t_rob = solve(pts, uv, K, ransac=True, reprojection_threshold=3.0)
    err_plain = add(R_plain, t_plain, R0, t0, pts)
    err_rob = add(R_rob, t_rob, R0, t0, pts)
    assert err_rob < 1e-6 < err_plain


def test_distortion_is_used() -> None:
    dist = np.array([-0.25, 0.08, 0.001, -0.001, 0.0])
    R0, t0 = axis_angle_rotation([0, 1, 1], 0.9), np.array([0.5, -0.3, 9.0])
    uv = project(CUBE, R0, t0, K, dist)
    R, t = solve(CUBE, uv, K, dist_coeffs=dist)
    assert rotation_angle(R, R0) < 1e-6 and np.allclose(t, t0, atol=1e-5)
    R_nodist, _ = solve(CUBE, uv, K)
    assert rotation_angle(R_nodist, R0) > 1e-4


@pytest.mark.parametrize(
    ("p3", "p2", "cam", "match"),
    [
        (CUBE[:3], np.zeros((3, 2)), K, "at least 4"),
        (CUBE, np.zeros((7, 2)), K, "8 3D points but 7"),
        (CUBE[:, :2], np.zeros((8, 2)), K, r"\(N, 3\)"),
        (CUBE, np.zeros((8, 3)), K, r"\(N, 2\)"),
        (np.where(np.arange(24).reshape(8, 3) == 5, np.nan, CUBE), np.zeros((8, 2)), K, "NaN"),
        (CUBE, np.full((8, 2), np.inf), K, "NaN or inf"),
        (np.outer(np.arange(5.0), [1, 2, 3]), np.zeros((5, 2)), K, "collinear"),
        (CUBE, np.zeros((8, 2)), np.eye(2), "camera_matrix"),
        (CUBE, np.zeros((8, 2)), -K, "camera_matrix"),
    ],
)
def test_degenerate_inputs_are_refused(
    p3: np.ndarray, p2: np.ndarray, cam: np.ndarray, match: str
) -> None:
    with pytest.raises(ArchtoolsError, match=match):
        solve(p3, p2, cam)


def test_bad_method_and_distortion() -> None:
    uv = project(CUBE, np.eye(3), np.array([0, 0, 10.0]), K)
    with pytest.raises(ArchtoolsError, match="unknown PnP method"):
        solve(CUBE, uv, K, method="p3p")  # type: ignore[arg-type]
    with pytest.raises(ArchtoolsError, match="dist_coeffs"):
        solve(CUBE, uv, K, dist_coeffs=np.zeros(3))
