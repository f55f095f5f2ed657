"""Pose geometry, torch-free: quaternions, rotations, projection, crops and the heatmap grid.

Conventions (one place for the whole toolkit):

* **Pose**: a model point ``p`` maps to the camera frame as ``R @ p + t`` (OpenCV, BOP's
  ``cam_R_m2c``/``cam_t_m2c``, SPEED+'s body-to-camera pose).
* **Quaternions** are scalar-first ``(w, x, y, z)``, Hamilton, as SPEED+ stores
  ``q_vbs2tango_true``: ``quat_to_rotation(q)`` is the ``R`` above. (The SPEED+ baseline
  ``tpark94/speedplusbaseline`` projects with ``quat2dcm(q).T`` as the body-to-camera rotation;
  its ``quat2dcm`` is the transposed Hamilton matrix, so the two agree.)
* **Pixels**: pixel ``(row i, column j)`` has its centre at ``(x, y) = (j, i)`` and covers
  ``[j - 0.5, j + 0.5]``; an image ``W`` pixels wide spans ``[-0.5, W - 0.5]``. This is the
  convention of OpenCV's projection, drawing and ``warpAffine``.
* **Crop and resize** (:class:`Crop`): a box ``[x0, x1] x [y0, y1]`` (edges, in the original
  image's continuous coordinates) is mapped onto the whole ``out_width x out_height`` input
  image, edge to edge (the ``align_corners=False`` convention).
* **Heatmaps** (:class:`HeatmapGrid`): heatmap cell ``(r, c)`` sits at input pixel
  ``(x, y) = (S c, S r)``, ``S`` being the product of the strides before the head (4 in
  ``fpgnas-v1``). That is where the receptive field of the cell is centred: every conv of the
  space pads ``k // 2``, so output index ``j`` of a stride-``s`` conv looks at input ``s j``.
  The heatmap size is :func:`archtools.space.propagate`'s ``head_hw``.

Example:
    >>> import numpy as np
    >>> q = np.array([np.cos(0.25), 0.0, 0.0, np.sin(0.25)])   # 0.5 rad about z
    >>> R = quat_to_rotation(q)
    >>> bool(np.allclose(rotation_to_quat(R), q)), round(rotation_angle(R, np.eye(3)), 6)
    (True, 0.5)
    >>> g = heatmap_grid(64, 64)
    >>> g.heatmap_hw, g.stride, g.to_input(np.array([[1.0, 2.0]])).tolist()
    ((16, 16), 4, [[4.0, 8.0]])
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from archtools.errors import ArchtoolsError
from archtools.space.macro import FUSION_TAPS, LAYERS, STEM_STRIDE
from archtools.space.shapes import propagate

# ---------------------------------------------------------------------------------------------
# Rotations


def quat_to_rotation(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a scalar-first unit quaternion ``(w, x, y, z)`` (normalised first).

    Args:
        q: shape ``(4,)`` or ``(..., 4)``.

    Returns:
        Shape ``(3, 3)`` or ``(..., 3, 3)``.
    """
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1] != 4:
        raise ArchtoolsError(f"a quaternion has 4 components, got shape {q.shape}")
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if not np.all(np.isfinite(q)) or np.any(n == 0):
        raise ArchtoolsError("quaternion must be finite and non-zero")
    w, x, y, z = np.moveaxis(q / n, -1, 0)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def rotation_to_quat(R: np.ndarray) -> np.ndarray:
    """Scalar-first unit quaternion of a rotation matrix, with ``w >= 0``.

    Uses Bar-Itzhack's method (eigenvector of a symmetric 4x4 matrix), which also gives the
    nearest quaternion when ``R`` is slightly non-orthogonal.
    """
    m = np.asarray(R, dtype=np.float64)
    if m.shape != (3, 3) or not np.all(np.isfinite(m)):
        raise ArchtoolsError(f"a rotation matrix is a finite 3x3 array, got shape {m.shape}")
    (xx, xy, xz), (yx, yy, yz), (zx, zy, zz) = m
    k = np.array(
        [
            [xx - yy - zz, yx + xy, zx + xz, zy - yz],
            [yx + xy, yy - xx - zz, zy + yz, xz - zx],
            [zx + xz, zy + yz, zz - xx - yy, yx - xy],
            [zy - yz, xz - zx, yx - xy, xx + yy + zz],
        ]
    ) / 3.0
    _, vecs = np.linalg.eigh(k)
    x, y, z, w = vecs[:, -1]
    q = np.array([w, x, y, z])
    return q if w >= 0 else -q


