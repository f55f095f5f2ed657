"""A generic keypoint data set: a folder of images and one keypoints JSON.

Format of ``DIR/keypoints.json`` (the name can be changed)::

    {
      "keypoints": 9,
      "images": [
        {"file": "img_000.png", "keypoints": [[x, y], ...], "visibility": [1, 1, 0, ...]},
        ...
      ]
    }

``keypoints`` is K; each image lists exactly K ``[x, y]`` pairs in that image's pixels (pixel
centres at integers: the top-left pixel's centre is ``[0, 0]``); ``file`` is relative to the
folder; ``visibility`` (optional, default all 1) marks keypoints that are annotated (0 = absent:
its heatmap target is all zero). With ``height`` and ``width`` every image is resized to that
size (keypoints follow, the :class:`~archtools.geometry.Crop` is kept in the sample).
Errors name the file and the JSON path, e.g. ``keypoints.json: $.images[3].keypoints: expected
an array of shape Nx2, got 9``.

Example:
    >>> import json, tempfile, pathlib
    >>> import cv2, numpy as np
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> _ = cv2.imwrite(str(d / "a.png"), np.zeros((40, 60, 3), np.uint8))
    >>> corners = [[0, 0], [59, 0], [0, 39], [59, 39]]
    >>> ann = {"keypoints": 4, "images": [{"file": "a.png", "keypoints": corners}]}
    >>> _ = (d / "keypoints.json").write_text(json.dumps(ann))
    >>> ds = FolderDataset(d, height=32, width=32)
    >>> s = ds[0]
    >>> s.image.shape, np.round(s.keypoints_2d[3], 3).tolist()
    ((32, 32, 3), [31.233, 31.1])
    >>> np.round(s.keypoints_original[3], 6).tolist()
    [59.0, 39.0]
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from archtools.data.jsonutil import JsonNode, load_json, read_image_rgb
from archtools.data.sample import Sample, SampleSequence
from archtools.errors import ArchtoolsError
from archtools.geometry import Crop, inside_image
from archtools.space.macro import check_resolution

ANNOTATION_NAME = "keypoints.json"


@dataclass(frozen=True)
class _Entry:
    file: Path
    keypoints: np.ndarray
    visibility: np.ndarray
    where: str


class FolderDataset(SampleSequence):
    """Images of a folder with their keypoints (format in the module docstring).

    Args:
        root: the folder.
        height: resize every image to this height (with ``width``); None keeps the sizes.
        width: resize width.
        annotations: the JSON file, relative to ``root`` (default ``keypoints.json``).

    Raises:
        ArchtoolsError: the JSON is missing or malformed, or a listed image file does not exist;
            the message names the file and the JSON path. Images are decoded when read.
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        height: int | None = None,
        width: int | None = None,
        annotations: str = ANNOTATION_NAME,
    ) -> None:
        self.root = Path(root)
        if (height is None) != (width is None):
            raise ArchtoolsError("give both height and width, or neither")
        if height is not None:
            check_resolution(height, width)
        self.size = None if height is None else (int(height), int(width))  # type: ignore[arg-type]
        if not self.root.is_dir():
            raise ArchtoolsError("data folder not found", where=str(self.root))
        doc = load_json(self.root / annotations, "keypoints annotation file")
        top = doc.root
        self.keypoints = top.get("keypoints").integer(minimum=1)
        self._entries = [self._entry(node) for node in top.get("images").items()]

    def _entry(self, node: JsonNode) -> _Entry:
        fnode = node.get("file")
        rel = fnode.string()
        path = self.root / rel
        if not path.is_file():
            raise fnode.fail(f"image file {rel!r} not found in {self.root}")
        knode = node.get("keypoints")
        kp = knode.array((-1, 2))
        if len(kp) != self.keypoints:
            raise knode.fail(f"expected {self.keypoints} keypoints ($.keypoints), got {len(kp)}")
        vis = np.ones(self.keypoints, dtype=bool)
        if node.has("visibility"):
            vnode = node.get("visibility")
            v = vnode.array((-1,))
            if len(v) != self.keypoints or not np.all(np.isin(v, (0, 1))):
                raise vnode.fail(f"expected {self.keypoints} values, each 0 or 1")
            vis = v.astype(bool)
        return _Entry(path, kp, vis, f"{fnode.file}: {node.path}")

    def __len__(self) -> int:
        return len(self._entries)

    def source(self, index: int) -> str:
        """Where image ``index`` is annotated: the JSON entry and the image file."""
        e = self._entries[index]
        return f"{e.where} ({e.file})"

    def _sample(self, index: int) -> Sample:
        e = self._entries[index]
        image = read_image_rgb(e.file, e.where)
        kp, crop = e.keypoints, None
        if self.size is not None:
            crop = Crop.full(image.shape[0], image.shape[1], *self.size)
            image = crop.apply(image)
            kp = crop.from_original(kp)
        vis = e.visibility & inside_image(kp, image.shape[0], image.shape[1])
        return Sample(image=image, keypoints_2d=kp, visibility=vis, name=e.file.name, crop=crop)
