"""The ``cluster:`` block of a study config: the resources of each run on a SLURM cluster.

.. code-block:: yaml

    cluster:
      partition: gpu
      account: myproject
      qos: normal
      time_limit: "12:00:00"      # Slurm's forms: M, M:S, H:M:S, D-H, D-H:M, D-H:M:S
      gpus_per_run: 1             # > 1: one task per GPU, the search under DDP
      cpus_per_run: 8
      mem_gb: 32
      array_parallelism: 6        # runs of the array at once (sbatch --array=0-N%6)
      sbatch: ["--constraint=a100"]            # extra #SBATCH lines
      setup: ["module load cuda/12.1", "source ~/venvs/archtools/bin/activate"]
      max_requeues: 3             # preemptions / time limits survived per run
      signal_delay_s: 120         # USR2 this long before the time limit

Every key is checked when the config is read (an unknown key, a negative count, a time limit
that does not parse are refused naming the key), so nothing is submitted from a bad block;
``archtools study --backend slurm`` flags override single keys (:meth:`ClusterSettings.override`).

Example:
    >>> c = ClusterSettings.model_validate({"time_limit": "1-02:30", "gpus_per_run": 2})
    >>> c.timeout_min, c.tasks_per_run, c.cpus_per_task
    (1590, 2, 2)
    >>> ClusterSettings.model_validate({"sbatch": ["#SBATCH --constraint=a100", "--exclusive"]}
    ...                                ).extra_parameters()
    {'constraint': 'a100', 'exclusive': True}
"""

from __future__ import annotations

import re
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from archtools.errors import ArchtoolsError

_TIME = re.compile(r"^(?:(\d+)-)?(\d+)(?::(\d+))?(?::(\d+))?$")
_SBATCH = re.compile(r"^(?:#SBATCH\s+)?--([a-z][a-z0-9-]*)(?:[=\s]\s*(.+))?$")
SET_BY_ARCHTOOLS = {
    "array": "array_parallelism",
    "partition": "partition",
    "account": "account",
    "qos": "qos",
    "time": "time_limit",
    "t": "time_limit",
    "gpus-per-node": "gpus_per_run",
    "gres": "gpus_per_run",
    "cpus-per-task": "cpus_per_run",
    "ntasks-per-node": "gpus_per_run",
    "mem": "mem_gb",
    "signal": "signal_delay_s",
    "output": None,
    "error": None,
    "open-mode": None,
    "job-name": None,
}
"""sbatch options archtools sets itself: an extra line giving one is refused (the key to use)."""


