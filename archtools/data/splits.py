"""The train and validation sample sequences of a ``data`` block, for every layout.

- ``synthetic`` without a directory: scenes ``0 .. train_size - 1`` train (``train_size``
  None: the training scenes are streamed, :data:`~archtools.data.synthetic.SCENE_RANGES`'s
  whole training range, which a run reads in step order and never repeats), ``val_size``
  scenes from the validation range validate (``1,000,000,000 ..``; the object fixed by
  ``data_seed``). Testing takes the test range (``2,000,000,000 ..``), which neither draws;
- ``synthetic`` with a directory (``synthetic.json``), ``folder``, ``bop``: a seeded hold-out of
  ``val_fraction`` of the split, unless ``val_split`` names the layout's own validation set
  (a second annotation file, a second BOP split folder);
- ``speedplus``: ``split`` (default ``train``) and its own ``validation.json`` beside it (or
  ``val_split``), a hold-out only when there is none.

BOP keeps the objects of ``object`` (one LINEMOD class, or all), each instance cropped around
the object as ``archtools eval`` crops it (:class:`~archtools.data.bop.BopDataset`), 3D
keypoints from the model (box corners + centre for K = 9, farthest-point sampling otherwise).
``subset`` keeps a seeded share of every split first (the paper's SPEED+ proxy is a third).
The seeds are ``data_seed``-derived: the same config gives the same items on every run.

Example:
    >>> from archtools.data.options import DataConfig
    >>> sp = open_splits(DataConfig(), height=64, width=64, keypoints=9, train_size=6,
    ...                  val_size=2, val_fraction=0.25, data_seed=0)
    >>> len(sp.train), len(sp.val), sp.val_from, source_of(sp.train, 1)
    (6, 2, 'synthetic scenes 1000000000..1000000001', 'synthetic scene 1 (seed 0)')
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from archtools.data.bop import BopDataset
from archtools.data.folder import ANNOTATION_NAME, FolderDataset
from archtools.data.jsonutil import load_json
from archtools.data.options import DataConfig
from archtools.data.sample import Sample, SampleSequence
from archtools.data.speedplus import KEYPOINTS_NAME, SpeedPlusDataset, read_keypoints_3d, split_json
from archtools.data.synthetic import SCENE_RANGES, SPLIT_SCENES, SyntheticDataset, read_descriptor
from archtools.errors import ArchtoolsError


def source_of(samples: Sequence[Sample], index: int) -> str:
    """Where item ``index`` comes from (file and entry), for error messages."""
    fn = getattr(samples, "source", None)
    if callable(fn):
        return str(fn(index))
    if isinstance(samples, SyntheticDataset):
        c = samples.config
        return f"synthetic scene {c.first + index} (seed {c.seed})"
    return f"item {index}"


class Subset(SampleSequence):
    """The items ``indices`` of ``base``, in that order (their sources kept).

    Args:
        base: the full sequence.
        indices: positions in ``base``.
    """

    def __init__(self, base: Sequence[Sample], indices: Sequence[int]) -> None:
        self.base = base
        self.indices = [int(i) for i in indices]

    def __len__(self) -> int:
        return len(self.indices)

    def _sample(self, index: int) -> Sample:
        return self.base[self.indices[index]]

    def source(self, index: int) -> str:
        """The base's source of this item."""
        return source_of(self.base, self.indices[index])


@dataclass(frozen=True)
class Splits:
    """The two sequences and where the validation one came from (for ``run.json``)."""

    train: Sequence[Sample]
    val: Sequence[Sample]
    val_from: str

    @property
    def streamed(self) -> bool:
        """Whether the training scenes are streamed (never repeated) rather than a fixed set."""
        return isinstance(self.train, SyntheticDataset) and len(self.train) == SPLIT_SCENES


def _subset(seq: Sequence[Sample], fraction: float, seed: int, salt: int) -> Subset:
    n = len(seq)
    if fraction >= 1.0:
        return Subset(seq, range(n))
    keep = max(1, round(n * fraction))
    rng = np.random.default_rng([seed, salt, 0x5B5E7])
    return Subset(seq, sorted(rng.permutation(n)[:keep].tolist()))


def _hold_out(seq: Subset, val_fraction: float, seed: int, where: str) -> tuple[Subset, Subset]:
    n = len(seq)
    n_val = max(1, round(n * val_fraction))
    if n - n_val < 1:
        raise ArchtoolsError(f"a split of {n} items cannot be split for validation", where=where)
    perm = np.random.default_rng([seed, 0x4E1D]).permutation(n).tolist()
    pick = seq.indices
    return (
        Subset(seq.base, [pick[i] for i in perm[n_val:]]),
        Subset(seq.base, [pick[i] for i in perm[:n_val]]),
    )


