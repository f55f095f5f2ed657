"""Analytic FLOPs and params against fvcore and FlopCounterMode: the one module that imports both.

The torch modules of :mod:`archtools.nn` are the ground truth. :func:`verify_space` builds a
network whose every layer holds all 19 candidates and whose fusion holds all four, traces it
once with fvcore (eval mode, ``torch.no_grad()``, batch 1) and compares every per-candidate
figure (``by_module()``), every fusion, the stem, the head and the total with
:func:`archtools.flops.space_costs`, as exact integers; params against ``sum(p.numel())``.
:func:`verify_arch` does the same for one discrete architecture, and :func:`verify_fma2`
checks the ``fma2`` convention against ``torch.utils.flop_counter.FlopCounterMode``'s forward
count.

Example:
    >>> from archtools.space import Arch
    >>> report = verify_arch(Arch((1,) * 16, 0), 32, 32)  # the first candidate on every layer
    >>> report.ok, len(report.checks)
    (True, 35)

    (:func:`verify_space` checks every candidate at once; the tests run it at four sizes.)
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn

from archtools.flops import space_costs
from archtools.flops.tables import DEFAULT_KEYPOINTS, arch_cost
from archtools.space.arch import Arch
from archtools.space.candidates import CANDIDATE_NAMES, FUSION_NAMES
from archtools.space.macro import NUM_LAYERS


@dataclass(frozen=True)
class Check:
    """One compared figure."""

    item: str
    quantity: str
    analytic: int
    measured: int

    @property
    def ok(self) -> bool:
        """True when the two agree exactly."""
        return self.analytic == self.measured


@dataclass
class VerifyReport:
    """All checks of one verification run."""

    height: int
    width: int
    convention: str
    reference: str
    checks: list[Check] = field(default_factory=list)

    @property
    def mismatches(self) -> list[Check]:
        """Checks that disagree."""
        return [c for c in self.checks if not c.ok]

    @property
    def ok(self) -> bool:
        """True when every check agrees."""
        return not self.mismatches

    def summary(self) -> str:
        """One line: how many checks, how many mismatches."""
        return (
            f"{self.reference} at {self.height}x{self.width} ({self.convention}): "
            f"{len(self.checks)} checks, {len(self.mismatches)} mismatches"
        )


@contextmanager
def _quiet_fvcore() -> Iterator[None]:
    # fvcore logs "unsupported operator" per analysis; silence the JIT tracer chatter as well.
    logger = logging.getLogger("fvcore")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


def fvcore_by_module(model: nn.Module, height: int, width: int) -> dict[str, int]:
    """Trace ``model`` with fvcore on a (1, 3, H, W) input; FLOPs per module path ("" = total)."""
    import warnings

    from fvcore.nn import FlopCountAnalysis

    model.eval()
    x = torch.zeros(1, 3, height, width)
    with torch.no_grad(), _quiet_fvcore(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fca = FlopCountAnalysis(model, x)
        fca.unsupported_ops_warnings(False)
        fca.uncalled_modules_warnings(False)
        fca.tracer_warnings("none")
        return {k: int(v) for k, v in fca.by_module().items()}


def _params(m: nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())


def _all_candidates(keypoints: int, network: nn.Module | None) -> nn.Module:
    """``network`` (an all-candidates network built for ``keypoints``), else a new one."""
    from archtools.nn import build_all_candidates_network

    if network is None:
        return build_all_candidates_network(keypoints)
    if getattr(network, "arch", None) is not None:
        raise ValueError("network is one architecture's, not the all-candidates network")
    if getattr(network, "keypoints", keypoints) != keypoints:
        raise ValueError(f"network has {network.keypoints} keypoints, not {keypoints}")
    return network


def verify_space(
    height: int,
    width: int,
    keypoints: int = DEFAULT_KEYPOINTS,
    network: nn.Module | None = None,
) -> VerifyReport:
    """Every candidate on every layer, every fusion, stem, head, total: analytic vs fvcore.

    ``network``: the all-candidates network to trace (``build_all_candidates_network``; by
    default built here). Counting leaves a network as it was, so one can serve many checks.
    """
    costs = space_costs(height, width, keypoints, "fvcore")
    model = _all_candidates(keypoints, network)
    measured = fvcore_by_module(model, height, width)
    rep = VerifyReport(height, width, "fvcore", "fvcore")
    add = rep.checks.append
    for i in range(NUM_LAYERS):
        for j, name in enumerate(CANDIDATE_NAMES):
            path = f"layers.{i}.blocks.{name}"
            block = model.get_submodule(path)
            add(Check(path, "flops", int(costs.candidate_flops[i, j]), measured.get(path, 0)))
            add(Check(path, "params", int(costs.candidate_params[i, j]), _params(block)))
    for k, name in enumerate(FUSION_NAMES):
        path = f"fusion.options.{name}"
        add(Check(path, "flops", int(costs.fusion_flops[k]), measured.get(path, 0)))
        add(Check(path, "params", int(costs.fusion_params[k]), _params(model.get_submodule(path))))
    for part, fl, pa in (
        ("stem", costs.stem_flops, costs.stem_params),
        ("head", costs.head_flops, costs.head_params),
    ):
        add(Check(part, "flops", fl, measured.get(part, 0)))
        add(Check(part, "params", pa, _params(model.get_submodule(part))))
    add(Check("total", "flops", costs.supernet_flops, measured[""]))
    total_params = (
        int(costs.candidate_params.sum() + costs.fusion_params.sum()) + costs.fixed_params
    )
    add(Check("total", "params", total_params, _params(model)))
    return rep


def verify_arch(
    arch: Arch, height: int, width: int, keypoints: int = DEFAULT_KEYPOINTS
) -> VerifyReport:
    """One discrete architecture: per-layer, fusion and total FLOPs and params against fvcore."""
    from archtools.nn import build_network

    cost = arch_cost(arch, height, width, keypoints, "fvcore")
    model = build_network(arch, keypoints=keypoints)
    measured = fvcore_by_module(model, height, width)
    rep = VerifyReport(height, width, "fvcore", "fvcore")
    for i in range(NUM_LAYERS):
        path = f"layers.{i}"
        rep.checks.append(Check(path, "flops", cost.layer_flops(i), measured.get(path, 0)))
        rep.checks.append(
            Check(path, "params", cost.layer_params(i), _params(model.get_submodule(path)))
        )
    rep.checks.append(Check("fusion", "flops", cost.fusion_flops, measured.get("fusion", 0)))
    rep.checks.append(Check("total", "flops", cost.total_flops, measured[""]))
    rep.checks.append(Check("total", "params", cost.total_params, _params(model)))
    return rep


def flop_counter_by_module(model: nn.Module, height: int, width: int) -> dict[str, int]:
    """Forward FLOPs per module from ``torch.utils.flop_counter.FlopCounterMode``.

    Keys are module paths as in ``named_modules()`` ("" = total). FlopCounterMode's backward
    count is wrong for grouped convolutions, so only the forward pass is counted.
    """
    from torch.utils.flop_counter import FlopCounterMode

    model.eval()
    root = type(model).__name__
    with torch.no_grad(), FlopCounterMode(display=False) as fcm:
        model(torch.zeros(1, 3, height, width))
    out: dict[str, int] = {}
    for key, per_op in fcm.get_flop_counts().items():
        name = "" if key == "Global" else key
        if name.startswith(root):
            name = name[len(root) :].lstrip(".")
        out[name] = int(sum(per_op.values()))
    return out


def verify_fma2(
    height: int,
    width: int,
    keypoints: int = DEFAULT_KEYPOINTS,
    network: nn.Module | None = None,
) -> VerifyReport:
    """The ``fma2`` convention against FlopCounterMode (forward), per candidate and in total
    (``network`` as in :func:`verify_space`)."""
    costs = space_costs(height, width, keypoints, "fma2")
    model = _all_candidates(keypoints, network)
    measured = flop_counter_by_module(model, height, width)
    rep = VerifyReport(height, width, "fma2", "FlopCounterMode")
    for i in range(NUM_LAYERS):
        for j, name in enumerate(CANDIDATE_NAMES):
            path = f"layers.{i}.blocks.{name}"
            rep.checks.append(
                Check(path, "flops", int(costs.candidate_flops[i, j]), measured.get(path, 0))
            )
    for k, name in enumerate(FUSION_NAMES):
        path = f"fusion.options.{name}"
        rep.checks.append(Check(path, "flops", int(costs.fusion_flops[k]), measured.get(path, 0)))
    rep.checks.append(Check("total", "flops", costs.supernet_flops, measured[""]))
    return rep


# ---------------------------------------------------------------------------------------------
# The real counters: each dialect's tool run on a module, its count as an int (batch 1).


@contextmanager
def _silenced() -> Iterator[None]:
    """Silence the counters' printing (stdout, stderr, warnings, their loggers)."""
    import contextlib
    import io
    import warnings

    loggers = [logging.getLogger(n) for n in ("fvcore", "DeepSpeed", "deepspeed", "thop")]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.ERROR)
    sink = io.StringIO()
    try:
        with (
            contextlib.redirect_stdout(sink),
            contextlib.redirect_stderr(sink),
            warnings.catch_warnings(),
        ):
            warnings.simplefilter("ignore")
            yield
    finally:
        for lg, lv in zip(loggers, levels, strict=True):
            lg.setLevel(lv)


