"""Train and validation splits for the trainers, and a stateless, seeded batch order.

The data are those of the config's ``data`` block (:mod:`archtools.data.options`): the synthetic
scenes made in memory (the default), a folder with ``keypoints.json``, a BOP data set (LINEMOD)
or SPEED+, split as :func:`archtools.data.splits.open_splits` says. Each split is a
:class:`CachedSplit`: its items checked and their uint8 images cached when made
(:class:`archtools.data.loader.SplitItems`), the training split augmented, batches made ahead
by a ``DataLoader`` with ``data.num_workers`` processes.

:class:`BatchOrder` gives the batch of every global step as a pure function of (seed, step,
rank, world size): each rank owns a fixed shard of the split (items ``rank, rank + world,
...``), epoch ``e`` shuffles that shard with a generator seeded by ``(seed, e)``, step ``s``
takes the ``s``-th slice of it. The augmentation of an item is a pure function of (seed, step,
rank, index) too. A resumed run thus sees the very batches and images it would have seen, and
no sampler state needs checkpointing. With streamed synthetic scenes (``train_size: null``,
:mod:`archtools.data.splits`) :class:`StreamOrder` takes the place of the shuffle: step ``s``
of rank ``r`` reads the scenes ``((s - 1) * world + r) * batch_size + b``, so no scene is read
twice in a run (:func:`batch_order` picks the order of a split). :meth:`BatchOrder.indices`
returns a list that also carries its step and order, which is how :meth:`CachedSplit.batch`
knows what to prefetch and how to augment.

Example:
    >>> order = BatchOrder(n=10, batch_size=2, seed=0)
    >>> order.steps_per_epoch, len(order.indices(1)), order.indices(1) == order.indices(1)
    (5, 2, True)
    >>> sorted(i for s in range(1, 6) for i in order.indices(s)) == list(range(10))
    True
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import torch
from torch import Tensor

from archtools.data.loader import SplitItems, StepLoader, collate, shard_indices, to_device
from archtools.data.options import DataConfig
from archtools.errors import ArchtoolsError

if TYPE_CHECKING:
    from archtools.search.config import RunConfig

Item = tuple[Tensor, Tensor, dict[str, Any]]


class StepIndices(list[int]):
    """The item indices of one step's batch, with the step and the order that made them."""

    step: int
    order: BatchOrder | StreamOrder


