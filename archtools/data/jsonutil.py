"""Reading annotation JSON with errors that name the file and the JSON path.

Every fault becomes an :class:`~archtools.errors.ArchtoolsError` whose ``where`` is
``"<file>: <json path>"`` (or ``"<file>:<line>:<col>"`` for a syntax error), e.g.
``"scene_gt.json: $["0"][1].cam_R_m2c: expected 9 numbers, got 8"``.

Example:
    >>> doc = JsonDoc("ann.json", {"images": [{"keypoints": [[1, 2]]}]})
    >>> img = doc.root.index("images", 0)
    >>> img.path, img.get("keypoints").array((-1, 2)).shape
    ('$.images[0]', (1, 2))
    >>> try:
    ...     img.get("file")
    ... except Exception as e:
    ...     print(e)
    ann.json: $.images[0]: missing key 'file'
"""

from __future__ import annotations

import json
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from archtools.errors import ArchtoolsError
from archtools.io import loads_json, read_text_file

_IDENT = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def child_path(path: str, key: str | int) -> str:
    """JSON path of ``key`` below ``path`` (``$.a``, ``$["0"]``, ``$.a[3]``)."""
    if isinstance(key, int):
        return f"{path}[{key}]"
    return f"{path}.{key}" if _IDENT.match(key) else f"{path}[{json.dumps(key)}]"


@dataclass(frozen=True)
class JsonNode:
    """A value inside a JSON document, with its file and path for error messages."""

    file: str
    path: str
    value: Any

    def fail(self, message: str) -> ArchtoolsError:
        """An error naming this node."""
        return ArchtoolsError(message, where=f"{self.file}: {self.path}")

    def _kind(self) -> str:
        return type(self.value).__name__.replace("dict", "object").replace("list", "array")

    def get(self, key: str, default: Any = ...) -> JsonNode:
        """The member ``key`` of an object (an error if missing, unless ``default`` is given)."""
        if not isinstance(self.value, dict):
            raise self.fail(f"expected an object, got {self._kind()}")
        if key not in self.value:
            if default is ...:
                raise self.fail(f"missing key {key!r}")
            return JsonNode(self.file, child_path(self.path, key), default)
        return JsonNode(self.file, child_path(self.path, key), self.value[key])

    def has(self, key: str) -> bool:
        """True when this is an object holding ``key``."""
        return isinstance(self.value, dict) and key in self.value

    def index(self, key: str, i: int) -> JsonNode:
        """Shorthand for ``get(key).items()[i]``."""
        return self.get(key).items()[i]

    def items(self) -> list[JsonNode]:
        """The elements of an array."""
        if not isinstance(self.value, list):
            raise self.fail(f"expected an array, got {self._kind()}")
        return [JsonNode(self.file, child_path(self.path, i), v) for i, v in enumerate(self.value)]

    def members(self) -> list[tuple[str, JsonNode]]:
        """The (key, node) pairs of an object, in file order."""
        if not isinstance(self.value, dict):
            raise self.fail(f"expected an object, got {self._kind()}")
        items = self.value.items()
        return [(k, JsonNode(self.file, child_path(self.path, k), v)) for k, v in items]

    def string(self) -> str:
        """The value as a non-empty string."""
        if not isinstance(self.value, str) or not self.value:
            raise self.fail(f"expected a non-empty string, got {self.value!r}")
        return self.value

    def integer(self, minimum: int | None = None) -> int:
        """The value as an integer (not a bool), at least ``minimum``."""
        v = self.value
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.fail(f"expected an integer, got {v!r}")
        if minimum is not None and v < minimum:
            raise self.fail(f"expected an integer >= {minimum}, got {v}")
        return v

    def number(self) -> float:
        """The value as a finite number."""
        v = self.value
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise self.fail(f"expected a finite number, got {v!r}")
        return float(v)

    def array(self, shape: tuple[int, ...]) -> np.ndarray:
        """The value (nested arrays of numbers) as a finite float64 array of ``shape``.

        One ``-1`` in ``shape`` is allowed; the values may also come flat (e.g. 9 numbers for
        a 3x3 matrix, as BOP writes them).
        """
        try:
            arr = np.asarray(self.value, dtype=np.float64)
        except (TypeError, ValueError):
            raise self.fail("expected numbers (nested arrays of numbers)") from None
        if isinstance(self.value, (bool, str)) or arr.dtype == object:
            raise self.fail("expected numbers (nested arrays of numbers)")
        want = "x".join("N" if s == -1 else str(s) for s in shape)
        if arr.ndim == len(shape):
            ok = all(s in (-1, a) for s, a in zip(shape, arr.shape, strict=True))
        else:  # flat numbers for a fixed shape, e.g. 9 for a 3x3 matrix
            ok = arr.ndim == 1 and -1 not in shape and arr.size == math.prod(shape)
        if not ok:
            got = "x".join(str(a) for a in arr.shape) or "a scalar"
            raise self.fail(f"expected an array of shape {want}, got {got}")
        if not np.all(np.isfinite(arr)):
            raise self.fail("values must be finite numbers")
        return arr.reshape(shape)


@dataclass(frozen=True)
class JsonDoc:
    """A parsed JSON file."""

    file: str
    data: Any

    @property
    def root(self) -> JsonNode:
        """The document's top-level value (path ``$``)."""
        return JsonNode(self.file, "$", self.data)


def load_json(path: str | os.PathLike[str], what: str = "annotation file") -> JsonDoc:
    """Parse a JSON file with the bounds of specs; every refusal names the file.

    Only a regular file is read, up to :func:`~archtools.io.max_read_bytes` (64 MiB unless
    ``$ARCHTOOLS_MAX_SPEC_BYTES`` says), strictly and with nesting and integer length bounded
    (:func:`~archtools.io.loads_json`: duplicate keys, ``NaN``, more than
    :data:`~archtools.io.MAX_INT_DIGITS` digits, deeper than
    :data:`~archtools.io.MAX_JSON_DEPTH` levels are refused).

    Example:
        >>> import tempfile, pathlib
        >>> p = pathlib.Path(tempfile.mkdtemp()) / "scene_gt.json"
        >>> _ = p.write_text("[" * 100 + "]" * 100)
        >>> try:
        ...     load_json(p)
        ... except ArchtoolsError as err:
        ...     print(err.where.endswith("scene_gt.json: $[0][0][0][0][0][0][0][0][0]...[0]"))
        True
    """
    p = Path(path)
    if not p.exists():
        raise ArchtoolsError(f"{what} not found", where=str(p))
    return JsonDoc(str(p), loads_json(read_text_file(p, what), str(p), constants=True))


def read_image_rgb(path: Path, where: str) -> np.ndarray:
    """Read an image file as ``(H, W, 3)`` uint8 RGB; ``where`` names the annotation entry."""
    import cv2

    if not path.is_file():
        raise ArchtoolsError(f"image file not found: {path}", where=where)
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ArchtoolsError(f"cannot decode image file: {path}", where=where)
    return np.ascontiguousarray(img[:, :, ::-1])