class _Positional(nn.Module):
    """Calls the wrapped module with its one argument positionally."""

    def __init__(self, inner: nn.Module) -> None:
        super().__init__()
        self.inner = inner

    def forward(self, inp: Any) -> Any:
        """``inner(inp)``."""
        return self.inner(inp)


class _Packed(nn.Module):
    """Calls the wrapped module with its positional arguments packed into one list."""

    def __init__(self, inner: nn.Module) -> None:
        super().__init__()
        self.inner = inner

    def forward(self, *tensors: torch.Tensor) -> Any:
        """``inner(list(tensors))``."""
        return self.inner(list(tensors))


def _import_calflops() -> Any:
    """``calflops.flops_counter`` without the package ``__init__`` (which imports transformers)."""
    import importlib
    import importlib.util
    import sys
    import types

    if "calflops.flops_counter" in sys.modules:
        return sys.modules["calflops.flops_counter"]
    spec = importlib.util.find_spec("calflops")
    if spec is None or not spec.submodule_search_locations:
        raise ModuleNotFoundError("calflops")
    if "calflops" not in sys.modules:
        pkg = types.ModuleType("calflops")
        pkg.__path__ = list(spec.submodule_search_locations)
        sys.modules["calflops"] = pkg
    return importlib.import_module("calflops.flops_counter")