@dataclass(frozen=True)
class BatchOrder:
    """Which items make up the batch of a step.

    Attributes:
        n: items in the split.
        batch_size: items per process and step.
        seed: shuffling seed.
        rank: this process's rank.
        world: number of processes.
    """

    n: int
    batch_size: int
    seed: int
    rank: int = 0
    world: int = 1

    def __post_init__(self) -> None:
        if self.n < self.batch_size * self.world:
            raise ArchtoolsError(
                f"a split of {self.n} items cannot fill one step of {self.world} x "
                f"{self.batch_size} items: use more data or a smaller batch_size"
            )

    @property
    def shard(self) -> range:
        """The items of this rank (:func:`archtools.data.loader.shard_indices`)."""
        return shard_indices(self.n, self.rank, self.world)

    @property
    def steps_per_epoch(self) -> int:
        """Full steps in one pass over a shard (the remainder of a pass is dropped)."""
        return (self.n // self.world) // self.batch_size

    def epoch_of(self, step: int) -> int:
        """0-based epoch of a 1-based step."""
        return (step - 1) // self.steps_per_epoch

    def indices(self, step: int) -> StepIndices:
        """Item indices of this rank's batch at a 1-based step."""
        epoch, pos = divmod(step - 1, self.steps_per_epoch)
        shard = self.shard
        gen = torch.Generator().manual_seed(self.seed * 1_000_003 + epoch)
        perm = torch.randperm(len(shard), generator=gen)
        start = pos * self.batch_size
        out = StepIndices(shard[int(i)] for i in perm[start : start + self.batch_size])
        out.step, out.order = step, self
        return out


@dataclass(frozen=True)
class StreamOrder:
    """The batches of a streamed split: consecutive scenes in step order, never repeated.

    Attributes:
        n: scenes in the stream (its end is never reached by a real run).
        batch_size: items per process and step.
        seed: unused by the order (kept for the same interface as :class:`BatchOrder`).
        rank: this process's rank.
        world: number of processes.

    Example:
        >>> o = StreamOrder(n=10**9, batch_size=2, seed=0, rank=1, world=2)
        >>> list(o.indices(1)), list(o.indices(2)), o.epoch_of(5)
        ([2, 3], [6, 7], 0)
    """

    n: int
    batch_size: int
    seed: int
    rank: int = 0
    world: int = 1

    @property
    def steps_per_epoch(self) -> int:
        """Steps until the stream would run out (one "epoch" is the whole stream)."""
        return self.n // (self.batch_size * self.world)

    def epoch_of(self, step: int) -> int:
        """0-based epoch of a 1-based step (0 until the stream runs out)."""
        return (step - 1) // self.steps_per_epoch

    def indices(self, step: int) -> StepIndices:
        """The scene indices of this rank's batch at a 1-based step.

        Raises:
            ArchtoolsError: the step lies beyond the end of the stream.
        """
        if step > self.steps_per_epoch:
            raise ArchtoolsError(f"step {step} reads past the {self.n} streamed scenes")
        first = ((step - 1) * self.world + self.rank) * self.batch_size
        out = StepIndices(range(first, first + self.batch_size))
        out.step, out.order = step, self
        return out


class CachedSplit:
    """One split for a trainer: checked items, cached images, batches on the device.

    Args:
        items: the split's items (:class:`~archtools.data.loader.SplitItems`).
        num_workers: DataLoader workers making the batches of consecutive steps ahead
            (0: made on demand in this process).
        pin_memory: pin batches (copies to CUDA then overlap with compute).
        persistent_workers: keep the workers alive between restarts.
        origin: where the split comes from (for :meth:`report`).
    """

    def __init__(
        self,
        items: SplitItems,
        num_workers: int = 0,
        pin_memory: bool = False,
        persistent_workers: bool = True,
        origin: str = "",
    ) -> None:
        self.items, self.origin = items, origin
        self.num_workers, self.pin_memory = num_workers, pin_memory
        self.persistent_workers = persistent_workers
        self.streamed = False
        self._loader: StepLoader | None = None

    def __len__(self) -> int:
        return len(self.items)

    def item(self, i: int) -> Item:
        """Item ``i`` unaugmented: (image (3, H, W) normalised, heatmaps, ``{"weights"}``)."""
        x, y, w = to_device(collate([self.items[i]]), torch.device("cpu"))
        return x[0], y[0], {"index": i, "weights": w[0]}

    def report(self) -> dict[str, Any]:
        """What the data check found (origin, sizes, cache, skipped items) for ``run.json``."""
        return {"from": self.origin, **self.items.report()}

    def batch(self, idx: Sequence[int], device: torch.device) -> tuple[Tensor, Tensor, Tensor]:
        """(images (B, 3, H, W), heatmaps (B, K, h, w), keypoint weights (B, K)) on ``device``.

        ``idx`` from :meth:`BatchOrder.indices` is made ahead by the workers (and augmented
        when the split is); a plain list is read here, unaugmented.
        """
        step = getattr(idx, "step", None)
        order = getattr(idx, "order", None)
        if step is None or order is None:
            return to_device(collate([self.items[int(i)] for i in idx]), device)
        if self.num_workers == 0:
            rank = order.rank
            batch = collate([self.items[(int(i), step, rank)] for i in idx])
        else:
            if self._loader is None or self._loader.sampler.order is not order:
                self._loader = StepLoader(
                    self.items, order, self.num_workers, self.pin_memory,
                    self.persistent_workers,
                )  # fmt: skip
            batch = self._loader.get(step)
            if batch[0].tolist() != list(idx):
                raise ArchtoolsError(f"the loader made the batch of another step than {step}")
        return to_device(batch, device, non_blocking=self.pin_memory)


def _rank_world() -> tuple[int, int]:
    dist = torch.distributed
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def config_splits(cfg: RunConfig) -> tuple[CachedSplit, CachedSplit]:
    """The train and validation splits of a search or training config (its ``data`` block).

    Raises:
        ArchtoolsError: data that cannot be read, or a bad item with ``on_error: stop``.
    """
    from archtools.data.splits import open_splits

    data: Any = cfg.data
    opts = data if isinstance(data, DataConfig) else DataConfig.model_validate(data)
    sp = open_splits(
        opts, height=cfg.height, width=cfg.width, keypoints=cfg.keypoints,
        train_size=cfg.train_size, val_size=cfg.val_size, val_fraction=cfg.val_fraction,
        data_seed=cfg.data_seed,
    )  # fmt: skip
    rank, world = _rank_world()
    cuda = cfg.device == "cuda" or (cfg.device == "auto" and torch.cuda.is_available())
    pin = cuda if opts.pin_memory is None else opts.pin_memory
    stream = sp.streamed
    total = len(sp.val) + (0 if stream else len(sp.train))
    out = []
    where = f"{opts.layout} {opts.dir or '(in memory)'} split {opts.split or '(default)'}"
    origins = (f"{where}, streamed" if stream else where, sp.val_from)
    for seq, aug, origin in zip((sp.train, sp.val), (opts.augment_on(), False), origins,
                                strict=True):  # fmt: skip
        streamed = stream and seq is sp.train  # rendered when used: nothing checked or cached
        items = SplitItems(
            seq, height=cfg.height, width=cfg.width, keypoints=cfg.keypoints,
            sigma=cfg.heatmap_sigma, augment=opts.augment if aug else None,
            gap=opts.domain_gap_on(), seed=cfg.seed,
            shard=[] if streamed else shard_indices(len(seq), rank, world),
            on_error=opts.on_error,
            cache_bytes=0 if streamed else opts.cache_mb * 2**20 * len(seq) // max(1, total),
            num_workers=opts.num_workers,
        )  # fmt: skip
        split = CachedSplit(items, opts.num_workers, pin, opts.persistent_workers, origin)
        split.streamed = streamed
        out.append(split)
    return out[0], out[1]


def batch_order(
    split: CachedSplit, batch_size: int, seed: int, rank: int = 0, world: int = 1
) -> BatchOrder | StreamOrder:
    """The batch order of a split: :class:`StreamOrder` when it is streamed, else shuffled."""
    kind = StreamOrder if split.streamed else BatchOrder
    return kind(len(split), batch_size, seed, rank, world)


class _Gathers(Protocol):
    def gather_objects(self, obj: object) -> list[object]: ...


def data_summary(rt: _Gathers, train: CachedSplit, val: CachedSplit) -> dict[str, Any]:
    """``run.json``'s ``data`` entry: every rank's check of its shards and the skipped total.

    A collective (every rank calls it, e.g. right after :func:`config_splits`): the items
    skipped under ``on_error: skip`` are each rank's own.
    """
    mine = {"train": train.report(), "val": val.report()}
    ranks: list[Any] = rt.gather_objects(mine)
    skipped = sum(len(r[k]["skipped"]) for r in ranks for k in ("train", "val"))
    return {"skipped": skipped, "ranks": ranks}
