"""The SPEED+ reader on tiny fixture data sets written in tmp_path."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from archtools.data.export import export_speedplus
from archtools.data.speedplus import SpeedPlusDataset, read_camera
from archtools.data.synthetic import SyntheticDataset
from archtools.errors import ArchtoolsError
from archtools.geometry import project, quat_to_rotation
from archtools.pose.evaluate import evaluate_keypoints

SYN = SyntheticDataset(3, 64, 96, keypoints=11, seed=9)
DIST = np.array([-0.2, 0.1, 0.002, -0.001, 0.01])


@pytest.fixture
def speed(tmp_path: Path) -> Path:
    return export_speedplus(SYN, tmp_path / "speedplus", dist_coeffs=DIST)


def _labels(root: Path) -> Path:
    return root / "synthetic" / "validation.json"


def _edit(path: Path, fn: Any) -> None:
    data = json.loads(path.read_text())
    fn(data)
    path.write_text(json.dumps(data))


def test_reads_camera_poses_and_keypoints(speed: Path) -> None:
    K, d = read_camera(speed / "camera.json")
    assert np.allclose(K, SYN.camera_matrix) and np.allclose(d, DIST)
    ds = SpeedPlusDataset(speed, height=32, width=48)
    assert len(ds) == 3 and ds.object.keypoints_3d.shape == (11, 3)
    labels = json.loads(_labels(speed).read_text())
    for s, ref, lab in zip(ds, SYN, labels, strict=True):
        assert np.allclose(s.R, quat_to_rotation(np.array(lab["q_vbs2tango_true"])))
        assert np.allclose(s.R, ref.R) and np.allclose(s.t, ref.t)  # type: ignore[arg-type]
        # Keypoints are projected with the camera's distortion, then resized with the image.
        expect = project(SYN.object.keypoints_3d, ref.R, ref.t, K, DIST)  # type: ignore[arg-type]
        assert np.allclose(s.keypoints_original, expect)
        assert s.image.shape == (32, 48, 3)
        assert s.crop is not None and s.crop.scale == pytest.approx((0.5, 0.5))


def test_ground_truth_keypoints_give_a_zero_speed_score(speed: Path) -> None:
    ds = SpeedPlusDataset(speed, height=32, width=48)
    samples = list(ds)
    summ = evaluate_keypoints(samples, [s.keypoints_original for s in samples]).summary()
    assert summ["e_pose"] == 0.0 and summ["e_t_norm"] < 1e-6 and summ["failures"] == 0


def test_split_lookup_crop_and_explicit_keypoints(speed: Path, tmp_path: Path) -> None:
    (speed / "synthetic" / "validation.json").rename(speed / "synthetic" / "train.json")
    with pytest.raises(ArchtoolsError, match=r"no validation\.json"):
        SpeedPlusDataset(speed, height=32, width=48)
    ds = SpeedPlusDataset(speed, height=32, width=32, split="synthetic/train", crop=True,
                          keypoints_3d=SYN.object.keypoints_3d[:6])  # fmt: skip
    s = ds[0]
    assert s.keypoints_2d.shape == (6, 2) and s.visibility.all()
    assert s.crop is not None and s.crop.x1 - s.crop.x0 == pytest.approx(s.crop.y1 - s.crop.y0)


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda d: d[1].update(q_vbs2tango_true=[1, 0, 0]),
         r"validation.json: \$\[1\].q_vbs2tango_true: expected an array of shape 4, got 3"),
        (lambda d: d[2].pop("r_Vo2To_vbs_true"), r"\$\[2\]: missing key 'r_Vo2To_vbs_true'"),
        (lambda d: d[0].update(filename="nope.jpg"), r"\$\[0\].filename: image file 'nope.jpg'"),
        (lambda d: d[0].update(q_vbs2tango_true=[0, 0, 0, 0]),
         r"\$\[0\].q_vbs2tango_true: quaternion"),
        (lambda d: d.clear() or d.append({"a": 1}), r"\$\[0\]: missing key 'filename'"),
    ],
)
def test_malformed_labels_name_file_and_path(speed: Path, edit: Any, match: str) -> None:
    _edit(_labels(speed), edit)
    with pytest.raises(ArchtoolsError, match=match):
        SpeedPlusDataset(speed, height=32, width=48)


def test_malformed_or_missing_camera_and_keypoints(speed: Path) -> None:
    _edit(speed / "camera.json", lambda d: d.update(distCoeffs=[0.1, 0.2, 0.3]))
    with pytest.raises(ArchtoolsError, match=r"camera.json: \$.distCoeffs: expected 4, 5"):
        SpeedPlusDataset(speed, height=32, width=48)
    _edit(speed / "camera.json", lambda d: d.pop("cameraMatrix"))
    with pytest.raises(ArchtoolsError, match=r"camera.json: \$: missing key 'cameraMatrix'"):
        SpeedPlusDataset(speed, height=32, width=48)
    (speed / "camera.json").unlink()
    with pytest.raises(ArchtoolsError, match=r"camera\.json: SPEED\+ camera file not found"):
        SpeedPlusDataset(speed, height=32, width=48)


def test_missing_keypoints_file_says_where_to_put_it(speed: Path) -> None:
    (speed / "keypoints3d.json").unlink()
    with pytest.raises(ArchtoolsError, match=r"keypoints3d\.json: 3D keypoints file not found"):
        SpeedPlusDataset(speed, height=32, width=48)
