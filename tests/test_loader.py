"""The split loader: checked items, the uint8 cache, workers, exact restarts, bad data named."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from archtools.data.export import export_bop, export_speedplus
from archtools.data.loader import SplitItems, shard_indices
from archtools.data.options import AugmentConfig, DataConfig
from archtools.data.splits import open_splits
from archtools.data.synthetic import SyntheticDataset
from archtools.errors import ArchtoolsError
from archtools.search.config import build_search_config
from archtools.search.data import BatchOrder, CachedSplit, config_splits

H = W = 64
CPU = torch.device("cpu")


@pytest.fixture(scope="module")
def bop(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return export_bop(SyntheticDataset(10, H, W, seed=3), tmp_path_factory.mktemp("d") / "bop")


def _splits(root: Path, **data: object) -> tuple[CachedSplit, CachedSplit]:
    cfg = build_search_config(
        {"data": {"dir": str(root), "layout": "bop", **data}, "resolution": f"{H}x{W}"}
    )
    return config_splits(cfg.resolved())


def _items(root: Path, **kw: object) -> SplitItems:
    sp = open_splits(DataConfig(dir=str(root), layout="bop"), height=H, width=W, keypoints=9,
                     train_size=1, val_size=1, val_fraction=0.25, data_seed=0)  # fmt: skip
    return SplitItems(sp.train, height=H, width=W, keypoints=9, **kw)  # type: ignore[arg-type]


def test_shards_are_disjoint_and_even() -> None:
    shards = [set(shard_indices(11, r, 3)) for r in range(3)]
    assert all(len(s) == 3 for s in shards) and not (shards[0] & shards[1] | shards[1] & shards[2])
    orders = [BatchOrder(12, 2, seed=0, rank=r, world=2) for r in range(2)]
    for s in range(1, 7):  # two epochs: each rank stays in its own shard
        assert set(orders[0].indices(s)) <= set(orders[0].shard)
        assert set(orders[1].indices(s)) <= set(orders[1].shard)


def test_cache_or_disk_the_same_batches(bop: Path) -> None:
    aug = AugmentConfig()
    cached = _items(bop, augment=aug, cache_bytes=1 << 30)
    disk = _items(bop, augment=aug, cache_bytes=0)
    assert cached.report()["cached"] == len(cached) and disk.report()["cached"] == 0
    for key in [(0, None, 0), (3, 5, 0), (2, 9, 1)]:
        a, b = cached[key], disk[key]
        assert all(torch.equal(x, y) for x, y in zip(a[1:], b[1:], strict=True))


def test_workers_prefetch_the_batches_of_the_main_process_and_restart_exactly(bop: Path) -> None:
    main_train, _ = _splits(bop)
    work_train, _ = _splits(bop, num_workers=2)
    order = BatchOrder(len(main_train), 2, seed=4)
    ref = {s: main_train.batch(order.indices(s), CPU) for s in range(1, 7)}
    for s in (1, 2, 3, 5, 6, 4):  # 5 after 3: a restart, as a resume makes it; 4 after 6 too
        got = work_train.batch(order.indices(s), CPU)
        assert all(torch.equal(x, y) for x, y in zip(got, ref[s], strict=True)), s
    plain = main_train.batch([0, 1], CPU)  # a plain list: unaugmented, as validation reads
    assert not torch.equal(plain[0], ref[1][0])


def test_the_training_split_alone_is_augmented(bop: Path) -> None:
    train, val = _splits(bop)
    assert train.items.augment is not None and val.items.augment is None
    order = BatchOrder(len(train), 2, seed=0)
    a = train.batch(order.indices(1), CPU)
    b = train.batch(list(order.indices(1)), CPU)
    assert not torch.equal(a[0], b[0])
    off, _ = _splits(bop, augment={"enabled": False})
    c = off.batch(order.indices(1), CPU)
    assert torch.equal(b[0], c[0])


def _corrupt_one(root: Path) -> Path:
    img = sorted((root / "test" / "000001" / "rgb").iterdir())[2]
    img.write_bytes(b"not a png")
    return img


def test_a_corrupt_image_stops_the_run_naming_file_and_entry(tmp_path: Path) -> None:
    root = export_bop(SyntheticDataset(6, H, W, seed=1), tmp_path / "bop")
    img = _corrupt_one(root)
    with pytest.raises(ArchtoolsError) as err:
        _items(root, on_error="stop")
    msg = str(err.value)
    assert "cannot decode" in msg and img.name in msg and "scene_gt.json" in msg
    assert "$" in msg and "on_error" in msg


def test_skip_counts_and_reports_the_bad_items_and_keeps_full_batches(tmp_path: Path) -> None:
    root = export_bop(SyntheticDataset(6, H, W, seed=1), tmp_path / "bop")
    img = _corrupt_one(root)
    sp = open_splits(DataConfig(dir=str(root), layout="bop"), height=H, width=W, keypoints=9,
                     train_size=1, val_size=1, val_fraction=0.01, data_seed=0)  # fmt: skip
    items = SplitItems(sp.train, height=H, width=W, keypoints=9, on_error="skip")
    rep = items.report()
    assert len(rep["skipped"]) == 1 and img.name in rep["skipped"][0]["source"]
    bad = rep["skipped"][0]["index"]
    x = items[(bad, None, 0)]  # replaced by the next good item of the shard
    assert x[1].shape == (3, H, W)


def test_an_annotation_out_of_range_is_named(tmp_path: Path) -> None:
    root = export_bop(SyntheticDataset(4, H, W, seed=2), tmp_path / "bop")
    gt_path = root / "test" / "000001" / "scene_gt.json"
    gt = json.loads(gt_path.read_text())
    gt["1"][0]["cam_t_m2c"][2] = -abs(gt["1"][0]["cam_t_m2c"][2])  # behind the camera
    gt_path.write_text(json.dumps(gt))
    (root / "test" / "000001" / "scene_gt_info.json").unlink()  # crop from the projected model
    with pytest.raises(ArchtoolsError) as err:
        _items(root)
    msg = str(err.value)
    assert "scene_gt.json" in msg and '$["1"][0]' in msg and "behind the camera" in msg


def test_a_keypoint_outside_every_crop_is_named(tmp_path: Path) -> None:
    from archtools.data.export import export_folder
    from archtools.data.folder import FolderDataset

    root = export_folder(SyntheticDataset(3, H, W, seed=0), tmp_path / "f")
    ann = json.loads((root / "keypoints.json").read_text())
    ann["images"][1]["keypoints"][4] = [500.0, 20.0]
    (root / "keypoints.json").write_text(json.dumps(ann))
    ds = FolderDataset(root, H, W)
    with pytest.raises(ArchtoolsError) as err:
        SplitItems(ds, height=H, width=W, keypoints=9)
    msg = str(err.value)
    assert "keypoints.json: $.images[1]" in msg and "keypoint 4" in msg and "every crop" in msg


def test_speedplus_uses_its_own_validation_json_and_a_seeded_subset(tmp_path: Path) -> None:
    root = tmp_path / "sp"
    export_speedplus(SyntheticDataset(9, H, W, keypoints=11, seed=1), root, split="train")
    export_speedplus(SyntheticDataset(4, H, W, keypoints=11, seed=2), root, split="validation",
                     first_image=100)  # fmt: skip
    opts = DataConfig(dir=str(root), layout="speedplus", subset=0.34)
    kw = dict(height=H, width=W, keypoints=11, train_size=1, val_size=1, val_fraction=0.25)
    a = open_splits(opts, data_seed=0, **kw)  # type: ignore[arg-type]
    b = open_splits(opts, data_seed=0, **kw)  # type: ignore[arg-type]
    c = open_splits(opts, data_seed=1, **kw)  # type: ignore[arg-type]
    assert (len(a.train), len(a.val)) == (3, 1) and "validation" in a.val_from
    assert a.train.indices == b.train.indices
    assert a.train.indices != c.train.indices or a.val.indices != c.val.indices
    assert all(a.val.source(i).find("validation.json") >= 0 for i in range(len(a.val)))
    with pytest.raises(ArchtoolsError, match="K = 11 keypoints, the config 9"):
        open_splits(opts, data_seed=0, **{**kw, "keypoints": 9})  # type: ignore[arg-type]


def test_bop_objects_filter_and_hold_out(bop: Path) -> None:
    kw = dict(height=H, width=W, keypoints=9, train_size=1, val_size=1, val_fraction=0.3,
              data_seed=0)  # fmt: skip
    sp = open_splits(DataConfig(dir=str(bop), layout="bop", object=1), **kw)  # type: ignore[arg-type]
    assert (len(sp.train), len(sp.val)) == (7, 3) and "hold-out" in sp.val_from
    assert not set(sp.train.indices) & set(sp.val.indices)
    with pytest.raises(ArchtoolsError, match="training split holds no items"):
        open_splits(DataConfig(dir=str(bop), layout="bop", object=2), **kw)  # type: ignore[arg-type]
    s = sp.train[0]
    assert s.crop is not None and s.image.shape == (H, W, 3) and np.isfinite(s.keypoints_2d).all()


def test_run_json_data_entry_counts_the_skipped_items(tmp_path: Path) -> None:
    from archtools.search.data import data_summary
    from archtools.search.runtime import Runtime

    root = export_bop(SyntheticDataset(8, H, W, seed=1), tmp_path / "bop")
    img = _corrupt_one(root)
    train, val = _splits(root, on_error="skip")
    rt = Runtime.create("cpu", "off")
    try:
        entry = data_summary(rt, train, val)
    finally:
        rt.close()
    assert entry["skipped"] == 1
    (rank,) = entry["ranks"]
    bad = [s for k in ("train", "val") for s in rank[k]["skipped"]]
    assert img.name in bad[0]["source"] and "cannot decode" in bad[0]["error"]
    assert "hold-out" in rank["val"]["from"] and rank["train"]["from"].startswith("bop ")
