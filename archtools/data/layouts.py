"""Open a data set by layout name: ``synthetic``, ``bop``, ``speedplus`` or ``folder``.

One registry maps each name to its opener (``archtools eval --layout`` uses it). For
``synthetic`` the directory holds ``synthetic.json`` (:mod:`archtools.data.synthetic`); its size
and K must match the network's input, and ``limit`` shortens it.

Example:
    >>> import tempfile
    >>> from archtools.data.synthetic import write_descriptor
    >>> d = tempfile.mkdtemp()
    >>> _ = write_descriptor(d, n=5, height=64, width=64)
    >>> len(open_layout("synthetic", d, height=64, width=64, keypoints=9, limit=3))
    3
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path

from archtools.data.bop import BopDataset
from archtools.data.folder import FolderDataset
from archtools.data.sample import Sample
from archtools.data.speedplus import SpeedPlusDataset
from archtools.data.synthetic import DESCRIPTOR_NAME, SyntheticDataset, read_descriptor
from archtools.errors import ArchtoolsError, unknown_name

Opener = Callable[[Path, int, int, int, "str | None", "int | None"], Sequence[Sample]]


def _synthetic(
    root: Path, height: int, width: int, keypoints: int, split: str | None, limit: int | None
) -> Sequence[Sample]:
    cfg = read_descriptor(root)
    where = str(root / DESCRIPTOR_NAME if root.is_dir() else root)
    for name, have, want in (("height", cfg.height, height), ("width", cfg.width, width),
                             ("keypoints", cfg.keypoints, keypoints)):  # fmt: skip
        if have != want:
            raise ArchtoolsError(f"{name} is {have} but the network's is {want}", where=where)
    n = cfg.n if limit is None else min(cfg.n, limit)
    return SyntheticDataset(n, cfg.height, cfg.width, cfg.keypoints, cfg.seed, cfg.first)


def _bop(
    root: Path, height: int, width: int, keypoints: int, split: str | None, limit: int | None
) -> Sequence[Sample]:
    return BopDataset(root, height, width, keypoints=keypoints, split=split, limit=limit)


def _speedplus(
    root: Path, height: int, width: int, keypoints: int, split: str | None, limit: int | None
) -> Sequence[Sample]:
    ds = SpeedPlusDataset(root, height, width, split=split or "validation", limit=limit)
    k = len(ds.object.keypoints_3d)
    if k != keypoints:
        msg = f"{k} 3D keypoints but the network has K = {keypoints}"
        raise ArchtoolsError(msg, where=str(root))
    return ds


def _folder(
    root: Path, height: int, width: int, keypoints: int, split: str | None, limit: int | None
) -> Sequence[Sample]:
    ds = FolderDataset(root, height, width, annotations=split or "keypoints.json")
    if ds.keypoints != keypoints:
        msg = f"K = {ds.keypoints} but the network has K = {keypoints}"
        raise ArchtoolsError(msg, where=str(root))
    return ds if limit is None else ds[:limit]


LAYOUTS: dict[str, Opener] = {
    "synthetic": _synthetic,
    "bop": _bop,
    "speedplus": _speedplus,
    "folder": _folder,
}
"""Layout name -> opener ``(root, height, width, keypoints, split, limit)``."""
POSE_LAYOUTS: tuple[str, ...] = ("synthetic", "bop", "speedplus")
"""Layouts whose samples carry poses (a folder has keypoints only)."""


def open_layout(
    layout: str,
    root: str | os.PathLike[str],
    *,
    height: int,
    width: int,
    keypoints: int,
    split: str | None = None,
    limit: int | None = None,
    obj_ids: Sequence[int] | None = None,
) -> Sequence[Sample]:
    """The data set of ``layout`` at ``root``, read at ``height x width`` with K keypoints.

    Args:
        layout: a name of :data:`LAYOUTS`.
        root: the data directory.
        height: network input height.
        width: network input width.
        keypoints: the network's K (checked against the data).
        split: BOP split folder, SPEED+ split JSON name, or the folder's annotation file.
        limit: at most this many samples.
        obj_ids: BOP only: keep these objects (None = all).
    """
    if layout not in LAYOUTS:
        raise unknown_name("layout", layout, LAYOUTS, where="--layout")
    if limit is not None and limit < 0:
        raise ArchtoolsError(f"must be >= 0, got {limit}", where="--n")
    p = Path(root)
    if not p.exists():
        raise ArchtoolsError("data directory not found", where=str(p))
    if obj_ids is not None:
        if layout != "bop":
            raise ArchtoolsError(f"selects BOP objects; the layout is {layout!r}", where="--object")
        return BopDataset(p, height, width, keypoints=keypoints, split=split, obj_ids=obj_ids,
                          limit=limit)  # fmt: skip
    return LAYOUTS[layout](p, height, width, keypoints, split, limit)
