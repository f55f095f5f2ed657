"""A discrete architecture as plain data: 16 layer masks and a fusion index (SPEC section 6).

A layer mask is a 19-bit integer, bit i set = candidate i selected (1 .. 2**19 - 1).

Example:
    >>> a = Arch(masks=(0x10,) + (FULL_MASK,) * 15, fusion=3)
    >>> a.compact_id()[:30]
    'fpgnas-v1:3:00010.7ffff.7ffff.'
    >>> Arch.from_compact_id(a.compact_id()) == a
    True
    >>> a.layer_names(0)
    ('k3_e6_g3',)
"""

from __future__ import annotations

from dataclasses import dataclass

from archtools.errors import ArchtoolsError
from archtools.space.candidates import (
    CANDIDATE_NAMES,
    FULL_MASK,
    FUSION_NAMES,
    NUM_CANDIDATES,
    NUM_FUSIONS,
    get_candidate,
)
from archtools.space.macro import NUM_LAYERS, SPACE_ID

MASK_HEX_DIGITS = 5


def mask_from_names(names: list[str] | tuple[str, ...], where: str | None = None) -> int:
    """The 19-bit mask of a set of candidate names.

    Example:
        >>> mask_from_names(["k3_e1_g5", "skip"]) == (1 << 1) | (1 << 18)
        True
    """
    mask = 0
    for j, n in enumerate(names):
        mask |= 1 << get_candidate(n, where=f"{where}[{j}]" if where else None).index
    return mask


def names_from_mask(mask: int) -> tuple[str, ...]:
    """Candidate names of a mask, in canonical order.

    Example:
        >>> names_from_mask(0b101)
        ('k3_e1_g3', 'k3_e3_g3')
    """
    check_mask(mask)
    return tuple(CANDIDATE_NAMES[i] for i in range(NUM_CANDIDATES) if mask >> i & 1)


def check_mask(mask: int, where: str | None = None) -> int:
    """Validate a layer mask (1 .. 2**19 - 1)."""
    if isinstance(mask, bool) or not isinstance(mask, int) or not 1 <= mask <= FULL_MASK:
        raise ArchtoolsError(
            f"layer mask must be an integer in 1..{FULL_MASK}, got {mask!r}", where
        )
    return mask


@dataclass(frozen=True)
class Arch:
    """A discrete architecture of ``fpgnas-v1``.

    Attributes:
        masks: 16 layer masks.
        fusion: fusion index 0..3.
    """

    masks: tuple[int, ...]
    fusion: int

    def __post_init__(self) -> None:
        if len(self.masks) != NUM_LAYERS:
            raise ArchtoolsError(f"expected {NUM_LAYERS} layer masks, got {len(self.masks)}")
        for i, m in enumerate(self.masks):
            check_mask(m, where=f"layer {i}")
        if isinstance(self.fusion, bool) or not 0 <= self.fusion < NUM_FUSIONS:
            raise ArchtoolsError(
                f"fusion index must be in 0..{NUM_FUSIONS - 1}, got {self.fusion!r}"
            )

    @property
    def fusion_name(self) -> str:
        """Name of the fusion."""
        return FUSION_NAMES[self.fusion]

    def layer_names(self, layer: int) -> tuple[str, ...]:
        """Selected candidate names of one layer, canonical order."""
        return names_from_mask(self.masks[layer])

    def compact_id(self) -> str:
        """``fpgnas-v1:F:mmmmm.mmmmm....`` (SPEC section 6)."""
        body = ".".join(f"{m:0{MASK_HEX_DIGITS}x}" for m in self.masks)
        return f"{SPACE_ID}:{self.fusion}:{body}"

    @classmethod
    def from_compact_id(cls, text: str) -> Arch:
        """Parse a compact id; errors name the faulty part."""
        parts = text.strip().split(":")
        if len(parts) != 3:
            raise ArchtoolsError(f"bad compact id {text!r}: expected '{SPACE_ID}:F:m.m....'")
        space, f, body = parts
        if space != SPACE_ID:
            raise ArchtoolsError(f"unknown space {space!r} in compact id (expected {SPACE_ID!r})")
        if f not in [str(i) for i in range(NUM_FUSIONS)]:  # canonical ASCII digits only
            raise ArchtoolsError(f"bad fusion {f!r} in compact id: expected 0..{NUM_FUSIONS - 1}")
        hexes = body.split(".")
        if len(hexes) != NUM_LAYERS:
            raise ArchtoolsError(f"compact id has {len(hexes)} layer masks, expected {NUM_LAYERS}")
        masks = []
        for i, h in enumerate(hexes):
            if len(h) != MASK_HEX_DIGITS or any(c not in "0123456789abcdef" for c in h):
                raise ArchtoolsError(
                    f"bad mask {h!r} for layer {i} in compact id: expected "
                    f"{MASK_HEX_DIGITS} lower-case hex digits"
                )
            masks.append(check_mask(int(h, 16), where=f"compact id layer {i}"))
        return cls(tuple(masks), int(f))
