"""The BOP reader on tiny fixture data sets (real PNGs, real PLYs) written in tmp_path."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from archtools.data.bop import BopDataset
from archtools.data.export import MM, export_bop
from archtools.data.models import write_ply_vertices
from archtools.data.synthetic import SyntheticDataset
from archtools.errors import ArchtoolsError
from archtools.geometry import project
from archtools.pose.evaluate import evaluate_keypoints

SYN = SyntheticDataset(4, 96, 128, seed=6)
SCENE = Path("test/000001")


@pytest.fixture
def bop(tmp_path: Path) -> Path:
    return export_bop(SYN, tmp_path / "bop")


def _edit(path: Path, fn: Any) -> None:
    data = json.loads(path.read_text())
    fn(data)
    path.write_text(json.dumps(data))


def test_reads_instances_poses_and_models(bop: Path) -> None:
    ds = BopDataset(bop, height=64, width=64)
    assert len(ds) == 4 and list(ds.objects) == [1]
    model = ds.objects[1]
    assert model.name == "obj_000001" and not model.symmetric
    assert model.diameter == pytest.approx(SYN.object.diameter * MM)
    assert np.allclose(model.keypoints_3d, SYN.object.keypoints_3d * MM, atol=1e-3)
    for s, ref in zip(ds, SYN, strict=True):
        assert s.image.shape == (64, 64, 3) and s.object_id == "obj_000001"
        assert np.allclose(s.R, ref.R) and np.allclose(s.t, ref.t * MM)  # type: ignore[operator]
        assert np.allclose(s.keypoints_original, ref.keypoints_2d, atol=1e-3)
        assert s.visibility.all()


def test_crop_is_around_bbox_obj(bop: Path) -> None:
    ds = BopDataset(bop, height=64, width=64, crop_scale=1.25)
    info = json.loads((bop / SCENE / "scene_gt_info.json").read_text())
    for i, s in enumerate(ds):
        x, y, w, h = info[str(i)][0]["bbox_obj"]
        c = s.crop
        assert c is not None
        centre = ((c.x0 + c.x1) / 2, (c.y0 + c.y1) / 2)
        assert centre == pytest.approx((x - 0.5 + w / 2, y - 0.5 + h / 2))
        assert c.x1 - c.x0 == pytest.approx(1.25 * max(w, h))
        # The crop shows the object: the centre keypoint's pixel matches the original image's.
        ref = SYN[i]
        xo, yo = np.round(ref.keypoints_2d[8]).astype(int)
        xc, yc = np.round(c.from_original(np.array([xo, yo], float))).astype(int)
        assert np.abs(s.image[yc, xc].astype(int) - ref.image[yo, xo].astype(int)).max() < 60


def test_without_gt_info_the_projected_model_box_is_used(tmp_path: Path) -> None:
    root = export_bop(SYN, tmp_path / "b", gt_info=False, binary_ply=False)
    ds = BopDataset(root, height=48, width=64)
    s = ds[2]
    assert s.crop is not None and s.model is not None
    px = project(s.model.model_points, s.R, s.t, s.camera_matrix)  # type: ignore[arg-type]
    assert ((s.crop.x0 + s.crop.x1) / 2) == pytest.approx((px[:, 0].min() + px[:, 0].max()) / 2)
    assert (s.crop.x1 - s.crop.x0) / (s.crop.y1 - s.crop.y0) == pytest.approx(64 / 48)
    whole = BopDataset(root, height=48, width=64, crop=False)[2]
    assert whole.crop is not None and whole.crop.x0 == -0.5 and whole.crop.x1 == 127.5


def test_ground_truth_keypoints_through_pnp(bop: Path) -> None:
    ds = BopDataset(bop, height=64, width=64)
    samples = list(ds)
    res = evaluate_keypoints(samples, [s.keypoints_original for s in samples])
    assert res.summary()["add_s_accuracy"] == 1.0
    assert set(res.per_object()) == {"obj_000001"}


def test_symmetric_objects_filters_and_more_objects(bop: Path) -> None:
    info = bop / "models" / "models_info.json"
    _edit(info, lambda d: d.update({"2": {**d["1"], "symmetries_discrete": [[1] * 16]}}))
    pts = SYN.object.model_points * MM
    write_ply_vertices(bop / "models" / "obj_000002.ply", pts, binary=False)
    _edit(bop / SCENE / "scene_gt.json", lambda d: d["1"].append({**d["1"][0], "obj_id": 2}))
    _edit(bop / SCENE / "scene_gt_info.json", lambda d: d["1"].append(d["1"][0]))
    ds = BopDataset(bop, height=64, width=64)
    assert len(ds) == 5 and ds.objects[2].symmetric and not ds.objects[1].symmetric
    assert len(BopDataset(bop, height=64, width=64, obj_ids=[2])) == 1
    assert len(BopDataset(bop, height=64, width=64, scenes=["000002"])) == 0
    assert len(BopDataset(bop, height=64, width=64, limit=2)) == 2


@pytest.mark.parametrize(
    ("target", "edit", "match"),
    [
        ("scene_gt.json", lambda d: d["0"][0].update(cam_R_m2c=[1.0] * 8),
         r'scene_gt.json: \$\["0"\]\[0\].cam_R_m2c: expected an array of shape 3x3, got 8'),
        ("scene_gt.json", lambda d: d["2"][0].pop("obj_id"),
         r"""scene_gt.json: \$\["2"\]\[0\]: missing key 'obj_id'"""),
        ("scene_gt.json", lambda d: d.update(x=[]), r"""image id 'x' is not an integer"""),
        ("scene_camera.json", lambda d: d.pop("3"),
         r"""scene_camera.json: \$: missing key '3'"""),
        ("scene_camera.json", lambda d: d["1"].update(cam_K="K"),
         r"""scene_camera.json: \$\["1"\].cam_K: expected numbers"""),
        ("scene_gt_info.json", lambda d: d["0"][0].pop("bbox_obj"),
         r"""scene_gt_info.json: \$\["0"\]\[0\]: missing key 'bbox_obj'"""),
        ("../../models/models_info.json", lambda d: d["1"].pop("diameter"),
         r"""models_info.json: \$\["1"\]: missing key 'diameter'"""),
    ],
)
def test_malformed_annotations_name_file_and_path(
    bop: Path, target: str, edit: Any, match: str
) -> None:
    _edit(bop / SCENE / target, edit)
    with pytest.raises(ArchtoolsError, match=match):
        BopDataset(bop, height=64, width=64)


def test_missing_files_are_named(bop: Path, tmp_path: Path) -> None:
    (bop / "models" / "obj_000001.ply").unlink()
    with pytest.raises(ArchtoolsError, match=r"obj_000001\.ply: model file not found"):
        BopDataset(bop, height=64, width=64)
    (bop / SCENE / "rgb" / "000002.png").unlink()
    with pytest.raises(ArchtoolsError, match=r'scene_gt.json: \$\["2"\]: no image rgb/000002.png'):
        BopDataset(bop, height=64, width=64)
    (bop / SCENE / "scene_camera.json").unlink()
    with pytest.raises(ArchtoolsError, match=r"scene_camera\.json: annotation file not found"):
        BopDataset(bop, height=64, width=64)
    with pytest.raises(ArchtoolsError, match="split folder 'train' not found"):
        BopDataset(bop, height=64, width=64, split="train")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ArchtoolsError, match="no split folder"):
        BopDataset(tmp_path / "empty", height=64, width=64)
