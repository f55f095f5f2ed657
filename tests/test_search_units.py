"""Search units: gates, schedules, objective, supernet, discretisation, config, trace, files."""

from __future__ import annotations

import itertools
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from archtools.errors import ArchtoolsError, ArchtoolsFailure
from archtools.flops import expected_flops, space_costs
from archtools.nn import build_network
from archtools.nn.gates import GATES, get_gate
from archtools.nn.supernet import Supernet
from archtools.search.checkpoint import load_checkpoint, rng_state, save_checkpoint, set_rng_state
from archtools.search.config import (
    build_search_config,
    check_resume_config,
    load_config_file,
    parse_set_options,
)
from archtools.search.data import BatchOrder
from archtools.search.discretize import discretize, supernet_spec
from archtools.search.objective import FlopsTerm, flops_penalty, heatmap_loss
from archtools.search.schedules import Schedule
from archtools.search.trace import CsvAppender, truncate_csv
from archtools.space import CANDIDATE_NAMES, FUSION_TAPS, LAYERS, Arch
from archtools.space.selection import GATE_RULES

TINY = 32
SMALL_SET = ["k3_e1_g3", "k3_e3_g5", "skip"]


# -- gates ---------------------------------------------------------------------------------
@pytest.mark.parametrize("name", sorted(GATES))
def test_gates_zero_outside_mask_and_in_range(name: str) -> None:
    gate = get_gate(name)
    alpha = torch.randn(16, 19)
    mask = torch.rand(16, 19) > 0.5
    mask[:, 0] = True
    w = gate(alpha, mask, 0.05)
    assert torch.all(w[~mask] == 0)
    assert torch.all((w >= 0) & (w <= 1))


def test_polarized_gate_formula_and_polarisation() -> None:
    gate = get_gate("polarized")
    a = torch.tensor([[0.0, 0.1, 1.0, -2.0]])
    m = torch.ones_like(a, dtype=torch.bool)
    for eps in (0.1, 1e-3):
        assert torch.allclose(gate(a, m, eps), a**2 / (a**2 + eps))
    # smaller eps: a nonzero alpha's gate moves towards 1, alpha = 0 stays closed
    assert float(gate(a, m, 1e-3)[0, 1]) > float(gate(a, m, 0.1)[0, 1])
    assert float(gate(a, m, 1e-3)[0, 0]) == 0.0


def test_softmax_gate_sums_to_one_over_held() -> None:
    m = torch.zeros(16, 19, dtype=torch.bool)
    m[:, [2, 5, 18]] = True
    w = get_gate("darts")(torch.randn(16, 19), m, 1.0)
    assert torch.allclose(w.sum(dim=1), torch.ones(16))


def test_sigmoid_gate_scale_grows_as_eps_decays() -> None:
    gate = get_gate("dnal")
    a = torch.tensor([[0.5, -0.5]])
    m = torch.ones_like(a, dtype=torch.bool)
    assert torch.allclose(gate(a, m, 0.25), torch.sigmoid(a * 4))
    soft, sharp = gate(a, m, 1.0), gate(a, m, 0.01)
    assert float(sharp[0, 0]) > float(soft[0, 0]) and float(sharp[0, 1]) < float(soft[0, 1])


@pytest.mark.parametrize("name", sorted(GATE_RULES))
@pytest.mark.parametrize("eps", [0.5, 1e-3])
def test_torch_gate_equals_numpy_reference(name: str, eps: float) -> None:
    """nn.gates' torch formula and its autograd gradient equal space.selection's numpy ones."""
    rule, gate = GATE_RULES[name], get_gate(name)
    assert (gate.name, gate.selection, gate.default_eps, gate.uses_eps) == (
        rule.name,
        rule.selection,
        rule.default_eps,
        rule.uses_eps,
    )
    gen = torch.Generator().manual_seed(3)
    alpha = torch.randn(16, 19, generator=gen, dtype=torch.float64).requires_grad_()
    mask = torch.rand(16, 19, generator=gen) > 0.4
    mask[:, 7] = True
    upstream = torch.randn(16, 19, generator=gen, dtype=torch.float64)
    w = gate(alpha, mask, eps)
    (w * upstream).sum().backward()
    a, m = alpha.detach().numpy(), mask.numpy()
    ref = rule.weights(a, m, eps)
    np.testing.assert_allclose(w.detach().numpy(), ref, rtol=1e-12, atol=1e-15)
    grad = rule.vjp(a, ref, m, eps, upstream.numpy())
    assert alpha.grad is not None
    np.testing.assert_allclose(alpha.grad.numpy(), grad, rtol=1e-9, atol=1e-12)