def rotation_angle(R: np.ndarray, R_ref: np.ndarray) -> float:
    """Angle (radians, 0..pi) of the rotation taking ``R_ref`` to ``R``."""
    c = (np.trace(np.asarray(R) @ np.asarray(R_ref).T) - 1.0) / 2.0
    return float(math.acos(min(1.0, max(-1.0, c))))


def axis_angle_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation by ``angle`` radians about ``axis`` (normalised)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    q = np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * a])
    return quat_to_rotation(q)


# ---------------------------------------------------------------------------------------------
# Projection


def transform(points: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Model points ``(N, 3)`` to the camera frame: ``points @ R.T + t``."""
    return np.asarray(points, dtype=np.float64) @ np.asarray(R, dtype=np.float64).T + np.reshape(
        np.asarray(t, dtype=np.float64), (1, 3)
    )


def project(
    points: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    camera_matrix: np.ndarray,
    dist_coeffs: np.ndarray | None = None,
) -> np.ndarray:
    """Project model points ``(N, 3)`` to pixels ``(N, 2)`` (pixel centres at integers).

    Without distortion this is plain numpy; with ``dist_coeffs`` it is ``cv2.projectPoints``.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if dist_coeffs is not None and np.any(np.asarray(dist_coeffs) != 0):
        rvec, _ = cv2.Rodrigues(np.asarray(R, dtype=np.float64))
        out, _ = cv2.projectPoints(
            pts,
            rvec,
            np.asarray(t, dtype=np.float64).reshape(3, 1),
            np.asarray(camera_matrix, dtype=np.float64),
            np.asarray(dist_coeffs, dtype=np.float64).ravel(),
        )
        return np.asarray(out, dtype=np.float64).reshape(-1, 2)
    cam = transform(pts, R, t) @ np.asarray(camera_matrix, dtype=np.float64).T
    return cam[:, :2] / cam[:, 2:3]


def inside_image(xy: np.ndarray, height: int, width: int, margin: float = 0.0) -> np.ndarray:
    """Boolean mask of points inside ``[-0.5, W - 0.5] x [-0.5, H - 0.5]`` shrunk by ``margin``."""
    p = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    lo = -0.5 + margin
    return (
        np.isfinite(p).all(axis=1)
        & (p[:, 0] >= lo)
        & (p[:, 1] >= lo)
        & (p[:, 0] <= width - 0.5 - margin)
        & (p[:, 1] <= height - 0.5 - margin)
    )


# ---------------------------------------------------------------------------------------------
# Crop and resize


@dataclass(frozen=True)
class Crop:
    """A box of an original image mapped onto a whole ``out_width x out_height`` image.

    Attributes:
        x0, y0, x1, y1: the box edges in original-image continuous coordinates (the whole of a
            ``W x H`` image is ``(-0.5, -0.5, W - 0.5, H - 0.5)``).
        out_height, out_width: size of the image the box is resized to.
    """

    x0: float
    y0: float
    x1: float
    y1: float
    out_height: int
    out_width: int

    def __post_init__(self) -> None:
        vals = (self.x0, self.y0, self.x1, self.y1)
        if not all(math.isfinite(v) for v in vals) or self.x1 <= self.x0 or self.y1 <= self.y0:
            raise ArchtoolsError(f"bad crop box {vals}: need finite x0 < x1 and y0 < y1")
        if self.out_height < 1 or self.out_width < 1:
            raise ArchtoolsError(f"bad crop output size {self.out_height}x{self.out_width}")

    @classmethod
    def full(cls, height: int, width: int, out_height: int, out_width: int) -> Crop:
        """The whole ``height x width`` image resized to ``out_height x out_width``."""
        return cls(-0.5, -0.5, width - 0.5, height - 0.5, out_height, out_width)

    @classmethod
    def around(
        cls,
        bbox_xyxy: tuple[float, float, float, float],
        out_height: int,
        out_width: int,
        scale: float = 1.25,
    ) -> Crop:
        """A box centred on ``bbox_xyxy`` (edges), enlarged by ``scale``, with the output's aspect.

        The box is the smallest of the output's aspect ratio that holds the enlarged bbox; it
        may extend past the image (the outside is filled with zeros when cropping).
        """
        bx0, by0, bx1, by1 = (float(v) for v in bbox_xyxy)
        cx, cy = (bx0 + bx1) / 2, (by0 + by1) / 2
        w = max(bx1 - bx0, 1.0) * scale
        h = max(by1 - by0, 1.0) * scale
        aspect = out_width / out_height
        w, h = max(w, h * aspect), max(h, w / aspect)
        return cls(cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2, out_height, out_width)

    @property
    def scale(self) -> tuple[float, float]:
        """Output pixels per original pixel, (sx, sy)."""
        return self.out_width / (self.x1 - self.x0), self.out_height / (self.y1 - self.y0)

    def affine(self) -> np.ndarray:
        """The 2x3 matrix mapping original pixel coordinates to output pixel coordinates."""
        sx, sy = self.scale
        return np.array([[sx, 0.0, -self.x0 * sx - 0.5], [0.0, sy, -self.y0 * sy - 0.5]])

    def from_original(self, xy: np.ndarray) -> np.ndarray:
        """Original-image points ``(..., 2)`` to output-image points."""
        sx, sy = self.scale
        p = np.asarray(xy, dtype=np.float64)
        return np.stack([(p[..., 0] - self.x0) * sx - 0.5, (p[..., 1] - self.y0) * sy - 0.5], -1)

    def to_original(self, xy: np.ndarray) -> np.ndarray:
        """Output-image points ``(..., 2)`` back to original-image points."""
        sx, sy = self.scale
        p = np.asarray(xy, dtype=np.float64)
        return np.stack([(p[..., 0] + 0.5) / sx + self.x0, (p[..., 1] + 0.5) / sy + self.y0], -1)

    def camera_matrix(self, camera_matrix: np.ndarray) -> np.ndarray:
        """The intrinsics of the output image (exact when there is no lens distortion)."""
        a = np.vstack([self.affine(), [0.0, 0.0, 1.0]])
        return a @ np.asarray(camera_matrix, dtype=np.float64)

    def apply(self, image: np.ndarray) -> np.ndarray:
        """Crop and resize ``image`` (bilinear, zeros outside, anti-aliased when shrinking)."""
        sx, sy = self.scale
        src = image
        if min(sx, sy) < 1.0:
            # Gaussian pre-filter against aliasing (skimage's sigma = (1/scale - 1) / 2).
            sig_x, sig_y = max(0.0, (1 / sx - 1) / 2), max(0.0, (1 / sy - 1) / 2)
            if max(sig_x, sig_y) > 0.3:
                src = cv2.GaussianBlur(image, (0, 0), sigmaX=sig_x + 1e-6, sigmaY=sig_y + 1e-6)
        return cv2.warpAffine(
            src,
            self.affine(),
            (self.out_width, self.out_height),
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0,
        )


# ---------------------------------------------------------------------------------------------
# Heatmap grid


@lru_cache(maxsize=1)
def heatmap_stride() -> int:
    """Product of the strides from the input to the heatmaps (stem and layers up to the S1 tap)."""
    s = STEM_STRIDE
    for lay in LAYERS[: FUSION_TAPS[0] + 1]:
        s *= lay.stride
    return s


@dataclass(frozen=True)
class HeatmapGrid:
    """Where the heatmap cells of a network input sit (see the module docstring)."""

    input_hw: tuple[int, int]
    heatmap_hw: tuple[int, int]
    stride: int

    def to_heatmap(self, xy: np.ndarray) -> np.ndarray:
        """Input-image pixel coordinates ``(..., 2)`` (x, y) to heatmap coordinates (u, v)."""
        return np.asarray(xy, dtype=np.float64) / self.stride

    def to_input(self, uv: np.ndarray) -> np.ndarray:
        """Heatmap coordinates ``(..., 2)`` (u = column, v = row) to input-image pixels."""
        return np.asarray(uv, dtype=np.float64) * self.stride


def heatmap_grid(height: int, width: int) -> HeatmapGrid:
    """The heatmap grid of a network input of ``height x width`` (size from ``propagate``)."""
    return HeatmapGrid((height, width), propagate(height, width).head_hw, heatmap_stride())