_HOOK_DICTS = ("_forward_hooks", "_forward_pre_hooks", "_backward_hooks", "_backward_pre_hooks")


@contextmanager
def _hooks_restored(module: nn.Module) -> Iterator[None]:
    """Remove the module hooks a counter registered and left behind (ptflops' aten backend
    leaves one per module), so that the module can be counted again as it was."""
    before = {
        (id(m), name): set(getattr(m, name, {})) for m in module.modules() for name in _HOOK_DICTS
    }
    try:
        yield
    finally:
        for m in module.modules():
            for name in _HOOK_DICTS:
                hooks = getattr(m, name, None)
                if hooks is None:
                    continue
                for key in set(hooks) - before.get((id(m), name), set()):
                    del hooks[key]


def tool_count(tool: str, module: nn.Module, inp: Any, training: bool = False) -> int:
    """The count of ``module`` on input ``inp`` (one positional argument) by a real counter.

    Args:
        tool: ``fvcore``, ``torch``, ``torch-train``, ``thop``, ``ptflops-pytorch``,
            ``ptflops-pytorch-nofunc``, ``ptflops-aten``, ``deepspeed``, ``deepspeed-macs``,
            ``calflops``, ``torchinfo``.
        module: the module (its mode is set from ``training`` first).
        inp: its input, a tensor or a list of tensors (the fusion).
        training: run in training mode (for the tools that honour it).

    Returns:
        The tool's count as an int.
    """
    module.train(training)
    grad = torch.enable_grad() if tool == "torch-train" else torch.no_grad()
    with _silenced(), grad, _hooks_restored(module):
        if tool == "fvcore":
            from fvcore.nn import FlopCountAnalysis

            fca = FlopCountAnalysis(module, (inp,))
            fca.unsupported_ops_warnings(False)
            fca.uncalled_modules_warnings(False)
            fca.tracer_warnings("none")
            return int(fca.total())
        if tool in ("torch", "torch-train"):
            from torch.utils.flop_counter import FlopCounterMode

            with FlopCounterMode(display=False) as fcm:
                out = module(inp)
                if tool == "torch-train":
                    out.sum().backward()
            module.zero_grad(set_to_none=True)  # the module as it was (it may be counted again)
            return int(fcm.get_total_flops())
        if tool == "thop":
            import thop

            macs, _ = thop.profile(module, inputs=(inp,), verbose=False)
            module.train(training)
            return int(macs)
        if tool.startswith("ptflops"):
            from ptflops import get_model_complexity_info

            # ptflops' module hooks read their input positionally; a keyword-called wrapper
            # passes it on positionally (the wrapper itself is of no counted type)
            macs, _ = get_model_complexity_info(
                _Positional(module),
                (1,),
                print_per_layer_stat=False,
                as_strings=False,
                input_constructor=lambda _: {"inp": inp},
                backend="aten" if tool == "ptflops-aten" else "pytorch",
                backend_specific_config={"count_functional": tool != "ptflops-pytorch-nofunc"},
            )
            module.train(training)
            if macs is None:
                raise RuntimeError(f"{tool} failed on {type(module).__name__}")
            return int(macs)
        if tool in ("deepspeed", "deepspeed-macs") and training:
            # get_model_profile puts the model in eval mode; the training-time profiler does not
            from deepspeed.profiling.flops_profiler import FlopsProfiler

            prof = FlopsProfiler(module)
            prof.start_profile()
            module(inp)
            flops, macs = prof.get_total_flops(), prof.get_total_macs()
            prof.end_profile()
            return int(macs if tool == "deepspeed-macs" else flops)
        if tool in ("deepspeed", "deepspeed-macs"):
            from deepspeed.profiling.flops_profiler import get_model_profile

            flops, macs, _ = get_model_profile(
                module, args=[inp], print_profile=False, detailed=False, as_string=False
            )
            return int(macs if tool == "deepspeed-macs" else flops)
        if tool == "calflops":
            cf = _import_calflops()
            # calflops moves each positional argument to the device: a list (the fusion's
            # inputs) goes in as separate tensors that a wrapper packs back into a list
            listed = isinstance(inp, list)
            flops, _, _ = cf.calculate_flops(
                _Packed(module) if listed else module,
                args=list(inp) if listed else [inp],
                print_results=False,
                print_detailed=False,
                output_as_string=False,
            )
            module.train(training)
            return int(flops)
        if tool == "torchinfo":
            from torchinfo import summary

            st = summary(module, input_data=[inp], verbose=0, mode="train" if training else "eval")
            return int(st.total_mult_adds)
    raise ValueError(f"unknown tool {tool!r}")