def _check_k(have: int, want: int, where: str) -> None:
    if have != want:
        raise ArchtoolsError(f"the data have K = {have} keypoints, the config {want}", where=where)


def _open(opts: DataConfig, split: str | None, height: int, width: int, keypoints: int
          ) -> Sequence[Sample]:  # fmt: skip
    root = Path(str(opts.dir))
    if not root.exists():
        raise ArchtoolsError("data directory not found", where=str(root))
    if opts.layout == "bop":
        return BopDataset(root, height, width, keypoints=keypoints, split=split,
                          obj_ids=opts.object_ids)  # fmt: skip
    if opts.layout == "speedplus":
        sp = SpeedPlusDataset(root, height, width, split=split or "train")
        _check_k(len(sp.object.keypoints_3d), keypoints, str(sp.split_file))
        return sp
    if opts.layout == "folder":
        fo = FolderDataset(root, height, width, annotations=split or "keypoints.json")
        _check_k(fo.keypoints, keypoints, str(root))
        return fo
    c = read_descriptor(root)
    for name, have, want in (("height", c.height, height), ("width", c.width, width)):
        if have != want:
            raise ArchtoolsError(f"{name} is {have} but the config's is {want}", where=str(root))
    _check_k(c.keypoints, keypoints, str(root))
    return SyntheticDataset(c.n, c.height, c.width, c.keypoints, c.seed, c.first)


def data_keypoints(opts: DataConfig) -> int | None:
    """K as the data fix it (SPEED+'s 3D keypoints, a folder's ``keypoints``), else None."""
    if opts.dir is None or opts.layout not in ("speedplus", "folder"):
        return None
    root = Path(opts.dir)
    if opts.layout == "speedplus":
        return len(read_keypoints_3d(root / KEYPOINTS_NAME))
    doc = load_json(root / (opts.split or ANNOTATION_NAME), "keypoints annotation file")
    return doc.root.get("keypoints").integer(minimum=1)


def _speedplus_val(opts: DataConfig) -> str | None:
    """SPEED+'s own validation JSON beside the train split, when there is one."""
    train = opts.split or "train"
    prefix = train.rpartition("/")[0]
    name = f"{prefix}/validation" if prefix else "validation"
    try:
        a, b = split_json(Path(str(opts.dir)), train), split_json(Path(str(opts.dir)), name)
    except ArchtoolsError:
        return None
    return None if a == b else name


def open_splits(
    opts: DataConfig,
    *,
    height: int,
    width: int,
    keypoints: int,
    train_size: int | None,
    val_size: int,
    val_fraction: float,
    data_seed: int,
) -> Splits:
    """The train and validation sequences of ``opts`` (rules in the module docstring).

    Raises:
        ArchtoolsError: a missing directory or file, a malformed annotation, K or the size
            different from the config's, a split too small to hold out from.
    """
    if opts.in_memory:
        first = SCENE_RANGES["val"]
        scenes_val = SyntheticDataset(val_size, height, width, keypoints, data_seed, first)
        n = SPLIT_SCENES if train_size is None else train_size
        scenes = SyntheticDataset(n, height, width, keypoints, data_seed, SCENE_RANGES["train"])
        return Splits(scenes, scenes_val, f"synthetic scenes {first}..{first + val_size - 1}")
    val_name = opts.val_split
    if val_name is None and opts.layout == "speedplus":
        val_name = _speedplus_val(opts)
    train = _subset(_open(opts, opts.split, height, width, keypoints), opts.subset, data_seed, 1)
    if len(train) == 0:
        raise ArchtoolsError("the training split holds no items", where=str(opts.dir))
    if val_name is not None:
        base = _open(opts, val_name, height, width, keypoints)
        val = _subset(base, opts.subset, data_seed, 2)
        if len(val) == 0:
            raise ArchtoolsError(f"validation split {val_name!r} holds no items",
                                 where=str(opts.dir))  # fmt: skip
        return Splits(train, val, f"{opts.layout} split {val_name!r}")
    tr, va = _hold_out(train, val_fraction, data_seed, str(opts.dir))
    return Splits(tr, va, f"seeded hold-out of {val_fraction:g} (data_seed {data_seed})")
