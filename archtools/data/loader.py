"""The torch side of a split: checked items, a uint8 cache, augmentation and a prefetching loader.

:class:`SplitItems` is a torch ``Dataset`` over a sequence of :class:`~archtools.data.sample.
Sample`. When made it *checks* this process's shard of the split (:func:`shard_indices`; the
items ``rank, rank + world, ...``): every image is decoded and cropped once, every annotation
checked (:func:`check_sample`), in ``num_workers`` processes. The decoded input images are kept
as uint8 up to ``cache_bytes`` (the rest is read from disk again when used), their keypoints
always. A bad item stops the run with an error naming its file and entry
(``on_error="stop"``), or is counted, reported (:meth:`SplitItems.report`) and replaced by the
next good item of the shard (``"skip"``), so that every step still has a full batch.

An item key is ``(index, step, rank)``: with augmentation on, the item's augmentation is drawn
from :func:`archtools.data.augment.item_rng` of ``(seed, step, rank, index)``; ``step None``
is the plain item (validation). The worker returns the uint8 image ``(3, H, W)``, the heatmaps
(rendered there) and the keypoint weights; :func:`to_device` copies a batch with
``non_blocking`` and normalises it on the device (4x fewer bytes to copy than float32).

:class:`StepLoader` is a ``torch.utils.data.DataLoader`` over an endless batch sampler that
yields the keys of steps ``s, s + 1, ...`` of a batch order; asking for the step it expects
takes the prefetched batch, any other step restarts it there (a resume).

Example:
    >>> from archtools.data.synthetic import SyntheticDataset
    >>> items = SplitItems(SyntheticDataset(4, 64, 64), height=64, width=64, keypoints=9)
    >>> idx, x, y, w = collate([items[(0, None, 0)], items[(1, None, 0)]])
    >>> x.dtype, tuple(x.shape), tuple(y.shape), items.report()["skipped"]
    (torch.uint8, (2, 3, 64, 64), (2, 9, 16, 16), [])
"""

from __future__ import annotations

import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any, Literal, Protocol

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import DataLoader, Dataset

from archtools.data.augment import augment, item_rng
from archtools.data.heatmaps import DEFAULT_SIGMA, gaussian_heatmaps, heatmap_weights
from archtools.data.options import AugmentConfig
from archtools.data.sample import IMAGE_MEAN, IMAGE_STD, Sample
from archtools.data.splits import source_of
from archtools.errors import ArchtoolsError

Key = tuple[int, "int | None", int]
Batch = tuple[Tensor, Tensor, Tensor, Tensor]
_READ_ERRORS = (ArchtoolsError, OSError, ValueError)


def shard_indices(n: int, rank: int = 0, world: int = 1) -> range:
    """The items of ``rank``'s shard: ``rank, rank + world, ...``, ``n // world`` of them.

    Example:
        >>> list(shard_indices(7, 1, 3))
        [1, 4]
    """
    m = n // world
    return range(rank, rank + world * m, world)


def check_sample(s: Sample, height: int, width: int, keypoints: int) -> None:
    """Refuse a sample that would train wrongly; the message says what is wrong with it.

    Raises:
        ArchtoolsError: the image is not ``height x width`` RGB uint8, a keypoint is not finite
            or lies so far out (more than the crop's own size beyond its border) that no crop
            of the augmentation reaches it, no keypoint lies inside the crop, or the object is
            behind the camera.
    """
    img = s.image
    if img.dtype != np.uint8 or img.shape != (height, width, 3):
        raise ArchtoolsError(
            f"image of {img.shape} {img.dtype}, expected ({height}, {width}, 3) uint8"
        )
    kp = np.asarray(s.keypoints_2d, dtype=np.float64)
    if kp.shape != (keypoints, 2):
        raise ArchtoolsError(f"{kp.shape[0]} keypoints, expected K = {keypoints}")
    bad = ~np.isfinite(kp).all(axis=1)
    if bad.any():
        raise ArchtoolsError(f"annotation out of range: keypoint {int(np.argmax(bad))} is not "
                             "finite")  # fmt: skip
    far = (
        (kp[:, 0] < -width)
        | (kp[:, 0] > 2 * width)
        | (kp[:, 1] < -height)
        | (kp[:, 1] > 2 * height)
    )
    if far.any():
        j = int(np.argmax(far))
        raise ArchtoolsError(
            f"annotation out of range: keypoint {j} at ({kp[j, 0]:.1f}, {kp[j, 1]:.1f}) lies "
            f"outside every crop of the {height}x{width} input"
        )
    if s.t is not None and float(np.asarray(s.t).reshape(-1)[2]) <= 0:
        raise ArchtoolsError("annotation out of range: the object is behind the camera (t_z <= 0)")
    if not np.asarray(s.visibility, bool).any():
        raise ArchtoolsError("every keypoint lies outside the crop: nothing to learn from")


@dataclass(frozen=True)
class Skipped:
    """A bad item that ``on_error: skip`` left out."""

    index: int
    source: str
    error: str