_TOOL_IMPORTS: dict[str, str] = {
    "fvcore": "fvcore.nn",
    "torch": "torch.utils.flop_counter",
    "torch-train": "torch.utils.flop_counter",
    "thop": "thop",
    "ptflops-pytorch": "ptflops",
    "ptflops-pytorch-nofunc": "ptflops",
    "ptflops-aten": "ptflops",
    "deepspeed": "deepspeed.profiling.flops_profiler",
    "deepspeed-macs": "deepspeed.profiling.flops_profiler",
    "torchinfo": "torchinfo",
}


def _try_import(name: str) -> str | None:
    """None when ``name`` imports, else why not (one line)."""
    import importlib

    try:
        with _silenced():
            importlib.import_module(name)
    except ModuleNotFoundError as exc:
        top = name.split(".")[0]
        return "not installed" if exc.name == top else f"import fails: {exc}"
    except Exception as exc:  # a broken install raises anything at import
        return f"import fails: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
    return None


def tool_status(tool: str) -> tuple[bool, str]:
    """Whether the counter :func:`tool_count` runs for ``tool`` imports here, and what was found.

    calflops' package ``__init__`` imports transformers; its counter module is loaded without
    it (as :func:`tool_count` does), and the answer says so.

    Example:
        >>> tool_status("torch")
        (True, 'imports here')
    """
    if tool == "calflops":
        why = _try_import("calflops")
        if why is None:
            return True, "imports here"
        try:
            with _silenced():
                _import_calflops()
        except Exception as exc:
            return False, f"{why}; its counter module too: {type(exc).__name__}"
        why = why.removeprefix("import fails: ")
        return True, f"`import calflops` fails ({why}); calflops.flops_counter loads (used here)"
    if tool not in _TOOL_IMPORTS:
        raise ValueError(f"unknown tool {tool!r}")
    why = _try_import(_TOOL_IMPORTS[tool])
    return (True, "imports here") if why is None else (False, why)


