"""Checkpoints: written atomically with ``torch.save``, read with ``torch.load(weights_only=True)``.

A search checkpoint is a dict of tensors and plain values only (so that ``weights_only`` loads
it): ``format``, ``state_dict`` (the supernet's), ``arch`` (``alpha``, ``fusion_alpha``),
``optimizers`` and ``scalers`` (their ``state_dict()``), ``step``, ``epoch``, ``rng`` (torch,
numpy and Python generator states as tensors and lists, and the CUDA generator state of every
rank), ``config`` (the resolved config) and ``spec`` (the discretised architecture at that
step, as a spec dict).

A trained discrete network is saved for ``archtools eval`` as ``{"format", "state_dict",
"spec", "config", "step", ...}`` in the same way.

Example:
    >>> import tempfile, pathlib, torch
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "c.pt"
    >>> save_checkpoint({"step": 3, "rng": rng_state(), "w": torch.ones(2)}, p)
    >>> ck = load_checkpoint(p)
    >>> ck["step"], ck["w"].tolist()
    (3, [1.0, 1.0])
    >>> set_rng_state(ck["rng"])
"""

from __future__ import annotations

import os
import pickle
import random
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from archtools.errors import ArchtoolsError
from archtools.io import atomic_open

SEARCH_FORMAT = "archtools.search-checkpoint/1"
MODEL_FORMAT = "archtools.model/1"
CHECKPOINT_DIR = "checkpoints"
LAST_NAME = "last.pt"


def rng_state(cuda: list[Tensor] | None = None) -> dict[str, Any]:
    """Every random generator's state, as CPU tensors and lists (``weights_only``-safe).

    Args:
        cuda: the CUDA generator state of each rank's device, in rank order (empty or None on
            the CPU); see :func:`set_rng_state`.
    """
    np_state: tuple[Any, ...] = tuple(np.random.get_state())
    py_state = random.getstate()
    return {
        "torch": torch.get_rng_state(),
        "cuda": [t.cpu() for t in cuda or []],
        "numpy": {
            "keys": torch.from_numpy(np.asarray(np_state[1], dtype=np.int64)),
            "pos": int(np_state[2]),
            "has_gauss": int(np_state[3]),
            "cached_gaussian": float(np_state[4]),
        },
        "python": [int(py_state[0]), [int(x) for x in py_state[1]], py_state[2]],
    }


def set_rng_state(
    state: dict[str, Any], cuda_device: torch.device | None = None, rank: int = 0
) -> None:
    """Restore :func:`rng_state`, wherever its tensors were loaded to.

    The torch and numpy states are moved to the CPU first (``torch.set_rng_state`` takes a CPU
    byte tensor only); the CUDA state of ``rank`` goes to ``cuda_device`` when one is given and
    the checkpoint holds it.
    """
    torch.set_rng_state(state["torch"].detach().to("cpu", torch.uint8))
    cuda = state.get("cuda") or []
    if cuda_device is not None and cuda_device.type == "cuda" and rank < len(cuda):
        torch.cuda.set_rng_state(cuda[rank].detach().to("cpu", torch.uint8), cuda_device)
    n = state["numpy"]
    keys = n["keys"].detach().cpu().numpy().astype(np.uint32)
    np.random.set_state(("MT19937", keys, n["pos"], n["has_gauss"], n["cached_gaussian"]))
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))


def save_checkpoint(obj: dict[str, Any], path: str | os.PathLike[str]) -> None:
    """``torch.save`` to a temporary file beside ``path``, then rename it over ``path``."""
    with atomic_open(path, "wb") as fh:
        torch.save(obj, fh)


def load_checkpoint(
    path: str | os.PathLike[str], map_location: str | torch.device = "cpu"
) -> dict[str, Any]:
    """``torch.load(path, weights_only=True)``, to the CPU unless ``map_location`` says otherwise.

    The training loop loads to the CPU and moves each part where it belongs
    (:mod:`archtools.search.loop`).

    Raises:
        ArchtoolsError: missing or unreadable file, or one that is not a checkpoint dict.
    """
    p = Path(path)
    if not p.is_file():
        raise ArchtoolsError("checkpoint not found", where=str(p))
    try:
        obj = torch.load(p, map_location=map_location, weights_only=True)
    except (RuntimeError, OSError, EOFError, pickle.UnpicklingError, zipfile.BadZipFile) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ArchtoolsError(f"cannot load checkpoint: {first}", where=str(p)) from None
    if not isinstance(obj, dict):
        raise ArchtoolsError("not a checkpoint (expected a dict)", where=str(p))
    return obj


def last_checkpoint_path(run_dir: str | os.PathLike[str]) -> Path:
    """``RUN/checkpoints/last.pt``."""
    return Path(run_dir) / CHECKPOINT_DIR / LAST_NAME
