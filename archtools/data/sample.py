"""The one sample type that every data layout returns, its sequence base, and normalisation.

A :class:`Sample` is a network input image (``H x W x 3`` uint8, RGB) with its K keypoints in
that image's pixel coordinates (pixel centres at integers, see :mod:`archtools.geometry`).
Samples with a pose also carry what 6DoF evaluation needs: the pose ``(R, t)``, the camera of
the *original* image (``camera_matrix``, ``dist_coeffs``), the :class:`~archtools.data.models.
ObjectModel` and the :class:`~archtools.geometry.Crop` that maps the input image back to the
original one (``None`` when the input is the original image). Every data set derives from
:class:`SampleSequence`, which gives it indexing (negative indices, slices, ``IndexError``) and
iteration from two methods: ``__len__`` and ``_sample(i)`` for ``0 <= i < len``.

Example:
    >>> import numpy as np
    >>> s = Sample(image=np.zeros((32, 32, 3), np.uint8), keypoints_2d=np.zeros((9, 2)),
    ...            visibility=np.ones(9, bool), name="a")
    >>> s.has_pose, s.keypoints_original.shape, normalize_image(s.image).shape
    (False, (9, 2), (3, 32, 32))
    >>> class Two(SampleSequence):
    ...     def __len__(self) -> int:
    ...         return 2
    ...     def _sample(self, index: int) -> Sample:
    ...         return Sample(s.image, s.keypoints_2d, s.visibility, name=str(index))
    >>> Two()[-1].name, [x.name for x in Two()[::-1]], [x.name for x in Two()]
    ('1', ['1', '0'], ['0', '1'])
"""

from __future__ import annotations

import operator
from abc import abstractmethod
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import SupportsIndex, overload

import numpy as np

from archtools.data.models import ObjectModel
from archtools.geometry import Crop

IMAGE_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
"""Per-channel RGB mean of :func:`normalize_image` (the ImageNet statistics)."""
IMAGE_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)
"""Per-channel RGB standard deviation of :func:`normalize_image`."""


@dataclass(frozen=True, eq=False)
class Sample:
    """One network input with its keypoints and, when known, its 6DoF pose.

    Attributes:
        image: ``(H, W, 3)`` uint8, RGB, the network input.
        keypoints_2d: ``(K, 2)`` float, (x, y) in ``image`` pixels.
        visibility: ``(K,)`` bool, the keypoint lies inside ``image``.
        name: where the sample came from (file name, scene/image id).
        object_id: the object's name (per-object metrics group by it).
        R, t: the pose, model to camera (``R @ p + t``); None without a pose.
        camera_matrix: ``(3, 3)`` intrinsics of the original image.
        dist_coeffs: OpenCV distortion coefficients of the original image, or None.
        model: the object (3D keypoints, model points, diameter, symmetric).
        crop: maps ``image`` coordinates back to the original image; None = same image.
    """

    image: np.ndarray
    keypoints_2d: np.ndarray
    visibility: np.ndarray
    name: str
    object_id: str = ""
    R: np.ndarray | None = None
    t: np.ndarray | None = None
    camera_matrix: np.ndarray | None = None
    dist_coeffs: np.ndarray | None = None
    model: ObjectModel | None = None
    crop: Crop | None = None

    @property
    def has_pose(self) -> bool:
        """True when the sample carries everything 6DoF evaluation needs."""
        return (
            self.R is not None
            and self.t is not None
            and self.camera_matrix is not None
            and self.model is not None
        )

    @property
    def keypoints_original(self) -> np.ndarray:
        """The keypoints in original-image pixels (through :attr:`crop`)."""
        return self.keypoints_2d if self.crop is None else self.crop.to_original(self.keypoints_2d)

    @property
    def height(self) -> int:
        """Height of :attr:`image`."""
        return int(self.image.shape[0])

    @property
    def width(self) -> int:
        """Width of :attr:`image`."""
        return int(self.image.shape[1])


class SampleSequence(Sequence[Sample]):
    """A read-only sequence of :class:`Sample`, built on demand from its index.

    A subclass defines ``__len__`` and ``_sample(index)`` (called with ``0 <= index < len``
    only); this class turns them into ``seq[i]`` (negative ``i`` counts from the end, an index
    outside ``-len..len-1`` raises ``IndexError``), ``seq[a:b:c]`` (a list) and iteration.
    """

    @abstractmethod
    def __len__(self) -> int:
        """The number of samples."""

    @abstractmethod
    def _sample(self, index: int) -> Sample:
        """Sample ``index``, ``0 <= index < len(self)``."""

    @overload
    def __getitem__(self, index: SupportsIndex) -> Sample: ...
    @overload
    def __getitem__(self, index: slice) -> list[Sample]: ...
    def __getitem__(self, index: SupportsIndex | slice) -> Sample | list[Sample]:
        n = len(self)
        if isinstance(index, slice):
            return [self._sample(i) for i in range(*index.indices(n))]
        i = operator.index(index)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"{type(self).__name__} index {index} out of range (length {n})")
        return self._sample(i)

    def __iter__(self) -> Iterator[Sample]:
        return (self._sample(i) for i in range(len(self)))


def crop_around_points(xy: np.ndarray, out_height: int, out_width: int, scale: float) -> Crop:
    """The :meth:`~archtools.geometry.Crop.around` crop of the box of ``(N, 2)`` points."""
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    return Crop.around((lo[0], lo[1], hi[0], hi[1]), out_height, out_width, scale)


def normalize_image(image: np.ndarray) -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB to ``(3, H, W)`` float32: ``(x / 255 - IMAGE_MEAN) / IMAGE_STD``."""
    x = np.asarray(image, dtype=np.float32) / 255.0
    x = (x - IMAGE_MEAN) / IMAGE_STD
    return np.ascontiguousarray(x.transpose(2, 0, 1))


def batch_images(samples: list[Sample]) -> np.ndarray:
    """Stack the normalised images of ``samples`` into ``(N, 3, H, W)`` float32."""
    return np.stack([normalize_image(s.image) for s in samples])