TOOL_OF: dict[str, str] = {
    "fvcore": "fvcore",
    "torch": "torch",
    "fma2": "torch",
    "torch-train": "torch-train",
    "thop": "thop",
    "ptflops-pytorch": "ptflops-pytorch",
    "ptflops-pytorch-nofunc": "ptflops-pytorch-nofunc",
    "ptflops-aten": "ptflops-aten",
    "deepspeed": "deepspeed",
    "calflops": "calflops",
    "torchinfo": "torchinfo",
    "macs": "deepspeed-macs",
}
"""The tool run (:func:`tool_count`) that each dialect reproduces (``torch-train-corrected`` is
derived from ``torch-train``, not a tool's output)."""


def _part_inputs(model: nn.Module, paths: list[str], x: torch.Tensor) -> dict[str, Any]:
    """The input each part receives in one forward pass of ``model`` (detached copies)."""
    seen: dict[str, Any] = {}
    hooks = []
    for p in paths:

        def pre(mod: nn.Module, args: tuple[Any, ...], p: str = p) -> None:
            a = args[0]
            seen[p] = [t.detach().clone() for t in a] if isinstance(a, list) else a.detach().clone()

        hooks.append(model.get_submodule(p).register_forward_pre_hook(pre))
    model.eval()
    with torch.no_grad():
        model(x)
    for h in hooks:
        h.remove()
    return seen


def _needs_grad(inp: Any) -> Any:
    if isinstance(inp, list):
        return [t.requires_grad_(True) for t in inp]
    return inp.requires_grad_(True)


def verify_dialect(
    dialect: str,
    height: int,
    width: int,
    keypoints: int = DEFAULT_KEYPOINTS,
    training: bool = False,
    layers: Sequence[int] | None = None,
    network: nn.Module | None = None,
) -> VerifyReport:
    """Every candidate on every layer, every fusion, the stem and the head: dialect vs its tool.

    Builds the network holding every candidate and fusion, records the input each part gets,
    runs the dialect's tool (:data:`TOOL_OF`) on each part with that input (batch 1) and
    compares with the analytic table of the dialect, as integers (``layers``: only the
    candidates of these layers). A part's input requires
    grad in ``torch-train`` except the stem's (the image). calflops cannot profile a module
    without parameters (an identity ``skip``); those count 0 without a run. ``network``: the
    all-candidates network to count (by default built here; see :func:`verify_space`).
    """
    tool = TOOL_OF[dialect]
    costs = space_costs(height, width, keypoints, dialect, training)
    model = _all_candidates(keypoints, network)
    parts: list[tuple[str, int]] = [("stem", costs.stem_flops), ("head", costs.head_flops)]
    for i in range(NUM_LAYERS) if layers is None else layers:
        for j, name in enumerate(CANDIDATE_NAMES):
            parts.append((f"layers.{i}.blocks.{name}", int(costs.candidate_flops[i, j])))
    for k, name in enumerate(FUSION_NAMES):
        parts.append((f"fusion.options.{name}", int(costs.fusion_flops[k])))
    inputs = _part_inputs(model, [p for p, _ in parts], torch.zeros(1, 3, height, width))
    rep = VerifyReport(height, width, dialect + (" (training)" if training else ""), tool)
    for path, analytic in parts:
        mod = model.get_submodule(path)
        inp = inputs[path]
        if tool == "torch-train" and path != "stem":
            inp = _needs_grad(inp)
        if tool == "calflops" and not any(True for _ in mod.parameters()):
            measured = 0
        else:
            measured = tool_count(tool, mod, inp, training)
        rep.checks.append(Check(path, "flops", analytic, measured))
    return rep


