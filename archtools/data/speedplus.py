"""A reader for the SPEED+ layout (Stanford SLAB / ESA, the SPEC2021 data).

Layout read::

    ROOT/camera.json           {"cameraMatrix": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],
                                "distCoeffs": [k1, k2, p1, p2, k3], "Nu": 1920, "Nv": 1200, ...}
    ROOT/synthetic/train.json  [{"filename": "img000001.jpg", "q_vbs2tango_true": [w, x, y, z],
                                 "r_Vo2To_vbs_true": [x, y, z]}, ...]   (also validation.json)
    ROOT/synthetic/images/img000001.jpg
    ROOT/keypoints3d.json      {"keypoints_3d": [[x, y, z], ...]}   (see below)

``split`` names the JSON: ``"validation"`` finds ``ROOT/validation.json`` or
``ROOT/synthetic/validation.json``; ``"lightbox/test"`` finds ``ROOT/lightbox/test.json``. The
images are in ``images/`` beside that JSON. The pose maps the Tango body frame to the camera:
``p_cam = R(q) p + r`` with ``R = quat_to_rotation(q)`` (scalar-first Hamilton; see
:mod:`archtools.geometry`), ``r`` in metres.

SPEED+ does not ship the spacecraft's 3D keypoints (the baseline's 11 Tango keypoints are a
separate file); pass them as ``keypoints_3d`` (``(K, 3)`` metres, body frame) or put them in
``ROOT/keypoints3d.json`` as ``{"keypoints_3d": [[x, y, z], ...]}``. They are also the model
points and give the diameter (ADD(-S) is not the SPEED+ metric, the SPEED+ score is). The
image is resized whole to ``height x width`` (``crop=False``), or cropped around the projected
keypoints (``crop=True``, an oracle box from the true pose, as a detector would give).

Example:
    >>> sorted(SPEED_KEYS)
    ['filename', 'q', 't']
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from archtools.data.jsonutil import load_json, read_image_rgb
from archtools.data.models import ObjectModel, model_diameter
from archtools.data.sample import Sample, SampleSequence, crop_around_points
from archtools.errors import ArchtoolsError
from archtools.geometry import Crop, inside_image, project, quat_to_rotation
from archtools.space.macro import check_resolution

CAMERA_NAME = "camera.json"
KEYPOINTS_NAME = "keypoints3d.json"
OBJECT_ID = "tango"
SPEED_KEYS = {"filename": "filename", "q": "q_vbs2tango_true", "t": "r_Vo2To_vbs_true"}


@dataclass(frozen=True)
class _Entry:
    image_path: Path
    q: np.ndarray
    t: np.ndarray
    where: str


def read_camera(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray]:
    """``(camera_matrix (3, 3), dist_coeffs)`` from a SPEED+ ``camera.json``."""
    root = load_json(path, "SPEED+ camera file").root
    K = root.get("cameraMatrix").array((3, 3))
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise root.get("cameraMatrix").fail("fx and fy must be > 0")
    dnode = root.get("distCoeffs", [0.0, 0.0, 0.0, 0.0, 0.0])
    d = dnode.array((-1,))
    if d.size not in (4, 5, 8, 12, 14):
        raise dnode.fail(f"expected 4, 5, 8, 12 or 14 distortion coefficients, got {d.size}")
    return K, d


def read_keypoints_3d(path: str | os.PathLike[str]) -> np.ndarray:
    """``(K, 3)`` keypoints from ``{"keypoints_3d": [[x, y, z], ...]}``."""
    node = load_json(path, "3D keypoints file").root.get("keypoints_3d")
    kp = node.array((-1, 3))
    if len(kp) < 4:
        raise node.fail(f"PnP needs at least 4 keypoints, got {len(kp)}")
    return kp


def split_json(root: Path, split: str) -> Path:
    """The label file of ``split``: ``ROOT/SPLIT.json`` or ``ROOT/synthetic/SPLIT.json``."""
    for cand in (root / f"{split}.json", root / "synthetic" / f"{split}.json"):
        if cand.is_file():
            return cand
    raise ArchtoolsError(
        f"no {split}.json (looked in {root} and {root / 'synthetic'})", where=str(root)
    )


class SpeedPlusDataset(SampleSequence):
    """Images of a SPEED+ split with their poses (layout in the module docstring).

    Args:
        root: the SPEED+ folder (holding ``camera.json``).
        height: network input height.
        width: network input width.
        split: which JSON (``"validation"``, ``"train"``, ``"lightbox/test"``, ...).
        keypoints_3d: ``(K, 3)`` body-frame keypoints; None reads ``ROOT/keypoints3d.json``.
        crop: crop around the projected keypoints instead of resizing the whole image.
        crop_scale: crop box size relative to the keypoints' box.
        limit: keep only the first ``limit`` images.

    Raises:
        ArchtoolsError: missing or malformed files, naming the file and the JSON path.
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        height: int,
        width: int,
        split: str = "validation",
        keypoints_3d: np.ndarray | None = None,
        crop: bool = False,
        crop_scale: float = 1.25,
        limit: int | None = None,
    ) -> None:
        self.root = Path(root)
        self.height, self.width = check_resolution(height, width)
        self.crop, self.crop_scale = crop, float(crop_scale)
        if not self.root.is_dir():
            raise ArchtoolsError("SPEED+ data folder not found", where=str(self.root))
        self.camera_matrix, self.dist_coeffs = read_camera(self.root / CAMERA_NAME)
        if keypoints_3d is None:
            kp3 = read_keypoints_3d(self.root / KEYPOINTS_NAME)
        else:
            kp3 = np.asarray(keypoints_3d, dtype=np.float64)
            if kp3.ndim != 2 or kp3.shape[1] != 3 or len(kp3) < 4 or not np.isfinite(kp3).all():
                raise ArchtoolsError(f"keypoints_3d must be finite (K >= 4, 3), got {kp3.shape}")
        self.object = ObjectModel(OBJECT_ID, kp3, kp3, model_diameter(kp3), symmetric=False)
        self.split_file = split_json(self.root, split)
        images = self.split_file.parent / "images"
        doc = load_json(self.split_file, "SPEED+ label file").root
        entries = []
        for node in doc.items()[:limit]:
            fnode = node.get(SPEED_KEYS["filename"])
            q = node.get(SPEED_KEYS["q"]).array((4,))
            if np.linalg.norm(q) == 0:
                raise node.get(SPEED_KEYS["q"]).fail("quaternion is zero")
            t = node.get(SPEED_KEYS["t"]).array((3,))
            where = f"{fnode.file}: {node.path}"
            path = images / fnode.string()
            if not path.is_file():
                raise fnode.fail(f"image file {fnode.value!r} not found in {images}")
            entries.append(_Entry(path, q / np.linalg.norm(q), t, where))
        self._entries = entries

    def __len__(self) -> int:
        return len(self._entries)

    def source(self, index: int) -> str:
        """Where image ``index`` is annotated: the label file's entry and the image file."""
        e = self._entries[index]
        return f"{e.where} ({e.image_path})"

    def _sample(self, index: int) -> Sample:
        e = self._entries[index]
        image = read_image_rgb(e.image_path, f"{e.where}.filename")
        R = quat_to_rotation(e.q)
        kp_orig = project(self.object.keypoints_3d, R, e.t, self.camera_matrix, self.dist_coeffs)
        if self.crop:
            crop = crop_around_points(kp_orig, self.height, self.width, self.crop_scale)
        else:
            crop = Crop.full(image.shape[0], image.shape[1], self.height, self.width)
        kp = crop.from_original(kp_orig)
        return Sample(
            image=crop.apply(image),
            keypoints_2d=kp,
            visibility=inside_image(kp, self.height, self.width),
            name=e.image_path.name,
            object_id=OBJECT_ID,
            R=R,
            t=e.t,
            camera_matrix=self.camera_matrix,
            dist_coeffs=self.dist_coeffs,
            model=self.object,
            crop=crop,
        )
