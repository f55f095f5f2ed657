"""The training recipe: one-cycle schedule, streamed scenes, held-out ranges, scores, best kept."""

from __future__ import annotations

import csv
import itertools
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from archtools.data.options import DataConfig
from archtools.data.splits import open_splits
from archtools.data.synthetic import SCENE_RANGES, SPLIT_SCENES, SyntheticDataset
from archtools.pose.evaluate import evaluate
from archtools.pose.model import heatmap_fn, load_network
from archtools.search import build_train_config, train_network
from archtools.search.data import BatchOrder, StreamOrder, batch_order, config_splits
from archtools.search.schedules import lr_at
from archtools.space import Arch, mask_from_names
from archtools.spec import ArchSpec

SIZE = 32
STEPS = 40


@pytest.mark.parametrize("total", [1, 3, 7, 50, 333])
@pytest.mark.parametrize("warmup", [0.1, 0.3, 0.5])
def test_onecycle_equals_torch_onecyclelr(total: int, warmup: float) -> None:
    p = torch.nn.Parameter(torch.zeros(1))
    opt = torch.optim.AdamW([p], lr=4e-3)
    sched = torch.optim.lr_scheduler.OneCycleLR(
        opt, max_lr=4e-3, total_steps=total, pct_start=warmup
    )
    for s in range(1, total + 1):
        assert lr_at("onecycle", 4e-3, s, total, warmup) == pytest.approx(
            opt.param_groups[0]["lr"], rel=1e-12, abs=1e-15
        )
        opt.step()
        if s < total:
            sched.step()


def test_cosine_warms_up_then_decays_and_constant_is_flat() -> None:
    lrs = [lr_at("cosine", 1.0, s, 100, 0.2) for s in range(1, 101)]
    peak = int(np.argmax(lrs))
    assert peak == 19 and lrs[peak] == 1.0
    assert all(a < b for a, b in itertools.pairwise(lrs[: peak + 1]))
    assert all(a > b for a, b in itertools.pairwise(lrs[peak:]))
    assert lrs[-1] > 0
    assert {lr_at("constant", 3e-3, s, 10) for s in range(1, 11)} == {3e-3}


def test_stream_order_never_repeats_a_scene_across_steps_and_ranks() -> None:
    seen: set[int] = set()
    for rank in range(3):
        order = StreamOrder(n=SPLIT_SCENES, batch_size=4, seed=0, rank=rank, world=3)
        for s in range(1, 51):
            got = list(order.indices(s))
            assert len(got) == 4 and not seen.intersection(got)
            seen.update(got)
    assert seen == set(range(3 * 4 * 50))  # consecutive scenes, none skipped


def test_synthetic_split_ranges_are_disjoint_and_documented() -> None:
    opts = DataConfig()
    stream = open_splits(opts, height=SIZE, width=SIZE, keypoints=9, train_size=None,
                         val_size=5, val_fraction=0.25, data_seed=3)  # fmt: skip
    fixed = open_splits(opts, height=SIZE, width=SIZE, keypoints=9, train_size=6,
                        val_size=5, val_fraction=0.25, data_seed=3)  # fmt: skip
    assert stream.streamed and not fixed.streamed
    assert len(stream.train) == SPLIT_SCENES == SCENE_RANGES["val"] - SCENE_RANGES["train"]
    val_names = {s.name for s in stream.val}
    assert val_names == {s.name for s in fixed.val}
    first = SCENE_RANGES["val"]
    assert val_names == {f"synthetic/3/{first + i}" for i in range(5)}
    test = SyntheticDataset(5, SIZE, SIZE, seed=3, first=SCENE_RANGES["test"])
    assert not val_names & {s.name for s in test}
    # the last scene a stream can reach is below the validation range
    assert stream.train[len(stream.train) - 1].name == f"synthetic/3/{first - 1}"


def test_config_splits_stream_uses_the_stream_order() -> None:
    cfg = build_train_config({"resolution": [SIZE, SIZE], "val_size": 4, "batch_size": 2})
    assert cfg.train_size is None  # the recipe streams
    train, val = config_splits(cfg)
    assert train.streamed and not val.streamed
    assert isinstance(batch_order(train, 2, 0), StreamOrder)
    assert isinstance(batch_order(val, 2, 0), BatchOrder)
    x, y, _ = train.batch(batch_order(train, 2, 0).indices(3), torch.device("cpu"))
    assert x.shape == (2, 3, SIZE, SIZE) and y.shape[:2] == (2, 9)
    assert build_train_config({"train_size": "stream"}).train_size is None
    assert build_train_config({"train_size": 12}).train_size == 12


