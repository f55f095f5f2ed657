"""Write a synthetic data set in the BOP, SPEED+ or folder layout (real PNGs, a real PLY).

Handy to try ``archtools eval`` on every layout without downloading LINEMOD or SPEED+, and to
test the readers against files they did not write themselves. BOP: one object (``obj_id`` 1),
one scene ``000001`` in ``SPLIT/``; units mm as BOP uses (the synthetic set is in metres); the
PLY holds the model points as vertices (the first 8 are the hexahedron's corners, with its 12
triangles as faces), so ADD reads the same points back. SPEED+: ``camera.json``,
``synthetic/SPLIT.json`` with scalar-first quaternions, ``synthetic/images/``, and the 3D
keypoints in ``keypoints3d.json``. Folder: ``keypoints.json`` and the images.

Example:
    >>> import tempfile
    >>> from archtools.data.synthetic import SyntheticDataset
    >>> from archtools.data.bop import BopDataset
    >>> ds = SyntheticDataset(n=2, height=64, width=64, seed=0)
    >>> root = export_bop(ds, tempfile.mkdtemp())
    >>> bop = BopDataset(root, height=64, width=64)
    >>> len(bop), bop[0].object_id
    (2, 'obj_000001')
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from archtools.data.bop import BOP_FILES, object_name
from archtools.data.folder import ANNOTATION_NAME
from archtools.data.models import write_ply_vertices
from archtools.data.sample import Sample
from archtools.data.speedplus import CAMERA_NAME, KEYPOINTS_NAME, SPEED_KEYS
from archtools.data.synthetic import SyntheticDataset, make_object
from archtools.errors import ArchtoolsError
from archtools.geometry import project, rotation_to_quat
from archtools.io import atomic_write_text

MM = 1000.0
"""BOP stores millimetres; the synthetic data set is in metres."""


def _write_json(path: Path, data: Any) -> None:
    atomic_write_text(path, json.dumps(data, indent=1) + "\n")


def _write_png(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), np.ascontiguousarray(rgb[:, :, ::-1])):
        raise ArchtoolsError("cannot write image", where=str(path))


def _pose_samples(dataset: SyntheticDataset) -> list[Sample]:
    samples = list(dataset)
    if not samples:
        raise ArchtoolsError("nothing to export: the data set is empty")
    return samples


def export_bop(
    dataset: SyntheticDataset,
    root: str | os.PathLike[str],
    split: str = "test",
    binary_ply: bool = True,
    gt_info: bool = True,
) -> Path:
    """Write ``dataset`` in the BOP layout under ``root``; returns ``root``."""
    out = Path(root)
    samples = _pose_samples(dataset)
    cfg = dataset.config
    shape, model = make_object(cfg.seed, cfg.keypoints)
    pts = model.model_points * MM
    models = out / "models"
    write_ply_vertices(models / f"{object_name(1)}.ply", pts, shape.triangles, binary=binary_ply)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    info = {
        "diameter": model.diameter * MM,
        **{f"min_{a}": float(lo[i]) for i, a in enumerate("xyz")},
        **{f"size_{a}": float(hi[i] - lo[i]) for i, a in enumerate("xyz")},
    }
    _write_json(models / BOP_FILES["models_info"], {"1": info})
    scene = out / split / "000001"
    gt, cams, infos = {}, {}, {}
    for i, s in enumerate(samples):
        assert s.R is not None and s.t is not None and s.camera_matrix is not None
        _write_png(scene / "rgb" / f"{i:06d}.png", s.image)
        gt[str(i)] = [
            {"cam_R_m2c": s.R.ravel().tolist(), "cam_t_m2c": (s.t * MM).tolist(), "obj_id": 1}
        ]
        cams[str(i)] = {"cam_K": s.camera_matrix.ravel().tolist(), "depth_scale": 1.0}
        px = project(shape.vertices, s.R, s.t, s.camera_matrix)
        x0, y0 = np.floor(px.min(axis=0) + 0.5)
        x1, y1 = np.floor(px.max(axis=0) + 0.5)
        infos[str(i)] = [{"bbox_obj": [int(x0), int(y0), int(x1 - x0 + 1), int(y1 - y0 + 1)]}]
    _write_json(scene / BOP_FILES["gt"], gt)
    _write_json(scene / BOP_FILES["camera"], cams)
    if gt_info:
        _write_json(scene / BOP_FILES["gt_info"], infos)
    return out


def export_speedplus(
    dataset: SyntheticDataset,
    root: str | os.PathLike[str],
    split: str = "validation",
    dist_coeffs: np.ndarray | None = None,
    first_image: int = 1,
) -> Path:
    """Write ``dataset`` in the SPEED+ layout under ``root``; returns ``root``.

    Images are named ``img{first_image:06d}.png`` on (export a second split with a later
    ``first_image``: SPEED+ keeps every split's images in one ``images/`` folder).

    With ``dist_coeffs`` the camera file carries them; the images are the undistorted renders
    either way (a reader test then sees the distortion only in the keypoints).
    """
    out = Path(root)
    samples = _pose_samples(dataset)
    dist = np.zeros(5) if dist_coeffs is None else np.asarray(dist_coeffs, dtype=np.float64)
    _write_json(
        out / CAMERA_NAME,
        {
            "Nu": dataset.config.width,
            "Nv": dataset.config.height,
            "cameraMatrix": dataset.camera_matrix.tolist(),
            "distCoeffs": dist.ravel().tolist(),
        },
    )
    _write_json(out / KEYPOINTS_NAME, {"keypoints_3d": dataset.object.keypoints_3d.tolist()})
    labels = []
    for i, s in enumerate(samples):
        assert s.R is not None and s.t is not None
        name = f"img{i + first_image:06d}.png"
        _write_png(out / "synthetic" / "images" / name, s.image)
        labels.append(
            {
                SPEED_KEYS["filename"]: name,
                SPEED_KEYS["q"]: rotation_to_quat(s.R).tolist(),
                SPEED_KEYS["t"]: s.t.tolist(),
            }
        )
    _write_json(out / "synthetic" / f"{split}.json", labels)
    return out


def export_folder(dataset: SyntheticDataset, root: str | os.PathLike[str]) -> Path:
    """Write ``dataset`` as a keypoint folder (images + ``keypoints.json``); returns ``root``."""
    out = Path(root)
    entries = []
    for i, s in enumerate(_pose_samples(dataset)):
        name = f"{i:06d}.png"
        _write_png(out / name, s.image)
        entries.append(
            {
                "file": name,
                "keypoints": s.keypoints_2d.tolist(),
                "visibility": s.visibility.astype(int).tolist(),
            }
        )
    _write_json(out / ANNOTATION_NAME, {"keypoints": dataset.config.keypoints, "images": entries})
    return out
