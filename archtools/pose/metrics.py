"""6DoF pose metrics: ADD, ADD-S, ADD(-S) accuracy, SPEED+ score, 2D errors (numpy only).

* ADD (Hinterstoisser et al., 2012): mean distance between the model points under the estimated
  and the true pose. ADD-S, for symmetric objects: mean distance from each point under the true
  pose to the *closest* point under the estimated pose. A pose is correct when its ADD(-S) is
  below 10 % of the object's diameter (the LINEMOD protocol the paper reports).
* SPEED+ score, as the Kelvins Pose Estimation 2021 competition (SPEC2021, SPEED+ data) defines
  it (https://kelvins.esa.int/pose-estimation-2021/scoring): position error
  ``e_t = |t_gt - t|_2`` (metres), normalised ``e_t / |t_gt|_2``; orientation error
  ``e_q = 2 arccos(|<q, q_gt>|)`` (radians); to account for the calibration precision of the
  testbed, a normalised position error below ``2.173e-3`` (2.173 mm per metre of distance) and
  an orientation error below ``0.169`` degrees are set to 0 before summing:
  ``e_pose = score_t + score_q``. The earlier SPEED challenge (2019,
  https://kelvins.esa.int/satellite-pose-estimation-challenge/scoring) used the same sum without
  thresholds (``apply_threshold=False``).

Example:
    >>> import numpy as np
    >>> pts = np.array([[0.1, 0, 0], [-0.1, 0, 0], [0, 0.05, 0]])
    >>> R, t = np.eye(3), np.array([0.0, 0.0, 1.0])
    >>> round(add(R, t + [0.01, 0, 0], R, t, pts), 12)
    0.01
    >>> s = speed_score(np.array([1.0, 0, 0, 0]), t, np.array([1.0, 0, 0, 0]), t)
    >>> s.e_pose, s.e_q_deg
    (0.0, 0.0)
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from archtools.errors import ArchtoolsError
from archtools.geometry import project, transform

ADD_THRESHOLD = 0.1
"""A pose is correct when its ADD(-S) is below this fraction of the object diameter."""
SPEED_POSITION_THRESHOLD = 2.173e-3
"""SPEC2021: normalised position errors below this are set to 0."""
SPEED_ORIENTATION_THRESHOLD_DEG = 0.169
"""SPEC2021: orientation errors below this (degrees) are set to 0."""


def _points(model_points: object) -> np.ndarray:
    p = np.asarray(model_points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise ArchtoolsError(f"model_points must be (N, 3) with N >= 1, got shape {p.shape}")
    return p


def add(
    R: np.ndarray, t: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray, model_points: object
) -> float:
    """ADD: mean distance between corresponding model points under the two poses."""
    p = _points(model_points)
    return float(np.linalg.norm(transform(p, R, t) - transform(p, R_gt, t_gt), axis=1).mean())


def add_s(
    R: np.ndarray,
    t: np.ndarray,
    R_gt: np.ndarray,
    t_gt: np.ndarray,
    model_points: object,
    chunk: int | None = None,
) -> float:
    """ADD-S: mean over true-pose points of the distance to the closest estimated-pose point.

    Exact, by a chunked nearest-neighbour search over explicit differences (``chunk`` rows of
    ``N x 3`` at a time; ``None`` sizes the chunk to about 2**20 distances).
    """
    p = _points(model_points)
    est = transform(p, R, t)
    gt = transform(p, R_gt, t_gt)
    step = chunk if chunk is not None else max(1, 2**20 // len(est))
    total = 0.0
    for i in range(0, len(gt), step):
        diff = gt[i : i + step, None, :] - est[None, :, :]
        total += float(np.sqrt((diff**2).sum(axis=2).min(axis=1)).sum())
    return total / len(gt)


def add_or_add_s(
    R: np.ndarray,
    t: np.ndarray,
    R_gt: np.ndarray,
    t_gt: np.ndarray,
    model_points: object,
    symmetric: bool,
) -> float:
    """ADD-S for a symmetric object, ADD otherwise (the ADD(-S) of the LINEMOD protocol)."""
    fn = add_s if symmetric else add
    return fn(R, t, R_gt, t_gt, model_points)


def add_s_accuracy(
    errors: object, diameters: object, threshold: float = ADD_THRESHOLD
) -> float:
    """Fraction of poses whose ADD(-S) error is below ``threshold`` x diameter.

    Args:
        errors: ADD or ADD-S errors, one per pose (NaN or inf = a failed estimate, incorrect).
        diameters: the objects' diameters, one per pose (or one for all).
        threshold: the fraction of the diameter (0.1 in the LINEMOD protocol).

    Returns:
        The accuracy in 0..1 (NaN for no poses).
    """
    e = np.asarray(errors, dtype=np.float64).ravel()
    d = np.broadcast_to(np.asarray(diameters, dtype=np.float64).ravel(), e.shape)
    if e.size == 0:
        return float("nan")
    ok = np.isfinite(e) & (e < threshold * d)
    return float(ok.mean())


@dataclass(frozen=True)
class SpeedScore:
    """The SPEED+ errors of one pose (see the module docstring).

    Attributes:
        e_t: position error, metres (the units of ``t``).
        e_t_norm: ``e_t / |t_gt|``.
        e_q: orientation error, radians.
        e_q_deg: the same in degrees.
        score_t: ``e_t_norm``, set to 0 below the position threshold.
        score_q: ``e_q``, set to 0 below the orientation threshold.
        e_pose: ``score_t + score_q``.
    """

    e_t: float
    e_t_norm: float
    e_q: float
    e_q_deg: float
    score_t: float
    score_q: float
    e_pose: float

    def as_dict(self) -> dict[str, float]:
        """The fields as a plain dict."""
        return asdict(self)


def _unit_quat(q: object, name: str) -> np.ndarray:
    v = np.asarray(q, dtype=np.float64).ravel()
    if v.size != 4 or not np.all(np.isfinite(v)) or np.linalg.norm(v) == 0:
        raise ArchtoolsError(f"{name} must be 4 finite numbers, not all zero (scalar first)")
    return v / np.linalg.norm(v)


def speed_score(
    q: object,
    t: object,
    q_gt: object,
    t_gt: object,
    apply_threshold: bool = True,
    position_threshold: float = SPEED_POSITION_THRESHOLD,
    orientation_threshold_deg: float = SPEED_ORIENTATION_THRESHOLD_DEG,
) -> SpeedScore:
    """SPEED+ errors of an estimated pose ``(q, t)`` against the truth ``(q_gt, t_gt)``.

    Quaternions are scalar-first (SPEED+'s ``q_vbs2tango_true``); their sign does not matter.
    """
    qe, qg = _unit_quat(q, "q"), _unit_quat(q_gt, "q_gt")
    te = np.asarray(t, dtype=np.float64).ravel()
    tg = np.asarray(t_gt, dtype=np.float64).ravel()
    if te.size != 3 or tg.size != 3 or not (np.all(np.isfinite(te)) and np.all(np.isfinite(tg))):
        raise ArchtoolsError("t and t_gt must be 3 finite numbers each")
    dist = float(np.linalg.norm(tg))
    if dist == 0:
        raise ArchtoolsError("t_gt must not be zero (the position error is relative to |t_gt|)")
    e_t = float(np.linalg.norm(tg - te))
    e_t_norm = e_t / dist
    e_q = 2.0 * math.acos(min(1.0, abs(float(qe @ qg))))
    e_q_deg = math.degrees(e_q)
    score_t, score_q = e_t_norm, e_q
    if apply_threshold:
        score_t = 0.0 if e_t_norm < position_threshold else e_t_norm
        score_q = 0.0 if e_q_deg < orientation_threshold_deg else e_q
    return SpeedScore(e_t, e_t_norm, e_q, e_q_deg, score_t, score_q, score_t + score_q)


def reprojection_error(
    R: np.ndarray,
    t: np.ndarray,
    points_3d: object,
    points_2d: object,
    camera_matrix: np.ndarray,
    dist_coeffs: np.ndarray | None = None,
) -> float:
    """Mean pixel distance between ``points_3d`` projected with ``(R, t)`` and ``points_2d``."""
    p2 = np.asarray(points_2d, dtype=np.float64).reshape(-1, 2)
    proj = project(_points(points_3d), R, t, camera_matrix, dist_coeffs)
    if len(proj) != len(p2):
        raise ArchtoolsError(f"{len(proj)} 3D points but {len(p2)} 2D points")
    return float(np.linalg.norm(proj - p2, axis=1).mean())


def projection_2d_error(
    R: np.ndarray,
    t: np.ndarray,
    R_gt: np.ndarray,
    t_gt: np.ndarray,
    model_points: object,
    camera_matrix: np.ndarray,
    dist_coeffs: np.ndarray | None = None,
) -> float:
    """Mean pixel distance between the model points projected with the two poses (the
    "2D projection" metric; a pose is usually counted correct below 5 px)."""
    p = _points(model_points)
    a = project(p, R, t, camera_matrix, dist_coeffs)
    b = project(p, R_gt, t_gt, camera_matrix, dist_coeffs)
    return float(np.linalg.norm(a - b, axis=1).mean())
