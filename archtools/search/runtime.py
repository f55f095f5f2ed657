"""Where a run executes: device, mixed precision, and the processes of a multi-process run.

A run launched by ``torchrun`` (``RANK`` and ``WORLD_SIZE`` in the environment, world size > 1)
joins a process group: ``gloo`` on CPU, ``nccl`` on CUDA (one GPU per process,
``cuda:LOCAL_RANK``, modulo the GPUs the process sees). Under Slurm's ``srun`` without
``torchrun`` (``SLURM_PROCID`` set, ``RANK`` not) the Slurm task variables are mapped
(:func:`slurm_environment`): ``SLURM_PROCID`` -> ``RANK``, ``SLURM_NTASKS`` ->
``WORLD_SIZE``, ``SLURM_LOCALID`` -> ``LOCAL_RANK``, with
``MASTER_ADDR`` taken from the environment or the first host of ``SLURM_JOB_NODELIST`` and
``MASTER_PORT`` from the environment or the job id; what cannot be mapped is refused with the
``srun ... torchrun ...`` line to use instead. Rank 0 alone writes files; every rank takes part
in the collectives (:meth:`Runtime.any_rank`, :meth:`Runtime.check_same`), which must therefore
be called at the same steps.

AMP (``amp``): ``bf16`` or ``fp16`` autocast, ``off``, or ``auto``: bf16 on a CUDA device that
supports it, else fp16, and off on the CPU. fp16 comes with dynamic loss scaling
(``torch.amp.GradScaler``); bf16 needs none. bf16 is allowed on the CPU (so that the tests run
autocast); fp16 needs CUDA.

Example:
    >>> rt = Runtime.create("cpu", "auto")
    >>> rt.device.type, rt.amp, rt.world, rt.is_main
    ('cpu', 'off', 1, True)
    >>> rt.any_rank(False), rt.check_same([torch.ones(3)], "alphas")
    (False, 0.0)
    >>> Runtime.create("cpu", "bf16").amp_dtype
    torch.bfloat16
"""

from __future__ import annotations

import atexit
import contextlib
import os
import re
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import Tensor

from archtools.errors import ArchtoolsError, ArchtoolsFailure

AMP_DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16}
TORCHRUN_LINE = (
    "srun --ntasks-per-node 1 torchrun --nnodes $SLURM_NNODES --nproc_per_node GPUS_PER_NODE "
    "--rdzv_backend c10d --rdzv_endpoint $(scontrol show hostnames $SLURM_JOB_NODELIST | "
    "head -n 1):29500 -m archtools search ..."
)
"""The launch to use when the Slurm variables cannot be mapped (README: multi-node)."""


def _env_int(env: Mapping[str, str], name: str, default: int) -> int:
    value = env.get(name)
    try:
        return default if value is None else int(value)
    except ValueError:
        raise ArchtoolsError(f"environment variable {name}={value!r} is not an integer") from None


def first_host(nodelist: str) -> str | None:
    """The first host of a Slurm node list (``node[03-05,9],gpu1`` -> ``node03``).

    Example:
        >>> first_host("node[03-05,9],gpu1"), first_host("gpu7"), first_host("")
        ('node03', 'gpu7', None)
    """
    m = re.match(r"\s*([^,\[\s]+)(?:\[([^\]]+)\])?", nodelist)
    if m is None:
        return None
    prefix, ranges = m.group(1), m.group(2)
    if ranges is None:
        return prefix
    first = ranges.split(",")[0].split("-")[0]
    return prefix + first if first else None


