"""FLOPs dialects: how each popular counter counts the ops of this network, as rules.

A :class:`Convention` is a named dialect: a rule per op kind (a pure function of an
:class:`~archtools.flops.ops.Op` and the mode, eval or training), the text of each rule, the
tool and version it reproduces, which mode the tool counts, and the tool's known bugs with
their upstream references. Every rule was measured on single-op modules and is proven equal
to the tool, to the integer, on this project's own network by ``tests/test_dialects*.py``
(through :func:`archtools.verify.tool_count`). Notation (batch 1): M multiply-adds of a conv,
B its bias outputs, E elements of a batch-norm input, S elements of an activation, Pin
elements of a pooling input, Uout upsampling output elements.

Example:
    >>> from archtools.flops.ops import batchnorm2d, conv2d
    >>> c = conv2d("c", 4, 8, 1, (2, 2), bias=True)
    >>> [DIALECTS[n].flops(c) for n in ("fvcore", "torch", "ptflops-aten", "deepspeed")]
    [128, 256, 160, 288]
    >>> bn = batchnorm2d("b", 8, (2, 2))
    >>> DIALECTS["fvcore"].flops(bn), DIALECTS["fvcore"].flops(bn, training=True)
    (64, 160)
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

from archtools.flops.ops import Op, OpKind

Rule = Callable[[Op, bool], int]
"""``rule(op, training) -> FLOPs``."""


@dataclass(frozen=True)
class KnownBug:
    """A known defect of a tool that this network meets, with its upstream references."""

    text: str
    refs: tuple[str, ...] = ()


@dataclass(frozen=True)
class Convention:
    """A named FLOPs dialect: a rule per op kind (kinds without a rule count 0).

    Attributes:
        name: the dialect's name (``--convention NAME``).
        description: one line.
        rules: op kind -> rule.
        rule_text: op kind -> the rule in words (kinds without a rule: counted 0).
        tool: the tool it reproduces (package and entry point).
        version: the tool version the rules were proven against.
        mode: ``both`` (honours eval and training mode), ``eval`` (always counts eval mode)
            or ``train`` (counts a training step, forward and backward).
        bugs: known defects of the tool that this network meets.
        alias_of: for an alias (an old name), the name it stands for.
    """

    name: str
    description: str
    rules: Mapping[OpKind, Rule]
    rule_text: Mapping[OpKind, str] = field(default_factory=dict)
    tool: str = ""
    version: str = ""
    mode: str = "both"
    bugs: tuple[KnownBug, ...] = ()
    alias_of: str | None = None

    def flops(self, op: Op, training: bool = False) -> int:
        """FLOPs of one op under this convention (``training``: count training mode)."""
        rule = self.rules.get(op.kind)
        return 0 if rule is None else rule(op, training and self.mode == "both")

    def counts(self, kind: OpKind) -> bool:
        """True when ops of ``kind`` can contribute FLOPs under this convention."""
        return kind in self.rules

    def rule_of(self, kind: OpKind) -> str:
        """The rule for ``kind`` in words (``0`` when the kind is not counted)."""
        return self.rule_text.get(kind, "0") if self.counts(kind) else "0"


def _bn(eval_affine: int, eval_plain: int, train_affine: int, train_plain: int) -> Rule:
    def rule(op: Op, training: bool) -> int:
        if training:
            return (train_affine if op.affine else train_plain) * op.elems
        return (eval_affine if op.affine else eval_plain) * op.elems

    return rule


def _silu(op: Op, training: bool) -> int:
    return op.elems if op.act == "silu" else 0


def _elems(op: Op, training: bool) -> int:
    return op.elems


def _m(k: int) -> Rule:
    return lambda op, training: k * op.macs


def _m_b(k: int) -> Rule:
    return lambda op, training: k * op.macs + op.bias_outputs


def _torch_train(groups_overcount: bool) -> Rule:
    def rule(op: Op, training: bool) -> int:
        grad_input = 2 * op.macs if op.input_grad else 0
        grad_weight = 2 * op.macs * (op.groups if groups_overcount else 1)
        return 2 * op.macs + grad_input + grad_weight

    return rule


def _ds_upsample(op: Op, training: bool) -> int:
    return op.out_hw[0] * op.out_hw[1] if op.sized else op.elems


def _cf_upsample(op: Op, training: bool) -> int:
    return op.out_hw[0] * op.out_hw[1] if op.sized else op.in_elems


K = OpKind
BN_EVAL_TEXT = "2E with affine, E without"
DS_UPSAMPLE_BUG = KnownBug(
    "F.interpolate with size= is counted as the output's spatial size Ho*Wo only (batch and "
    "channels dropped); this network resizes with size=",
    ("deepspeedai/DeepSpeed#8394",),
)

FVCORE = Convention(
    "fvcore",
    "fvcore FlopCountAnalysis default handles: 1 per multiply-add, bias not counted",
    {
        K.conv: _m(1),
        K.linear: _m(1),
        K.batchnorm: _bn(2, 1, 5, 4),
        K.adaptive_avg_pool: _elems,
        K.upsample_bilinear: lambda op, training: 4 * op.elems,
    },
    {
        K.conv: "M",
        K.linear: "M",
        K.batchnorm: BN_EVAL_TEXT + " (training: 5E, 4E)",
        K.adaptive_avg_pool: "Pin",
        K.upsample_bilinear: "4 Uout",
    },
    tool="fvcore.nn.FlopCountAnalysis",
    version="fvcore 0.1.5.post20221221",
    mode="both",
)

TORCH = Convention(
    "torch",
    "torch.utils.flop_counter.FlopCounterMode, forward: 2 per multiply-add, conv and linear only",
    {K.conv: _m(2), K.linear: _m(2)},
    {K.conv: "2M (bias excluded)", K.linear: "2M (bias excluded)"},
    tool="torch.utils.flop_counter.FlopCounterMode",
    version="torch 2.13.0",
    mode="both",
)

GROUPED_BACKWARD_BUG = KnownBug(
    "convolution_backward counts grad_weight of a grouped conv groups times (2M*groups instead "
    "of 2M); every depthwise conv of this network is hit",
    ("pytorch/pytorch#183405",),
)

TORCH_TRAIN = Convention(
    "torch-train",
    "FlopCounterMode over forward + backward, the tool's figure (grouped convs overcounted)",
    {K.conv: _torch_train(True)},
    {K.conv: "2M forward + 2M grad_input (input requires grad) + 2M*groups grad_weight"},
    tool="torch.utils.flop_counter.FlopCounterMode (forward + backward)",
    version="torch 2.13.0",
    mode="train",
    bugs=(GROUPED_BACKWARD_BUG,),
)

TORCH_TRAIN_CORRECTED = Convention(
    "torch-train-corrected",
    "torch-train with grad_weight of grouped convs counted once (2M), what the backward costs",
    {K.conv: _torch_train(False)},
    {K.conv: "2M forward + 2M grad_input (input requires grad) + 2M grad_weight"},
    tool="torch.utils.flop_counter.FlopCounterMode (forward + backward), corrected",
    version="torch 2.13.0",
    mode="train",
)

THOP = Convention(
    "thop",
    "thop.profile (thop 0.1.1, ultralytics-thop 2.x): M, batch norm counted twice over",
    {K.conv: _m(1), K.linear: _m(1), K.batchnorm: _bn(4, 2, 4, 2)},
    {
        K.conv: "M (bias ignored)",
        K.linear: "M",
        K.batchnorm: "4E with affine, 2E without",
    },
    tool="thop.profile",
    version="ultralytics-thop 2.2.3; thop 0.1.1.post2209072238",
    mode="eval",
    bugs=(
        KnownBug(
            "batch norm is counted 2E then doubled (4E with affine, 2E without)",
            ("Lyken17/pytorch-OpCounter#196", "Lyken17/pytorch-OpCounter#226"),
        ),
        KnownBug(
            "nn.SiLU and nn.Sigmoid modules, F.adaptive_avg_pool2d and F.interpolate (the forms "
            "this network uses) count 0"
        ),
    ),
)

PTFLOPS_PYTORCH = Convention(
    "ptflops-pytorch",
    "ptflops get_model_complexity_info, pytorch backend: module hooks + functional patches",
    {
        K.conv: _m_b(1),
        K.linear: _m_b(1),
        K.batchnorm: _bn(2, 1, 2, 1),
        K.activation: _silu,
        K.adaptive_avg_pool: _elems,
        K.upsample_bilinear: _elems,
    },
    {
        K.conv: "M + B",
        K.linear: "M + B",
        K.batchnorm: BN_EVAL_TEXT,
        K.activation: "S for SiLU (nn.SiLU calls the patched F.silu), 0 for sigmoid",
        K.adaptive_avg_pool: "Pin (functional patch)",
        K.upsample_bilinear: "Uout (functional patch)",
    },
    tool="ptflops.get_model_complexity_info(backend='pytorch')",
    version="ptflops 0.7.5",
    mode="eval",
    bugs=(
        KnownBug(
            "interpolate with a scalar scale_factor raised an overflow error (not met here: "
            "this network passes size=)",
            ("sovrasov/flops-counter.pytorch#144",),
        ),
    ),
)

PTFLOPS_NOFUNC = Convention(
    "ptflops-pytorch-nofunc",
    "ptflops pytorch backend with count_functional=False: module hooks only",
    {K.conv: _m_b(1), K.linear: _m_b(1), K.batchnorm: _bn(2, 1, 2, 1)},
    {K.conv: "M + B", K.linear: "M + B", K.batchnorm: BN_EVAL_TEXT},
    tool="ptflops.get_model_complexity_info(backend='pytorch', count_functional=False)",
    version="ptflops 0.7.5",
    mode="eval",
)

PTFLOPS_ATEN = Convention(
    "ptflops-aten",
    "ptflops aten backend: convolutions and matrix products, with bias outputs",
    {K.conv: _m_b(1), K.linear: _m_b(1)},
    {K.conv: "M + B", K.linear: "M + B"},
    tool="ptflops.get_model_complexity_info(backend='aten')",
    version="ptflops 0.7.5",
    mode="eval",
)

DEEPSPEED = Convention(
    "deepspeed",
    "DeepSpeed flops profiler: 2 per multiply-add plus bias, norms, SiLU, pooling, resizes",
    {
        K.conv: _m_b(2),
        K.linear: _m(2),
        K.batchnorm: _bn(2, 1, 5, 4),
        K.activation: _silu,
        K.adaptive_avg_pool: _elems,
        K.upsample_bilinear: _ds_upsample,
    },
    {
        K.conv: "2M + B",
        K.linear: "2M (bias ignored)",
        K.batchnorm: BN_EVAL_TEXT + " (training: 5E, 4E)",
        K.activation: "S for SiLU, 0 for sigmoid",
        K.adaptive_avg_pool: "Pin",
        K.upsample_bilinear: "Ho*Wo with size= (bug), Uout with scale_factor=",
    },
    tool="deepspeed.profiling.flops_profiler (get_model_profile; FlopsProfiler in training)",
    version="deepspeed 0.20.3",
    mode="both",
    bugs=(DS_UPSAMPLE_BUG,),
)

CALFLOPS = Convention(
    "calflops",
    "calflops calculate_flops: the DeepSpeed profiler's rules, always in eval mode",
    {
        K.conv: _m_b(2),
        K.batchnorm: _bn(2, 1, 2, 1),
        K.activation: _silu,
        K.adaptive_avg_pool: _elems,
        K.upsample_bilinear: _cf_upsample,
    },
    {
        K.conv: "2M + B",
        K.batchnorm: BN_EVAL_TEXT,
        K.activation: "S for SiLU, 0 for sigmoid",
        K.adaptive_avg_pool: "Pin",
        K.upsample_bilinear: "Ho*Wo with size= (bug), the input's elements with scale_factor=",
    },
    tool="calflops.calculate_flops",
    version="calflops 0.3.2",
    mode="eval",
    bugs=(
        KnownBug(DS_UPSAMPLE_BUG.text, DS_UPSAMPLE_BUG.refs),
        KnownBug(
            "interpolate with scale_factor= counts the input's elements (DeepSpeed's old rule, "
            "fixed there)",
            ("deepspeedai/DeepSpeed#4498", "deepspeedai/DeepSpeed#4500"),
        ),
        KnownBug("the package's __init__ imports transformers, huggingface_hub and accelerate"),
    ),
)

TORCHINFO = Convention(
    "torchinfo",
    "torchinfo summary's Mult-Adds: conv M + B, batch norm per channel, nothing else",
    {
        K.conv: _m_b(1),
        K.batchnorm: lambda op, training: 2 * op.channels if op.affine else 0,
    },
    {K.conv: "M + B", K.batchnorm: "2C with affine (per channel, not per element), 0 without"},
    tool="torchinfo.summary(...).total_mult_adds",
    version="torchinfo 1.8.0",
    mode="both",
    bugs=(
        KnownBug(
            "operations that are not modules (tensor *, +, torch.mean) are not counted",
            ("TylerYep/torchinfo#126",),
        ),
    ),
)

MACS = Convention(
    "macs",
    "multiply-adds of convolutions and linear layers only (DeepSpeed's MACs figure)",
    {K.conv: _m(1), K.linear: _m(1)},
    {K.conv: "M", K.linear: "M"},
    tool="deepspeed get_model_profile's MACs",
    version="deepspeed 0.20.3",
    mode="eval",
)

DIALECTS: dict[str, Convention] = {
    c.name: c
    for c in (
        FVCORE,
        TORCH,
        TORCH_TRAIN,
        TORCH_TRAIN_CORRECTED,
        THOP,
        PTFLOPS_PYTORCH,
        PTFLOPS_NOFUNC,
        PTFLOPS_ATEN,
        DEEPSPEED,
        CALFLOPS,
        TORCHINFO,
        MACS,
    )
}
"""Every dialect by name, in the order reports list them."""

ALIASES: dict[str, str] = {"fma2": "torch"}
"""Old names still accepted (``fma2`` was ``torch``'s name before the dialects)."""