# The workers leave OpenCV's threads as they are: ``cv2.setNumThreads`` in a worker hangs when
# the parent had started OpenCV's thread pool before the fork (it joins threads the child does
# not have), which the benchmark's fixture export did.


def _own_generator() -> torch.Generator:
    """A generator of the loader's own. A DataLoader draws its workers' base seed from it,
    which would otherwise advance the global torch generator (and so change the search's
    Gumbel samples with the number of workers). Nothing here uses that seed: every random
    draw is keyed by :func:`~archtools.data.augment.item_rng`."""
    return torch.Generator().manual_seed(0)


def _identity(batch: list[Any]) -> list[Any]:
    return batch


class _Scan(Dataset):
    def __init__(self, items: SplitItems, positions: Sequence[int]) -> None:
        self.items, self.positions = items, list(positions)

    def __len__(self) -> int:
        return len(self.positions)

    def __getitem__(self, j: int) -> tuple[int, Tensor | None, np.ndarray, np.ndarray, str]:
        i = self.positions[j]
        try:
            s = self.items.read(i)
        except ArchtoolsError as exc:
            return j, None, np.zeros(0), np.zeros(0), str(exc)
        return j, torch.from_numpy(s.image), s.keypoints_2d, s.visibility, ""


class SplitItems(Dataset):
    """A split's items for torch (see the module docstring).

    Args:
        samples: the split.
        height: input height (every image must have it).
        width: input width.
        keypoints: K.
        sigma: heatmap Gaussian sigma (cells).
        augment: the augmentation of keys with a step (None: never augment).
        gap: the domain-gap family too.
        seed: the run seed the augmentation draws from.
        shard: the items to check and cache now (default: all).
        on_error: ``stop`` or ``skip``.
        cache_bytes: at most this many bytes of uint8 images kept in memory.
        num_workers: processes for the check.
    """

    def __init__(
        self,
        samples: Sequence[Sample],
        *,
        height: int,
        width: int,
        keypoints: int,
        sigma: float = DEFAULT_SIGMA,
        augment: AugmentConfig | None = None,
        gap: bool = False,
        seed: int = 0,
        shard: Sequence[int] | None = None,
        on_error: Literal["stop", "skip"] = "stop",
        cache_bytes: int = 1 << 30,
        num_workers: int = 0,
    ) -> None:
        self.samples = samples
        self.height, self.width, self.keypoints = height, width, keypoints
        self.sigma, self.augment, self.gap, self.seed = float(sigma), augment, gap, seed
        self.on_error = on_error
        shard = list(range(len(samples)) if shard is None else shard)
        self._pos = {i: p for p, i in enumerate(shard)}
        slots = min(len(shard), max(0, cache_bytes) // (3 * height * width))
        self._cache = np.empty((slots, height, width, 3), np.uint8)
        self._kp = np.zeros((len(shard), keypoints, 2), np.float64)
        self._vis = np.zeros((len(shard), keypoints), bool)
        self._use = list(range(len(shard)))  # shard position -> position actually read
        self.skipped: list[Skipped] = []
        self._shard = shard
        self._check(num_workers)

    def __len__(self) -> int:
        return len(self.samples)

    # -- reading and checking ----------------------------------------------------------------
    def read(self, i: int) -> Sample:
        """Item ``i`` read from its files and checked.

        Raises:
            ArchtoolsError: a missing or corrupt file, a bad annotation: naming the entry.
        """
        where = source_of(self.samples, i)
        try:
            s = self.samples[i]
            check_sample(s, self.height, self.width, self.keypoints)
        except _READ_ERRORS as exc:
            msg = str(exc) if isinstance(exc, ArchtoolsError) else f"{type(exc).__name__}: {exc}"
            if where.split(" (")[0] not in msg:
                msg = f"{where}: {msg}"
            raise ArchtoolsError(msg) from None
        return s

    def _check(self, num_workers: int) -> None:
        scan = _Scan(self, self._shard)
        if num_workers > 0 and len(scan) > 1:
            loader: Any = DataLoader(scan, batch_size=8, num_workers=num_workers,
                                     collate_fn=_identity,
                                     generator=_own_generator())  # fmt: skip
            results: Iterator[Any] = (r for batch in loader for r in batch)
        else:
            results = (scan[j] for j in range(len(scan)))
        bad: list[int] = []
        for p, image, kp, vis, err in results:
            if err:
                if self.on_error == "stop":
                    raise ArchtoolsError(f"{err} (data.on_error: skip leaves such items out)")
                self.skipped.append(
                    Skipped(self._shard[p], source_of(self.samples, self._shard[p]), err)
                )
                bad.append(p)
                continue
            self._kp[p], self._vis[p] = kp, vis
            if p < len(self._cache):
                self._cache[p] = image.numpy()
        if bad:
            self._replace(set(bad))
        if self.skipped:
            sys.stderr.write(
                f"archtools: skipped {len(self.skipped)} bad item(s) of {len(self._shard)}, "
                f"e.g. {self.skipped[0].error}\n"
            )

    def _replace(self, bad: set[int]) -> None:
        n = len(self._shard)
        if len(bad) == n:
            raise ArchtoolsError(f"all {n} items are bad, e.g. {self.skipped[0].error}")
        for p in sorted(bad):
            q = (p + 1) % n
            while q in bad:
                q = (q + 1) % n
            self._use[p] = q

    def base(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(image uint8 (H, W, 3), keypoints (K, 2), visibility (K,))`` of item ``i``."""
        p = self._pos.get(i)
        if p is None:  # not in this process's shard: read it now
            s = self.read(i)
            return s.image, s.keypoints_2d, s.visibility
        p = self._use[p]
        if p < len(self._cache):
            return self._cache[p], self._kp[p], self._vis[p]
        s = self.read(self._shard[p])
        return s.image, self._kp[p], self._vis[p]

    def report(self) -> dict[str, Any]:
        """What the check found, for ``run.json``: sizes, cache and the skipped items."""
        return {
            "items": len(self.samples),
            "checked": len(self._shard),
            "cached": len(self._cache),
            "skipped": [s.__dict__ for s in self.skipped],
        }

    # -- items -------------------------------------------------------------------------------
    def __getitem__(self, key: int | Key) -> tuple[int, Tensor, Tensor, Tensor]:
        i, step, rank = (key, None, 0) if isinstance(key, int) else key
        image, kp, vis = self.base(int(i))
        if self.augment is not None and step is not None:
            rng = item_rng(self.seed, int(step), int(rank), int(i))
            image, kp, vis = augment(image, kp, vis, self.augment, rng, gap=self.gap)
        heat = gaussian_heatmaps(kp, self.height, self.width, sigma=self.sigma, visibility=vis)
        x = torch.from_numpy(np.ascontiguousarray(np.asarray(image).transpose(2, 0, 1)))
        return int(i), x, torch.from_numpy(heat), torch.from_numpy(heatmap_weights(vis))


def collate(items: list[tuple[int, Tensor, Tensor, Tensor]]) -> Batch:
    """``(indices (B,), images uint8 (B, 3, H, W), heatmaps (B, K, h, w), weights (B, K))``."""
    return (
        torch.tensor([it[0] for it in items], dtype=torch.long),
        torch.stack([it[1] for it in items]),
        torch.stack([it[2] for it in items]),
        torch.stack([it[3] for it in items]),
    )


_STATS: dict[tuple[str, int | None], tuple[Tensor, Tensor]] = {}


def to_device(batch: Batch, device: torch.device, non_blocking: bool = False
              ) -> tuple[Tensor, Tensor, Tensor]:  # fmt: skip
    """A batch on ``device``: images normalised there as ``normalize_image`` does, float32."""
    _, x, y, w = batch
    key = (device.type, device.index)
    if key not in _STATS:
        _STATS[key] = (
            torch.from_numpy(IMAGE_MEAN).to(device).view(1, 3, 1, 1),
            torch.from_numpy(IMAGE_STD).to(device).view(1, 3, 1, 1),
        )
    mean, std = _STATS[key]
    x = x.to(device, non_blocking=non_blocking).float() / 255.0
    x = (x - mean) / std
    return x, y.to(device, non_blocking=non_blocking), w.to(device, non_blocking=non_blocking)


class Order(Protocol):
    """What :class:`StepLoader` needs of a batch order (``archtools.search.data.BatchOrder``)."""

    rank: int

    def indices(self, step: int) -> list[int]: ...


class _StepSampler:
    def __init__(self, order: Order) -> None:
        self.order, self.start = order, 1

    def __iter__(self) -> Iterator[list[Key]]:
        s = self.start
        while True:
            yield [(i, s, self.order.rank) for i in self.order.indices(s)]
            s += 1


class StepLoader:
    """Batches of consecutive steps of ``order``, made ahead in ``num_workers`` processes.

    Args:
        items: the split's items.
        order: the batch order.
        num_workers: DataLoader workers (>= 1).
        pin_memory: pin the batches (for ``non_blocking`` copies to CUDA).
        persistent_workers: keep the workers between restarts.
        prefetch_factor: batches each worker makes ahead.
    """

    def __init__(
        self,
        items: SplitItems,
        order: Order,
        num_workers: int,
        pin_memory: bool = False,
        persistent_workers: bool = True,
        prefetch_factor: int = 2,
    ) -> None:
        self.sampler = _StepSampler(order)
        self.loader: DataLoader = DataLoader(
            items, batch_sampler=self.sampler, num_workers=num_workers,
            collate_fn=collate, pin_memory=pin_memory,
            persistent_workers=persistent_workers, prefetch_factor=prefetch_factor,
            generator=_own_generator(),
        )  # fmt: skip
        self._it: Iterator[Batch] | None = None
        self._next = 0

    def get(self, step: int) -> Batch:
        """The batch of ``step`` (1-based)."""
        if self._it is None or step != self._next:
            self.sampler.start = step
            self._it = iter(self.loader)
        self._next = step + 1
        try:
            return next(self._it)
        except ArchtoolsError as exc:  # raised in a worker: its last line is the error itself
            last = str(exc).strip().splitlines()[-1]
            raise ArchtoolsError(last.removeprefix("archtools.errors.ArchtoolsError: ")) from None