def slurm_environment(env: Mapping[str, str]) -> dict[str, str]:
    """The ``torchrun`` variables of a Slurm task launched by ``srun`` without ``torchrun``.

    Returns an empty mapping when there is nothing to map (``RANK`` already set, not under
    Slurm, or a single task).

    Raises:
        ArchtoolsError: a multi-task ``srun`` whose rendezvous cannot be derived; the message
            gives the ``srun ... torchrun`` line to use.

    Example:
        >>> env = slurm_environment({"SLURM_PROCID": "1", "SLURM_NTASKS": "4", "SLURM_LOCALID": "1",
        ...                          "SLURM_JOB_NODELIST": "gpu[01-02]", "SLURM_JOB_ID": "1234"})
        >>> [env[k] for k in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT")]
        ['1', '4', '1', 'gpu01', '11234']
    """
    if "RANK" in env or "SLURM_PROCID" not in env:
        return {}
    ntasks = _env_int(env, "SLURM_NTASKS", 1)
    if ntasks <= 1:
        return {}
    missing = [n for n in ("SLURM_LOCALID",) if n not in env]
    addr = env.get("MASTER_ADDR") or first_host(
        env.get("SLURM_JOB_NODELIST", env.get("SLURM_NODELIST", ""))
    )
    port = env.get("MASTER_PORT")
    if port is None and "SLURM_JOB_ID" in env:
        port = str(10000 + _env_int(env, "SLURM_JOB_ID", 0) % 20000)
    if addr is None:
        missing.append("MASTER_ADDR (or SLURM_JOB_NODELIST)")
    if port is None:
        missing.append("MASTER_PORT (or SLURM_JOB_ID)")
    if missing:
        raise ArchtoolsError(
            f"srun started {ntasks} tasks without torchrun and {', '.join(missing)} is not set: "
            f"launch with `{TORCHRUN_LINE}`",
            where="environment",
        )
    assert addr is not None and port is not None
    return {
        "RANK": str(_env_int(env, "SLURM_PROCID", 0)),
        "WORLD_SIZE": str(ntasks),
        "LOCAL_RANK": str(_env_int(env, "SLURM_LOCALID", 0)),
        "MASTER_ADDR": addr,
        "MASTER_PORT": port,
    }


def _amp_mode(amp: str, device: torch.device) -> str:
    if amp == "auto":
        if device.type != "cuda":
            return "off"
        return "bf16" if torch.cuda.is_bf16_supported() else "fp16"
    if amp == "fp16" and device.type != "cuda":
        raise ArchtoolsError("amp 'fp16' needs CUDA (use bf16 or off on the CPU)", where="amp")
    if amp not in ("bf16", "fp16", "off"):
        raise ArchtoolsError(f"amp must be auto, bf16, fp16 or off, got {amp!r}", where="amp")
    return amp


def _destroy_group() -> None:
    """Destroy the process group at exit (:meth:`Runtime.close` keeps it)."""
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


