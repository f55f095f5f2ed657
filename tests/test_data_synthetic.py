"""The synthetic data set: reproducible from (seed, index), consistent geometry, descriptor."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from archtools.data.heatmaps import gaussian_heatmaps
from archtools.data.models import model_diameter
from archtools.data.synthetic import (
    DESCRIPTOR_NAME,
    SyntheticDataset,
    make_object,
    read_descriptor,
    render_sample,
    write_descriptor,
)
from archtools.errors import ArchtoolsError
from archtools.geometry import project, rotation_angle
from archtools.space import propagate

H, W = 64, 80


def test_same_seed_and_index_give_the_same_scene() -> None:
    a, b = SyntheticDataset(5, H, W, seed=7), SyntheticDataset(5, H, W, seed=7)
    for i in (0, 4):
        sa, sb = a[i], b[i]
        assert np.array_equal(sa.image, sb.image)
        assert np.array_equal(sa.R, sb.R) and np.array_equal(sa.t, sb.t)
    same = render_sample(7, 3, H, W)
    assert np.array_equal(same.image, a[3].image)
    assert np.array_equal(same.keypoints_2d, a[3].keypoints_2d)
    assert not np.array_equal(a[0].image, a[1].image)
    other = SyntheticDataset(5, H, W, seed=8)
    assert not np.allclose(other.object.model_points, a.object.model_points)


def test_sample_contents_are_consistent() -> None:
    ds = SyntheticDataset(12, H, W, seed=1)
    K = ds.camera_matrix
    assert K[0, 2] == (W - 1) / 2 and K[1, 2] == (H - 1) / 2
    for s in ds:
        assert s.image.shape == (H, W, 3) and s.image.dtype == np.uint8
        assert s.keypoints_2d.shape == (9, 2) and s.visibility.all()
        assert s.R is not None and s.t is not None and s.model is not None
        assert np.allclose(s.R @ s.R.T, np.eye(3)) and np.isclose(np.linalg.det(s.R), 1.0)
        assert s.t[2] > 0
        assert np.allclose(project(s.model.keypoints_3d, s.R, s.t, K), s.keypoints_2d)
        assert s.crop is None and s.has_pose
    m = ds.object
    assert m.model_points.shape == (500, 3) and not m.symmetric
    assert m.diameter == pytest.approx(model_diameter(m.model_points))
    assert np.allclose(m.keypoints_3d[8], (m.model_points.min(0) + m.model_points.max(0)) / 2)


def test_poses_and_images_vary() -> None:
    ds = SyntheticDataset(20, H, W, seed=2)
    Rs = [s.R for s in ds]
    angles = [rotation_angle(a, b) for a in Rs for b in Rs]  # type: ignore[arg-type]
    assert max(angles) > np.pi / 2
    means = np.array([s.image.reshape(-1, 3).mean(0) for s in ds])
    assert means.std(axis=0).min() > 5  # backgrounds and lighting differ


def test_the_object_is_drawn_where_the_pose_puts_it() -> None:
    """At the projected centroid of the largest visible triangle, the pixel has that face's
    colour (up to shading: same direction in RGB space)."""
    ds = SyntheticDataset(10, 128, 128, seed=3)
    shape, _ = make_object(3, 9)
    for s in ds:
        assert s.R is not None and s.t is not None
        px = project(shape.vertices, s.R, s.t, ds.camera_matrix)
        cam = shape.vertices @ s.R.T + s.t
        best, best_area = -1, 0.0
        for i, tri in enumerate(shape.triangles):
            n = np.cross(cam[tri[1]] - cam[tri[0]], cam[tri[2]] - cam[tri[0]])
            e1, e2 = px[tri[1]] - px[tri[0]], px[tri[2]] - px[tri[0]]
            area = abs(e1[0] * e2[1] - e1[1] * e2[0]) / 2
            if n @ cam[tri].mean(axis=0) < 0 and area > best_area:
                best, best_area = i, area
        x, y = np.round(px[shape.triangles[best]].mean(axis=0)).astype(int)
        pixel = s.image[y, x].astype(float)
        face = shape.face_colors[shape.triangle_face[best]]
        cos = pixel @ face / (np.linalg.norm(pixel) * np.linalg.norm(face))
        assert cos > 0.95


def test_other_keypoint_counts_and_heatmap_size() -> None:
    ds = SyntheticDataset(2, 50, 70, keypoints=11, seed=0)
    s = ds[1]
    assert s.keypoints_2d.shape == (11, 2) and ds.object.keypoints_3d.shape == (11, 3)
    assert gaussian_heatmaps(s.keypoints_2d, 50, 70).shape == (11, *propagate(50, 70).head_hw)


def test_indexing() -> None:
    ds = SyntheticDataset(3, H, W)
    assert len(ds) == 3 and len(ds[0:2]) == 2
    assert np.array_equal(ds[-1].image, ds[2].image)
    with pytest.raises(IndexError):
        ds[3]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"n": -1}, "n must be"),
        ({"keypoints": 3}, "keypoints must be >= 4"),
        ({"height": 16}, "height 16 out of range"),
        ({"seed": 1.5}, "seed must be"),
    ],
)
def test_bad_config(kwargs: dict[str, object], match: str) -> None:
    args: dict[str, object] = {"n": 2, "height": H, "width": W, **kwargs}
    with pytest.raises(ArchtoolsError, match=match):
        SyntheticDataset(**args)  # type: ignore[arg-type]


def test_descriptor_round_trip(tmp_path: Path) -> None:
    path = write_descriptor(tmp_path, n=4, height=H, width=W, keypoints=9, seed=3)
    assert path.name == DESCRIPTOR_NAME
    assert json.loads(path.read_text())["format"] == "archtools.synthetic/1"
    cfg = read_descriptor(tmp_path)
    assert (cfg.n, cfg.height, cfg.width, cfg.keypoints, cfg.seed) == (4, H, W, 9, 3)
    ds = SyntheticDataset.from_descriptor(path)
    assert np.array_equal(ds[2].image, SyntheticDataset(4, H, W, seed=3)[2].image)


@pytest.mark.parametrize(
    ("content", "match"),
    [
        ('{"n": 2, "height": 64}', r"\$: missing key 'width'"),
        ('{"n": 2, "height": 64, "width": 64, "colour": 1}', r"\$.colour: unknown key"),
        ('{"n": "2", "height": 64, "width": 64}', r"\$.n: expected an integer"),
        ('{"n": 2, "height": 64, "width": 64, "format": "x/2"}', r"\$.format: unknown format"),
        ('{"n": 2, "height": 8, "width": 64}', "height 8 out of range"),
        ('{"n": 2,, }', r"synthetic.json:1:9: invalid JSON"),
    ],
)
def test_bad_descriptors_name_file_and_path(tmp_path: Path, content: str, match: str) -> None:
    (tmp_path / DESCRIPTOR_NAME).write_text(content)
    with pytest.raises(ArchtoolsError, match=match) as exc:
        read_descriptor(tmp_path)
    assert DESCRIPTOR_NAME in str(exc.value)


def test_missing_descriptor(tmp_path: Path) -> None:
    with pytest.raises(ArchtoolsError, match="descriptor not found"):
        read_descriptor(tmp_path)