def parse_time_limit(text: str) -> int:
    """Minutes of a Slurm time limit (``M``, ``M:S``, ``H:M:S``, ``D-H``, ``D-H:M``, ``D-H:M:S``).

    Seconds are rounded up to a whole minute (submitit's unit).

    Raises:
        ValueError: a string in none of those forms, or a limit of zero.

    Example:
        >>> [parse_time_limit(t) for t in ("90", "30:30", "12:00:00", "2-0", "1-1:1:1")]
        [90, 31, 720, 2880, 1502]
    """
    m = _TIME.match(str(text).strip())
    if m is None:
        raise ValueError(
            f"cannot parse time limit {text!r} (Slurm's forms: M, M:S, H:M:S, D-H, D-H:M, D-H:M:S)"
        )
    days, a, b, c = m.groups()
    parts = [int(a)] + [int(x) for x in (b, c) if x is not None]
    if days is not None:  # D-H[:M[:S]]
        h, mi, s = [*parts, 0, 0][:3]
        seconds = ((int(days) * 24 + h) * 60 + mi) * 60 + s
    elif len(parts) == 1:  # M
        seconds = parts[0] * 60
    elif len(parts) == 2:  # M:S
        seconds = parts[0] * 60 + parts[1]
    else:  # H:M:S
        seconds = (parts[0] * 60 + parts[1]) * 60 + parts[2]
    if seconds <= 0:
        raise ValueError(f"time limit {text!r} is zero")
    return -(-seconds // 60)


def parse_sbatch_line(line: str) -> tuple[str, str | bool]:
    """``(option, value)`` of an extra sbatch line (``--constraint=a100``, ``--exclusive``).

    Raises:
        ValueError: not an ``--option[=value]`` line, or an option archtools sets itself.

    Example:
        >>> parse_sbatch_line("#SBATCH --mail-type END"), parse_sbatch_line("--exclusive")
        (('mail-type', 'END'), ('exclusive', True))
    """
    m = _SBATCH.match(line.strip())
    if m is None:
        raise ValueError(f"not an sbatch option line (--option=value): {line!r}")
    key, value = m.group(1), m.group(2)
    if key in SET_BY_ARCHTOOLS:
        use = SET_BY_ARCHTOOLS[key]
        hint = f"use cluster.{use}" if use else "archtools sets it"
        raise ValueError(f"--{key} is set by archtools ({hint}): {line!r}")
    return key, (value.strip() if value is not None else True)


class ClusterSettings(BaseModel):
    """The resources of each run of a study on SLURM (see the module docstring)."""

    model_config = ConfigDict(extra="forbid")

    partition: str | None = None
    account: str | None = None
    qos: str | None = None
    time_limit: str = Field("24:00:00", description="per run, in Slurm's forms")
    gpus_per_run: int = Field(0, ge=0, description="> 1: one task per GPU (DDP)")
    cpus_per_run: int = Field(4, ge=1)
    mem_gb: float | None = Field(None, gt=0)
    array_parallelism: int = Field(32, ge=1, description="array tasks running at once")
    sbatch: list[str] = Field(default_factory=list, description="extra #SBATCH option lines")
    setup: list[str] = Field(default_factory=list, description="shell lines before the run")
    max_requeues: int = Field(3, ge=0, description="requeues after preemption or time limit")
    signal_delay_s: int = Field(120, ge=1, description="USR2 this long before the time limit")

    @field_validator("time_limit", mode="before")
    @classmethod
    def _time_limit(cls, v: Any) -> str:
        text = str(v)
        parse_time_limit(text)
        return text

    @field_validator("sbatch")
    @classmethod
    def _sbatch(cls, v: list[str]) -> list[str]:
        for i, line in enumerate(v):
            try:
                parse_sbatch_line(line)
            except ValueError as exc:
                raise ValueError(f"line {i}: {exc}") from None
        return v

    @property
    def timeout_min(self) -> int:
        """The time limit in minutes."""
        return parse_time_limit(self.time_limit)

    @property
    def tasks_per_run(self) -> int:
        """Tasks of a run's job: one per GPU (each a DDP rank), one without GPUs."""
        return max(1, self.gpus_per_run)

    @property
    def cpus_per_task(self) -> int:
        """CPUs of each task: ``cpus_per_run`` shared by the tasks (at least one each)."""
        return max(1, self.cpus_per_run // self.tasks_per_run)

    def extra_parameters(self) -> dict[str, str | bool]:
        """The extra sbatch lines as submitit's ``additional_parameters``."""
        return dict(parse_sbatch_line(line) for line in self.sbatch)

    def override(self, **changes: Any) -> ClusterSettings:
        """A copy with the given keys changed (None: unchanged), checked like the config.

        Raises:
            ArchtoolsError: a bad value, naming the key.

        Example:
            >>> ClusterSettings().override(partition="a100", time_limit=None).partition
            'a100'
        """
        given = {k: v for k, v in changes.items() if v is not None}
        try:
            return ClusterSettings.model_validate({**self.model_dump(), **given})
        except ValidationError as exc:
            err = exc.errors()[0]
            loc = ".".join(str(x) for x in err["loc"])
            msg = str(err["msg"]).removeprefix("Value error, ")
            raise ArchtoolsError(f"study key 'cluster.{loc}': {msg}", where="flags") from None
