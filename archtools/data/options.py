"""The ``data:`` block of a search or training config: where the data are, how they are read.

One block for ``archtools search`` and ``archtools train`` (``--data DIR --layout NAME`` and the
other flags fill it)::

    data:
      dir: lm                  # the data directory (none: synthetic scenes made in memory)
      layout: bop              # synthetic | folder | bop | speedplus (archtools.data.layouts)
      object: 1                # BOP: one object id, or a list (none: every object of the split)
      split: test              # BOP split folder / SPEED+ split JSON / folder annotation file
      val_split: null          # the layout's own validation set (SPEED+: validation); else
                               # a seeded hold-out of val_fraction of the train split
      subset: 0.333            # keep this seeded share of each split (the paper's SPEED+ proxy)
      on_error: stop           # a bad item stops the run; skip: counted, reported, replaced
      num_workers: 2           # DataLoader worker processes
      pin_memory: null         # none: on with CUDA
      persistent_workers: true
      cache_mb: 4096           # per process: decoded input images kept as uint8 up to this
      augment: {...}           # AugmentConfig: training split only

A plain string is the older form: ``synthetic``, or a folder of images with ``keypoints.json``.
The seeds of the subset and the hold-out are the config's ``data_seed``; augmentation draws
from the run's ``seed`` (:mod:`archtools.data.augment`).

Example:
    >>> DataConfig.model_validate("synthetic").layout, DataConfig.model_validate("imgs").layout
    ('synthetic', 'folder')
    >>> d = DataConfig(dir="lm", layout="bop", object=1)
    >>> d.object_ids, d.augment_on(), d.domain_gap_on()
    ([1], True, False)
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

LAYOUT_NAMES = ("synthetic", "folder", "bop", "speedplus")
"""The layouts a search or training run reads (the keys of :data:`archtools.data.LAYOUTS`)."""
RUNTIME_DATA_KEYS = frozenset({"num_workers", "pin_memory", "persistent_workers", "cache_mb"})
"""``data`` keys a resumed run may change: they change speed and memory, not the batches."""


class AugmentConfig(BaseModel):
    """Training-time augmentation (:mod:`archtools.data.augment`); a magnitude of 0 turns it off.

    ``enabled``, ``geometric``, ``photometric`` and ``domain_gap`` switch whole families;
    ``None`` means the layout's default: augmentation on for real data (folder, bop, speedplus)
    and off for the synthetic scenes, the domain-gap family on for SPEED+ only.
    """

    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    enabled: bool | None = None
    geometric: bool = True
    scale: float = Field(0.25, ge=0, lt=1, description="crop zoom factor in 1 +- scale")
    shift: float = Field(0.1, ge=0, le=0.5, description="crop shift, share of the side")
    rotate: float = Field(30.0, ge=0, le=180, description="in-plane rotation, +- degrees")
    photometric: bool = True
    brightness: float = Field(0.25, ge=0, le=1, description="added, share of full range")
    contrast: float = Field(0.25, ge=0, lt=1, description="factor in 1 +- contrast")
    saturation: float = Field(0.25, ge=0, le=1, description="factor in 1 +- saturation")
    hue: float = Field(10.0, ge=0, le=180, description="hue shift, +- degrees")
    noise: float = Field(0.03, ge=0, le=0.5, description="Gaussian noise std, share of range")
    blur: float = Field(1.0, ge=0, le=10, description="Gaussian blur sigma up to this")
    blur_p: float = Field(0.3, ge=0, le=1, description="probability of a blur")
    domain_gap: bool | None = None
    erase_p: float = Field(0.5, ge=0, le=1, description="probability of random erasing")
    flare_p: float = Field(0.3, ge=0, le=1, description="probability of a sun-flare glare")
    style_p: float = Field(0.5, ge=0, le=1, description="probability of a style-like colour map")


class DataConfig(BaseModel):
    """The ``data`` block (see the module docstring)."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    dir: str | None = Field(None, description="data directory (none: synthetic in memory)")
    layout: Literal["synthetic", "folder", "bop", "speedplus"] = "synthetic"
    object: int | list[int] | None = Field(None, description="BOP object id(s); none: all")
    split: str | None = Field(None, description="split folder / JSON / annotation file")
    val_split: str | None = Field(None, description="the layout's validation set")
    subset: float = Field(1.0, gt=0, le=1, description="seeded share of each split kept")
    on_error: Literal["stop", "skip"] = "stop"
    num_workers: int = Field(0, ge=0, description="DataLoader worker processes")
    pin_memory: bool | None = Field(None, description="none: on with CUDA")
    persistent_workers: bool = True
    cache_mb: int = Field(4096, ge=0, description="uint8 image cache per process, MiB")
    augment: AugmentConfig = Field(default_factory=lambda: AugmentConfig.model_validate({}))

    @model_validator(mode="before")
    @classmethod
    def _from_string(cls, data: Any) -> Any:
        data = as_block(data)
        if isinstance(data, dict) and data.get("dir") is not None and "layout" not in data:
            return {**data, "layout": "folder"}
        return data

    @field_validator("object")
    @classmethod
    def _objects(cls, v: int | list[int] | None) -> int | list[int] | None:
        ids = [v] if isinstance(v, int) else (v or [])
        if any(i < 1 for i in ids):
            raise ValueError(f"BOP object ids are >= 1, got {v}")
        return v

    @model_validator(mode="after")
    def _check(self) -> DataConfig:
        if self.layout != "synthetic" and self.dir is None:
            raise ValueError(f"layout {self.layout!r} needs a data directory (data.dir, --data)")
        if self.object is not None and self.layout != "bop":
            raise ValueError(f"data.object selects BOP objects; the layout is {self.layout!r}")
        return self

    @property
    def object_ids(self) -> list[int] | None:
        """The BOP objects to keep (None = all)."""
        if self.object is None:
            return None
        return [self.object] if isinstance(self.object, int) else list(self.object)

    @property
    def in_memory(self) -> bool:
        """The synthetic scenes generated from ``train_size`` / ``val_size`` (no directory)."""
        return self.layout == "synthetic" and self.dir is None

    def augment_on(self) -> bool:
        """Whether the training split is augmented at all."""
        on = self.augment.enabled
        return self.layout != "synthetic" if on is None else on

    def domain_gap_on(self) -> bool:
        """Whether the domain-gap family (erasing, glare, style) is on."""
        on = self.augment.domain_gap
        return self.layout == "speedplus" if on is None else on


def as_block(value: Any) -> Any:
    """A ``data`` value in mapping form (the older string form converted); others unchanged.

    Example:
        >>> as_block("imgs"), as_block({"layout": "bop"})
        ({'dir': 'imgs'}, {'layout': 'bop'})
    """
    if isinstance(value, str):
        return {"layout": "synthetic"} if value == "synthetic" else {"dir": value}
    return value


def merge_blocks(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """``base`` updated by ``over``, nested mappings merged key by key (``data.augment.*``).

    Example:
        >>> merge_blocks({"a": 1, "d": {"x": 1, "y": {"p": 1}}}, {"d": {"y": {"q": 2}}})
        {'a': 1, 'd': {'x': 1, 'y': {'p': 1, 'q': 2}}}
    """
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge_blocks(out[key], value)
        else:
            out[key] = value
    return out