def _tiny_spec() -> ArchSpec:
    arch = Arch(tuple([mask_from_names(["k3_e1_g3"])] * 16), 0)
    return ArchSpec.from_arch(arch, name="tiny", height=SIZE, width=SIZE, keypoints=9)


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One short run of the default recipe (streamed scenes, one-cycle, KL) at 32x32."""
    out = tmp_path_factory.mktemp("recipe") / "run"
    cfg = build_train_config(
        {"resolution": [SIZE, SIZE]},
        {"steps": STEPS, "batch_size": 8, "val_size": 24, "checkpoint_every": 10,
         "num_threads": 1, "progress": False},
    )  # fmt: skip
    train_network(_tiny_spec(), cfg, out)
    return out


def _scored_rows(run: Path) -> list[dict[str, str]]:
    with (run / "scalars.csv").open() as f:
        return [r for r in csv.DictReader(f) if r["kp_err_px"]]


def test_default_recipe_learns_against_the_untrained_network(trained: Path) -> None:
    spec = _tiny_spec()
    test = list(SyntheticDataset(24, SIZE, SIZE, first=SCENE_RANGES["test"]))
    fresh, _ = load_network(spec, None, seed=0)
    untrained = evaluate(heatmap_fn(fresh), test, kind="logits").summary()
    net, info = load_network(spec, trained / "model.pt")
    after = evaluate(heatmap_fn(net), test, kind=info["outputs"] or "logits").summary()
    assert after["keypoint_error_px"] < 0.75 * untrained["keypoint_error_px"]
    rows = _scored_rows(trained)
    assert [int(r["step"]) for r in rows] == [10, 20, 30, 40]
    losses = [float(r["loss_train"]) for r in csv.DictReader((trained / "scalars.csv").open())]
    assert np.mean(losses[-10:]) < np.mean(losses[:10])


def test_run_json_records_recipe_and_model_is_the_best_checkpoint(trained: Path) -> None:
    summary = json.loads((trained / "run.json").read_text())
    recipe = summary["recipe"]
    assert recipe["lr_schedule"] == "onecycle" and recipe["lr_peak"] == 4e-3
    assert recipe["train_scenes"] == "streamed" and recipe["scenes_seen"] == STEPS * 8
    assert recipe["fusion_init"] == "balanced"  # the default: balance_fusion_inputs
    assert len(recipe["fusion_scales"]) == 4 and all(k > 0 for k in recipe["fusion_scales"])
    lrs = [float(r["lr"]) for r in csv.DictReader((trained / "scalars.csv").open())]
    assert lrs == pytest.approx([lr_at("onecycle", 4e-3, s, STEPS) for s in range(1, STEPS + 1)])
    rows = _scored_rows(trained)
    errs = {int(r["step"]): float(r["kp_err_px"]) for r in rows}
    best = min(errs, key=lambda s: (errs[s], s))
    assert summary["best"]["step"] == best
    assert summary["best"]["kp_err_px"] == pytest.approx(errs[best], rel=1e-5)
    model = torch.load(trained / "model.pt", map_location="cpu", weights_only=True)
    assert model["step"] == best and model["kp_err_px"] == pytest.approx(errs[best], rel=1e-5)
    # the kept weights score what the log says on the validation scenes
    cfg = build_train_config({"resolution": [SIZE, SIZE], "val_size": 24})
    _, val = config_splits(cfg)
    net, _ = load_network(_tiny_spec(), trained / "model.pt")
    again = evaluate(heatmap_fn(net), list(val.items.samples), kind="logits", decode="argmax")
    assert again.summary()["keypoint_error_px"] == pytest.approx(errs[best], rel=1e-4)


def test_balanced_fusion_init_gives_each_tap_unit_std_and_leaves_bn_stats() -> None:
    from archtools.errors import ArchtoolsError
    from archtools.nn.network import Network, balance_fusion_inputs, build_network

    # three residual candidates on every layer: the identity path grows layer by layer
    names = ["k3_e1_g3", "k3_e3_g5", "k5_e3_g3"]
    arch = Arch(masks=(mask_from_names(names),) * 16, fusion=2)
    torch.manual_seed(0)
    net = build_network(arch, keypoints=9).train()
    x = torch.randn(4, 3, SIZE, SIZE)

    def tap_stds() -> list[float]:
        got: list[float] = []
        hooks = [p.register_forward_hook(lambda m, i, o: got.append(float(o.std())))
                 for p in net.fusion.proj]  # fmt: skip
        with torch.no_grad():
            net(x)
        for h in hooks:
            h.remove()
        return got

    before = tap_stds()
    assert max(before) / min(before) > 3  # what the balancing is for
    weights = [p.weight.clone() for p in net.fusion.proj]
    buffers = {k: v.clone() for k, v in net.state_dict().items() if "running" in k}
    scales = balance_fusion_inputs(net, x)
    now = net.state_dict()
    assert all(torch.equal(now[k], v) for k, v in buffers.items())  # running stats untouched
    assert scales == pytest.approx([1 / s for s in before], rel=1e-5)
    assert tap_stds() == pytest.approx([1.0] * 4, rel=1e-4)
    for p, w, k in zip(net.fusion.proj, weights, scales, strict=True):
        assert torch.allclose(p.weight, w * k)
    with pytest.raises(ArchtoolsError, match="one fusion"):
        balance_fusion_inputs(Network(None, 9, [["skip"]] * 16), x)


def test_fusion_init_default_leaves_the_initialisation(tmp_path: Path) -> None:
    over = {"steps": 1, "batch_size": 2, "val_size": 2, "checkpoint_every": 1,
            "num_threads": 1, "progress": False, "fusion_init": "default"}  # fmt: skip
    cfg = build_train_config({"resolution": [SIZE, SIZE]}, over)
    train_network(_tiny_spec(), cfg, tmp_path / "run")
    recipe = json.loads((tmp_path / "run" / "run.json").read_text())["recipe"]
    assert recipe["fusion_init"] == "default" and recipe["fusion_scales"] is None


def test_resume_keeps_the_best_weights(tmp_path: Path, trained: Path) -> None:
    """Stopped after step 20 and resumed: the same scores, the same kept weights."""
    from archtools.errors import ArchtoolsFailure
    from archtools.search.loop import Hooks

    out = tmp_path / "run"
    over = {"steps": STEPS, "batch_size": 8, "val_size": 24, "checkpoint_every": 10,
            "num_threads": 1, "progress": False}  # fmt: skip
    cfg = build_train_config({"resolution": [SIZE, SIZE]}, over)

    def stop(step: int) -> None:
        if step == 20:
            raise ArchtoolsFailure("stop here")

    with pytest.raises(ArchtoolsFailure):
        train_network(_tiny_spec(), cfg, out, hooks=Hooks(after_step=stop))
    train_network(_tiny_spec(), cfg, out, resume=True)
    assert _scored_rows(out) == _scored_rows(trained)
    a = torch.load(out / "model.pt", map_location="cpu", weights_only=True)
    b = torch.load(trained / "model.pt", map_location="cpu", weights_only=True)
    assert a["step"] == b["step"]
    for k, v in b["state_dict"].items():
        assert torch.equal(a["state_dict"][k], v), k


def test_eval_without_data_scores_scenes_of_the_test_range(trained: Path, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from archtools.cli.main import app
    from archtools.spec import save_spec

    spec = tmp_path / "spec.json"
    save_spec(_tiny_spec(), spec)
    res = CliRunner().invoke(app, ["eval", str(spec), "--weights", str(trained / "model.pt"),
                                   "--n", "5", "--records", "--format", "json"])  # fmt: skip
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    first = SCENE_RANGES["test"]
    assert [r["name"] for r in out["records"]] == [f"synthetic/0/{first + i}" for i in range(5)]
    direct = evaluate(heatmap_fn(load_network(_tiny_spec(), trained / "model.pt")[0]),
                      list(SyntheticDataset(5, SIZE, SIZE, first=first)), kind="logits")
    assert out["summary"]["keypoint_error_px"] == pytest.approx(
        direct.summary()["keypoint_error_px"]
    )