def test_search_config_parses_without_torch() -> None:
    """Gate and pruning defaults come from torch-free space.selection: no torch for a config."""
    code = (
        "import sys\n"
        "from archtools.search.config import build_search_config\n"
        "cfg = build_search_config({'gate': 'dnal'}, {'steps': 2}).resolved()\n"
        "assert cfg.eps_start == 1.0, cfg\n"
        "import archtools.search\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'fvcore')))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
    assert out.strip() == "[]"


def test_search_package_names_resolve() -> None:
    """Every lazily loaded name of archtools.search is the object, not a same-named submodule."""
    code = (
        "import archtools.search as s\n"
        "bad = [n for n in s.__all__ if getattr(s, n).__name__ != n]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


# -- schedules -----------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["linear", "cosine", "exponential", "logcosine"])
def test_schedules_hit_both_ends_and_are_monotone(kind: str) -> None:
    s = Schedule(0.1, 0.001, kind)  # type: ignore[arg-type]
    values = [s.at(i, 50) for i in range(1, 51)]
    assert math.isclose(values[0], 0.1) and math.isclose(values[-1], 0.001)
    assert all(b <= a + 1e-15 for a, b in itertools.pairwise(values))


def test_schedule_refuses_bad_exponential() -> None:
    with pytest.raises(ArchtoolsError, match="exponential"):
        Schedule(0.1, 0.0, "exponential")


# -- objective -----------------------------------------------------------------------------
def test_kl_is_zero_at_the_target_and_positive_elsewhere() -> None:
    target = torch.rand(2, 3, 8, 8) + 0.01
    w = torch.ones(2, 3)
    assert float(heatmap_loss(target.log(), target, w, "kl")) == pytest.approx(0.0, abs=1e-6)
    assert float(heatmap_loss(torch.zeros(2, 3, 8, 8), target, w, "kl")) > 0.01


def test_absent_keypoints_do_not_count() -> None:
    target = torch.rand(1, 2, 4, 4)
    pred = torch.randn(1, 2, 4, 4)
    both = torch.ones(1, 2)
    first = torch.tensor([[1.0, 0.0]])
    for kind in ("kl", "mse"):
        only = heatmap_loss(pred[:, :1], target[:, :1], both[:, :1], kind)
        assert torch.allclose(heatmap_loss(pred, target, first, kind), only)
    with pytest.raises(ArchtoolsError, match="task loss"):
        heatmap_loss(pred, target, both, "l1")


def test_flops_term_is_expected_flops_and_its_gradient_the_costs() -> None:
    costs = space_costs(64, 64, 9)
    term = FlopsTerm(costs)
    w = torch.rand(16, 19, dtype=torch.float64, requires_grad=True)
    p = torch.softmax(torch.randn(4, dtype=torch.float64), 0)
    got = term(w, p)
    want = expected_flops(costs, w.detach().numpy(), p.numpy()) / 1e9
    assert float(got.detach()) == pytest.approx(float(want), rel=1e-12)
    got.backward()
    assert w.grad is not None
    assert np.allclose(w.grad.numpy(), costs.candidate_flops / 1e9)


def test_flops_penalty_units() -> None:
    f = torch.tensor(3.0)
    assert float(flops_penalty(f, 2.0, 0.5)) == 0.5
    assert float(flops_penalty(f, 2.0, 0.5, "budget")) == 0.25
    assert float(flops_penalty(torch.tensor(1.0), 2.0, 0.5)) == 0.0


# -- supernet ------------------------------------------------------------------------------
def test_supernet_forward_is_the_weighted_sum_of_its_blocks() -> None:
    torch.manual_seed(0)
    sn = Supernet(5, allowed=SMALL_SET, fusions=["simple", "se"]).eval()
    with torch.no_grad():
        sn.alpha.uniform_(-1, 1)
        sn.fusion_alpha.normal_()
    x = torch.randn(2, 3, TINY, TINY)
    w = sn.candidate_weights().detach()
    p = sn.fusion_probs().detach()
    with torch.no_grad():
        got = sn(x)
        # by hand: each layer the sum over its blocks of weight * block output
        h = sn.net.stem(x)
        feats = []
        for i, layer in enumerate(sn.net.layers):
            h = sum(w[i, CANDIDATE_NAMES.index(n)] * b(h) for n, b in layer.blocks.items())
            if i in FUSION_TAPS:
                feats.append(h)
        fused = sum(
            p[k] * fu(feats) for k, fu in zip((0, 2), sn.net.fusion.options.values(), strict=True)
        )
        want = sn.net.head(fused)
    assert torch.allclose(got, want, atol=1e-5)


def test_supernet_parameters_and_masks() -> None:
    sn = Supernet(9, allowed=[SMALL_SET] * 15 + [["skip"]], gate="softmax")
    arch_ids = {id(p) for p in sn.arch_parameters()}
    weight_ids = {id(p) for p in sn.weight_parameters()}
    assert not arch_ids & weight_ids
    assert arch_ids | weight_ids == {id(p) for p in sn.parameters()}
    assert int(sn.mask.sum()) == 15 * 3 + 1 and list(sn.net.layers[15].blocks) == ["skip"]
    w = sn.candidate_weights().detach()
    assert torch.allclose(w.sum(dim=1), torch.ones(16)) and float(w[15, 18]) == 1.0
    assert float(sn.fusion_probs().detach().sum()) == pytest.approx(1.0)
    sample = sn.train().fusion_weights().detach()
    assert float(sample.sum()) == pytest.approx(1.0, abs=1e-6)
    assert not torch.equal(sample, sn.fusion_probs())  # Gumbel noise in training mode


def test_supernet_gradients_reach_alphas() -> None:
    sn = Supernet(3, allowed=["k3_e1_g3", "skip"], fusions=["simple"])
    out = sn(torch.randn(2, 3, TINY, TINY))
    out.square().mean().backward()
    assert sn.alpha.grad is not None and float(sn.alpha.grad[sn.mask].abs().sum()) > 0
    assert float(sn.alpha.grad[~sn.mask].abs().sum()) == 0.0


# -- discretisation ------------------------------------------------------------------------
def test_discretize_threshold_keeps_several_and_fills_empty_layers() -> None:
    held = np.ones((16, 19), bool)
    w = np.full((16, 19), 0.1)
    w[0, [3, 7]] = [0.5, 0.8]
    w[1, 4] = 0.3
    arch = discretize(w, np.array([0.1, 0.2, 0.6, 0.1]), held, selection="threshold")
    assert arch.layer_names(0) == (CANDIDATE_NAMES[3], CANDIDATE_NAMES[7])
    assert arch.layer_names(1) == (CANDIDATE_NAMES[4],)
    assert arch.fusion_name == "se"
    # not-held candidates are never chosen, even with the largest weight
    held[1, 4] = False
    assert discretize(w, np.ones(4), held, selection="threshold").layer_names(1) != (
        CANDIDATE_NAMES[4],
    )


def test_supernet_spec_softmax_takes_one_per_layer() -> None:
    sn = Supernet(9, allowed=SMALL_SET, gate="softmax")
    with torch.no_grad():
        sn.alpha.normal_()
    spec = supernet_spec(sn, height=64, width=64, meta={"run": "x"})
    assert all(len(lay) == 1 for lay in spec.layers)
    assert spec.meta["gate"] == "softmax" and spec.meta["run"] == "x"
    assert build_network(spec) is not None


# -- config --------------------------------------------------------------------------------
def test_config_defaults_are_resolved() -> None:
    cfg = build_search_config().resolved()
    costs = space_costs(64, 64, 9)
    assert cfg.budget_gflops == pytest.approx(0.4 * costs.supernet_flops / 1e9, rel=1e-5)
    assert (cfg.eps_start, cfg.eps_end) == GATES["polarized"].default_eps
    restricted = build_search_config({"candidates": ["skip"], "fusions": ["simple"]}).resolved()
    assert restricted.budget_gflops is not None and restricted.budget_gflops < cfg.budget_gflops  # type: ignore[operator]


@pytest.mark.parametrize(
    ("data", "match"),
    [
        ({"lr_arhc_start": 1}, "unknown config key 'lr_arhc_start'"),
        ({"batch_size": 0}, "config key 'batch_size'"),
        ({"steps": 3, "epochs": 2}, "steps or epochs"),
        ({"gate": "softmx"}, "unknown gate 'softmx'"),
        ({"candidates": ["k3_e1_g4"]}, "config key 'candidates'.*k3_e1_g4"),
        ({"fusions": ["atention"]}, "config key 'fusions'"),
        ({"eps_schedule": "sqrt"}, "config key 'eps_schedule'"),
        ({"resolution": "16x16"}, "out of range"),
        ({"resolution": "32x32", "batch_size": 1}, "batch norm"),
    ],
)
def test_bad_configs_name_the_key(data: dict[str, object], match: str) -> None:
    with pytest.raises(ArchtoolsError, match=match):
        build_search_config(data, source="c.yaml")


def test_config_file_flags_and_set(tmp_path: Path) -> None:
    p = tmp_path / "c.yaml"
    p.write_text("gate: darts\nepochs: 2\nresolution: 48x40\n")
    cfg = build_search_config(load_config_file(p), {"steps": 7, **parse_set_options(["seed=3"])})
    assert (cfg.gate, cfg.steps, cfg.epochs, cfg.height, cfg.width, cfg.seed) == (
        "softmax", 7, None, 48, 40, 3,
    )  # fmt: skip
    bad = tmp_path / "bad.yaml"
    bad.write_text("gate: [\n")
    with pytest.raises(ArchtoolsError, match=r"bad\.yaml:\d+: bad YAML"):
        load_config_file(bad)
    with pytest.raises(ArchtoolsError, match="KEY=VALUE"):
        parse_set_options(["seed"])


def test_resume_refuses_changed_keys() -> None:
    saved = build_search_config({"steps": 5}).resolved()
    check_resume_config(saved, build_search_config({"steps": 9}).resolved())
    with pytest.raises(ArchtoolsError, match="'gate' differs"):
        check_resume_config(saved, build_search_config({"steps": 5, "gate": "sigmoid"}).resolved())


# -- data order, trace, checkpoints --------------------------------------------------------
def test_batch_order_shards_ranks_and_is_stateless() -> None:
    ranks = [BatchOrder(20, 3, seed=1, rank=r, world=2) for r in range(2)]
    assert ranks[0].steps_per_epoch == 3
    for s in range(1, 4):
        a, b = (o.indices(s) for o in ranks)
        assert not set(a) & set(b)
    assert ranks[0].indices(4) != ranks[0].indices(1) or ranks[0].epoch_of(4) == 1
    with pytest.raises(ArchtoolsError, match="cannot fill"):
        BatchOrder(3, 2, seed=0, world=2)


def test_truncate_csv_drops_later_steps_and_partial_lines(tmp_path: Path) -> None:
    p = tmp_path / "g.csv"
    with CsvAppender(p, ("step", "v")) as f:
        f.write_rows([(s, s * 0.5) for s in (1, 1, 2, 2, 3)])
    with p.open("a") as fh:
        fh.write("3,1.")  # a half-written row, as a SIGKILL leaves it
    assert truncate_csv(p, 2) == 2
    assert p.read_text().splitlines() == ["step,v", "1,0.5", "1,0.5", "2,1", "2,1"]
    with pytest.raises(ArchtoolsFailure, match="before the checkpoint"):
        truncate_csv(p, 5)
    with pytest.raises(ArchtoolsFailure, match="unexpected header"):
        CsvAppender(p, ("step", "w"))


def test_checkpoint_roundtrip_with_weights_only(tmp_path: Path) -> None:
    sn = Supernet(9, allowed=["skip"], fusions=["simple"])
    opt = torch.optim.AdamW(sn.arch_parameters(), lr=0.1)
    sn.alpha.sum().backward()
    opt.step()
    torch.manual_seed(5)
    state = {
        "state_dict": sn.state_dict(),
        "opt": opt.state_dict(),
        "rng": rng_state(),
        "cfg": {"a": None},
    }
    save_checkpoint(state, tmp_path / "c.pt")
    want = torch.rand(3)
    ck = load_checkpoint(tmp_path / "c.pt")
    set_rng_state(ck["rng"])
    assert torch.equal(torch.rand(3), want)
    sn2 = Supernet(9, allowed=["skip"], fusions=["simple"])
    sn2.load_state_dict(ck["state_dict"])
    assert torch.equal(sn2.alpha, sn.alpha)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ArchtoolsError, match="cannot load checkpoint"):
        load_checkpoint(tmp_path / "junk.pt")


def test_arch_cost_agrees_with_expected_flops_of_a_discrete_spec() -> None:
    from archtools.flops import arch_cost

    arch = Arch(tuple((1 << 18) | 1 for _ in LAYERS), 1)
    w = torch.zeros(16, 19, dtype=torch.float64)
    w[:, 0] = w[:, 18] = 1.0
    p = torch.tensor([0.0, 1.0, 0.0, 0.0], dtype=torch.float64)
    got = float(FlopsTerm(space_costs(48, 48, 9))(w, p))
    assert got == pytest.approx(arch_cost(arch, 48, 48, 9).total_flops / 1e9, rel=1e-12)