def verify_dialect_arch(
    dialect: str,
    arch: Arch,
    height: int,
    width: int,
    keypoints: int = DEFAULT_KEYPOINTS,
    training: bool = False,
    network: nn.Module | None = None,
) -> Check:
    """The whole network of one architecture: the dialect's total against its tool's.

    ``network``: ``build_network(arch, keypoints=keypoints)`` built once by the caller (by
    default built here).
    """
    from archtools.nn import build_network

    model = build_network(arch, keypoints=keypoints) if network is None else network
    if getattr(model, "arch", arch) != arch or getattr(model, "keypoints", keypoints) != keypoints:
        raise ValueError(f"network is not {arch.compact_id()} with {keypoints} keypoints")
    cost = arch_cost(arch, height, width, keypoints, dialect, training)
    measured = tool_count(TOOL_OF[dialect], model, torch.zeros(1, 3, height, width), training)
    return Check(f"{arch.compact_id()} at {height}x{width}", "flops", cost.total_flops, measured)


PROOF_LAYERS = (1, 3)
"""Layers whose every candidate the part-by-part dialect proofs run (a stride-2 layer and an
identity-residual one: every op form of a candidate occurs on them); the whole supernet, all
layers at once, is checked by :func:`verify_dialect_supernet`."""

PROOF_EVAL_SIZES = ((64, 64), (32, 32))
"""Input sizes of the eval-mode proofs (32 is the macro table's minimum)."""

PROOF_TRAIN_SIZES = ((64, 64), (40, 48))
"""Input sizes of the training-mode proofs (batch norm in training needs > 1 value per
channel, which 32x32 does not leave at the coarsest stage)."""


def proof_archs(seed: int = 7) -> list[Arch]:
    """One sampled architecture per fusion (one sample's layers with each fusion in turn)."""
    from archtools.space import SearchSpace

    archs = SearchSpace.full().sample(len(FUSION_NAMES), rng=seed)
    return [Arch(a.masks, k) for k, a in enumerate(archs)]


def whole_network_archs(seed: int = 7) -> list[Arch]:
    """The whole networks the live dialect proofs count, one per fusion.

    The first of :func:`proof_archs` as sampled (about 10 candidates per layer, fusion 0), then
    one network per other fusion with one candidate per layer, taken in turn through the 19
    candidates (48 layer slots: every candidate occurs on some layer, stride-2 and identity
    ones among them). A sampled network takes a counter about 12 times as long as a
    one-candidate one, and the parts are proved one by one elsewhere; the three thin networks
    prove each fusion composed with a whole network. (:func:`proof_archs` stays the recorded
    thop 0.1.1 cases'.)

    Example:
        >>> archs = whole_network_archs()
        >>> [a.fusion for a in archs], [bin(m).count("1") for m in archs[1].masks][:4]
        ([0, 1, 2, 3], [1, 1, 1, 1])
    """
    n = len(CANDIDATE_NAMES)
    thin = [
        Arch(tuple(1 << (((k - 1) * NUM_LAYERS + i) % n) for i in range(NUM_LAYERS)), k)
        for k in range(1, len(FUSION_NAMES))
    ]
    return [proof_archs(seed)[0], *thin]


def verify_dialect_supernet(
    dialect: str,
    height: int,
    width: int,
    keypoints: int = DEFAULT_KEYPOINTS,
    training: bool = False,
    network: nn.Module | None = None,
) -> Check:
    """The network holding every candidate on every layer and every fusion, in one tool run.

    Its count is the sum of every part's (the candidates' outputs and the fusions' are summed,
    additions that no dialect counts), so this one run checks the whole table at once;
    :func:`verify_dialect` checks the parts one by one. ``network`` as in :func:`verify_space`.
    """
    model = _all_candidates(keypoints, network)
    analytic = space_costs(height, width, keypoints, dialect, training).supernet_flops
    measured = tool_count(TOOL_OF[dialect], model, torch.zeros(1, 3, height, width), training)
    return Check(f"supernet at {height}x{width}", "flops", analytic, measured)
