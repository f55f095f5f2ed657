"""Pose from 2D-3D keypoint matches with OpenCV: EPnP or SQPnP, RANSAC optional, LM refinement.

Example:
    >>> import numpy as np
    >>> from archtools.geometry import axis_angle_rotation, project
    >>> pts = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    >>> K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    >>> R0, t0 = axis_angle_rotation([1, 2, 3], 0.7), np.array([0.1, -0.2, 8.0])
    >>> R, t = solve(pts, project(pts, R0, t0, K), K)
    >>> bool(np.allclose(R, R0, atol=1e-6) and np.allclose(t, t0, atol=1e-6))
    True
"""

from __future__ import annotations

from typing import Literal

import cv2
import numpy as np

from archtools.errors import ArchtoolsError

PnPMethod = Literal["epnp", "sqpnp"]
_FLAGS: dict[str, int] = {"epnp": cv2.SOLVEPNP_EPNP, "sqpnp": cv2.SOLVEPNP_SQPNP}
PNP_METHODS: tuple[str, ...] = tuple(_FLAGS)
"""The PnP solvers :func:`solve` offers."""
MIN_POINTS = 4
_DIST_SIZES = (4, 5, 8, 12, 14)


def _check_inputs(
    points_3d: object,
    points_2d: object,
    camera_matrix: object,
    dist_coeffs: object | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    p3 = np.asarray(points_3d, dtype=np.float64)
    p2 = np.asarray(points_2d, dtype=np.float64)
    k = np.asarray(camera_matrix, dtype=np.float64)
    if p3.ndim != 2 or p3.shape[1] != 3:
        raise ArchtoolsError(f"points_3d must be (N, 3), got shape {p3.shape}")
    if p2.ndim != 2 or p2.shape[1] != 2:
        raise ArchtoolsError(f"points_2d must be (N, 2), got shape {p2.shape}")
    if len(p3) != len(p2):
        raise ArchtoolsError(f"{len(p3)} 3D points but {len(p2)} 2D points")
    if len(p3) < MIN_POINTS:
        raise ArchtoolsError(f"PnP needs at least {MIN_POINTS} points, got {len(p3)}")
    if not (np.all(np.isfinite(p3)) and np.all(np.isfinite(p2))):
        raise ArchtoolsError("PnP points contain NaN or inf")
    if k.shape != (3, 3) or not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0:
        raise ArchtoolsError(f"camera_matrix must be finite 3x3 with fx, fy > 0, got {k.tolist()}")
    if dist_coeffs is None:
        d = np.zeros(5)
    else:
        d = np.asarray(dist_coeffs, dtype=np.float64).ravel()
        if d.size not in _DIST_SIZES or not np.all(np.isfinite(d)):
            raise ArchtoolsError(
                f"dist_coeffs must be 4, 5, 8, 12 or 14 finite numbers, got {d.size}"
            )
    centred = p3 - p3.mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False)
    if sv[0] == 0 or sv[1] <= 1e-9 * sv[0]:
        raise ArchtoolsError("degenerate PnP input: the 3D points are (nearly) collinear")
    return np.ascontiguousarray(p3), np.ascontiguousarray(p2), k, d


def solve(
    points_3d: object,
    points_2d: object,
    camera_matrix: object,
    method: PnPMethod = "epnp",
    refine: bool = True,
    ransac: bool = False,
    dist_coeffs: object | None = None,
    reprojection_threshold: float = 8.0,
    ransac_iterations: int = 200,
    ransac_confidence: float = 0.999,
) -> tuple[np.ndarray, np.ndarray]:
    """The pose ``(R, t)`` (model to camera) that projects ``points_3d`` onto ``points_2d``.

    Args:
        points_3d: ``(N, 3)`` model points, N >= 4, not collinear.
        points_2d: ``(N, 2)`` pixels (centres at integers).
        camera_matrix: ``(3, 3)`` intrinsics.
        method: ``"epnp"`` or ``"sqpnp"`` (OpenCV's ``SOLVEPNP_EPNP`` / ``SOLVEPNP_SQPNP``).
        refine: polish with Levenberg-Marquardt (``cv2.solvePnPRefineLM``), on the RANSAC
            inliers when ``ransac``.
        ransac: robust estimation with ``cv2.solvePnPRansac``.
        dist_coeffs: OpenCV distortion coefficients (None: none).
        reprojection_threshold: RANSAC inlier threshold in pixels.
        ransac_iterations: RANSAC iterations.
        ransac_confidence: RANSAC confidence.

    Returns:
        ``R`` ``(3, 3)`` and ``t`` ``(3,)``.

    Raises:
        ArchtoolsError: bad shapes, fewer than 4 points, NaN/inf, collinear points, a bad camera,
            or OpenCV finding no solution.
    """
    if method not in _FLAGS:
        raise ArchtoolsError(f"unknown PnP method {method!r} (valid: {', '.join(_FLAGS)})")
    p3, p2, k, d = _check_inputs(points_3d, points_2d, camera_matrix, dist_coeffs)
    inliers: np.ndarray = np.arange(len(p3))
    try:
        if ransac:
            ok, rvec, tvec, found = cv2.solvePnPRansac(
                p3, p2, k, d,
                iterationsCount=ransac_iterations,
                reprojectionError=float(reprojection_threshold),
                confidence=ransac_confidence,
                flags=_FLAGS[method],
            )  # fmt: skip
            if ok and found is not None and len(found) >= MIN_POINTS:
                inliers = np.asarray(found).ravel()
        else:
            ok, rvec, tvec = cv2.solvePnP(p3, p2, k, d, flags=_FLAGS[method])
        if not ok or not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
            raise ArchtoolsError(f"PnP ({method}) found no solution for these {len(p3)} points")
        if refine:
            rvec, tvec = cv2.solvePnPRefineLM(p3[inliers], p2[inliers], k, d, rvec, tvec)
    except cv2.error as exc:
        raise ArchtoolsError(f"PnP ({method}) failed in OpenCV: {str(exc).strip()}") from None
    R, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64))
    t = np.asarray(tvec, dtype=np.float64).reshape(3)
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        raise ArchtoolsError(f"PnP ({method}) returned a non-finite pose")
    return R, t