@dataclass
class Runtime:
    """Device, AMP and process group of a run.

    Attributes:
        device: the torch device of this process.
        amp: ``bf16``, ``fp16`` or ``off`` (resolved from the config's ``auto``).
        rank: this process's rank (0 without a process group).
        world: number of processes.
        distributed: whether a process group was joined (by :meth:`create`).
    """

    device: torch.device
    amp: str = "off"
    rank: int = 0
    world: int = 1
    distributed: bool = False

    @classmethod
    def create(cls, device: str = "auto", amp: str = "auto") -> Runtime:
        """Resolve the device and AMP, and join the process group of ``torchrun`` (or ``srun``).

        Raises:
            ArchtoolsError: ``cuda`` asked for but absent, ``fp16`` without CUDA, or an ``srun``
                launch that cannot be mapped.
        """
        cuda = torch.cuda.is_available()
        if device == "cuda" and not cuda:
            raise ArchtoolsError(
                "device 'cuda' asked for, but CUDA is not available", where="device"
            )
        use_cuda = device == "cuda" or (device == "auto" and cuda)
        os.environ.update(slurm_environment(os.environ))
        world = _env_int(os.environ, "WORLD_SIZE", 1) if "RANK" in os.environ else 1
        rank = _env_int(os.environ, "RANK", 0) if world > 1 else 0
        dev = torch.device("cpu")
        if use_cuda:  # a task bound to one GPU (srun --gpus-per-task 1) sees it as cuda:0
            local = _env_int(os.environ, "LOCAL_RANK", 0) if world > 1 else 0
            dev = torch.device("cuda", local % max(1, torch.cuda.device_count()))
            torch.cuda.set_device(dev)
        mode = _amp_mode(amp, dev)
        joined = False
        if world > 1 and not dist.is_initialized():
            dist.init_process_group(backend="nccl" if use_cuda else "gloo")
            atexit.register(_destroy_group)
            joined = True
        return cls(dev, mode, rank, world, joined)

    @property
    def is_main(self) -> bool:
        """True on rank 0 (the process that writes files)."""
        return self.rank == 0

    @property
    def amp_dtype(self) -> torch.dtype | None:
        """The autocast dtype (None without AMP)."""
        return AMP_DTYPES.get(self.amp)

    @contextlib.contextmanager
    def autocast(self) -> Iterator[None]:
        """``torch.autocast`` to the AMP dtype when AMP is on; nothing otherwise."""
        dtype = self.amp_dtype
        if dtype is None:
            yield
            return
        with torch.autocast(device_type=self.device.type, dtype=dtype):
            yield

    def grad_scaler(self) -> torch.amp.GradScaler:
        """A dynamic loss scaler, enabled for fp16 only (bf16 has float32's range)."""
        return torch.amp.GradScaler(self.device.type, enabled=self.amp == "fp16")

    def barrier(self) -> None:
        """Wait for every rank (no-op in a single process)."""
        if self.world > 1:
            dist.barrier()

    def any_rank(self, flag: bool) -> bool:
        """True when ``flag`` is True on any rank (a collective)."""
        if self.world == 1:
            return flag
        t = torch.tensor([1.0 if flag else 0.0], device=self.device)
        dist.all_reduce(t, op=dist.ReduceOp.MAX)
        return bool(t.item() > 0)

    def mean_(self, tensors: Sequence[Tensor]) -> None:
        """Average tensors over the ranks in place, in one flat all-reduce (a collective)."""
        if self.world == 1 or not tensors:
            return
        flat = torch.cat([t.reshape(-1) for t in tensors])
        dist.all_reduce(flat)
        flat /= self.world
        offset = 0
        for t in tensors:
            n = t.numel()
            t.copy_(flat[offset : offset + n].view_as(t))
            offset += n

    def gather_objects(self, obj: object) -> list[object]:
        """Every rank's ``obj``, in rank order (a collective; ``[obj]`` in one process)."""
        if self.world == 1:
            return [obj]
        out: list[object] = [None] * self.world
        dist.all_gather_object(out, obj)
        return out

    def check_same(self, tensors: Sequence[Tensor], what: str) -> float:
        """Compare tensors across ranks exactly (a collective); return the largest difference.

        Raises:
            ArchtoolsFailure: when any rank holds different values.
        """
        if self.world == 1:
            return 0.0
        flat = torch.cat([t.detach().reshape(-1).float() for t in tensors]).to(self.device)
        gathered = [torch.empty_like(flat) for _ in range(self.world)]
        dist.all_gather(gathered, flat)
        diff = max(float((g - gathered[0]).abs().max()) for g in gathered)
        if diff != 0.0:
            raise ArchtoolsFailure(
                f"{what} differ across the {self.world} ranks (largest difference {diff:.3g})"
            )
        return diff

    def close(self) -> None:
        """Done with this runtime: its ranks meet once more; the process group stays.

        The group this runtime joined is kept for the process's later runs and destroyed at
        exit: a study's run is a search and then a training in one process, and destroying a
        group to create the next on the same rendezvous port races (a rank that comes first
        can join the old store while rank 0 builds the new one: both wait for ever).
        """
        if self.distributed and dist.is_initialized():
            dist.barrier()
            self.distributed = False
