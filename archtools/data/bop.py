"""A reader for the BOP layout (LINEMOD and the other BOP data sets), with crop-around-object.

Layout read (https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md)::

    ROOT/models/models_info.json        {"1": {"diameter": 102.1, "min_x": ..., "size_x": ...,
                                                "symmetries_discrete": [...]}, ...}
    ROOT/models/obj_000001.ply          ASCII or binary PLY (vertices in mm)
    ROOT/SPLIT/000001/scene_gt.json     {"0": [{"cam_R_m2c": [9], "cam_t_m2c": [3], "obj_id": 1}]}
    ROOT/SPLIT/000001/scene_camera.json {"0": {"cam_K": [9], ...}}
    ROOT/SPLIT/000001/scene_gt_info.json (optional) {"0": [{"bbox_obj": [x, y, w, h], ...}]}
    ROOT/SPLIT/000001/rgb/000000.png    (or .jpg)

One sample per annotated object instance. The image is cropped around the object and resized
to ``height x width``: the box is ``bbox_obj`` from ``scene_gt_info.json`` when there is one
(BOP's box of the whole projected object), else the box of the model's vertices projected with
the true pose; it is centred there, enlarged by ``crop_scale`` and given the network input's
aspect ratio (:meth:`archtools.geometry.Crop.around`). Both use the true pose, the usual
protocol when a detector is not part of what is measured. ``crop=False`` resizes the whole image.

An object is symmetric when ``models_info.json`` lists ``symmetries_discrete`` or
``symmetries_continuous`` for it (ADD-S is used then). Its diameter is ``models_info``'s
``diameter``. 3D keypoints come from the model's vertices
(:func:`archtools.data.models.select_keypoints`); ADD(-S) uses at most ``max_model_points``
vertices (a fixed random subset; None = all). Units stay BOP's (mm).

Example:
    >>> sorted(k for k in BOP_FILES)
    ['camera', 'gt', 'gt_info', 'models_info']
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from archtools.data.jsonutil import JsonNode, load_json, read_image_rgb
from archtools.data.models import (
    KeypointMethod,
    ObjectModel,
    read_ply_vertices,
    select_keypoints,
    subsample,
)
from archtools.data.sample import Sample, SampleSequence, crop_around_points
from archtools.errors import ArchtoolsError
from archtools.geometry import Crop, inside_image, project
from archtools.space.macro import check_resolution

BOP_FILES = {
    "gt": "scene_gt.json",
    "camera": "scene_camera.json",
    "gt_info": "scene_gt_info.json",
    "models_info": "models_info.json",
}
_MODEL_DIRS = ("models", "models_eval")
_IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".tif")


@dataclass(frozen=True)
class _Instance:
    scene: str
    image_id: int
    image_path: Path
    obj_id: int
    R: np.ndarray
    t: np.ndarray
    K: np.ndarray
    bbox_xywh: np.ndarray | None
    where: str


def object_name(obj_id: int) -> str:
    """BOP's name of object ``obj_id``, e.g. ``obj_000001`` (the per-object metric key)."""
    return f"obj_{obj_id:06d}"


def _find_split(root: Path, split: str | None) -> Path:
    if split is not None:
        d = root / split
        if not d.is_dir():
            raise ArchtoolsError(f"split folder {split!r} not found", where=str(root))
        return d
    found = sorted(
        d.name for d in root.iterdir()
        if d.is_dir() and d.name not in _MODEL_DIRS and any(d.glob(f"*/{BOP_FILES['gt']}"))
    )  # fmt: skip
    if len(found) != 1:
        what = "no split folder holding */scene_gt.json" if not found else f"several splits {found}"
        raise ArchtoolsError(f"{what}: pass split=...", where=str(root))
    return root / found[0]


def _image_path(scene_dir: Path, image_id: int) -> Path | None:
    for ext in _IMAGE_EXTS:
        p = scene_dir / "rgb" / f"{image_id:06d}{ext}"
        if p.is_file():
            return p
    return None


class BopDataset(SampleSequence):
    """Object instances of a BOP data set, cropped and resized for the network.

    Args:
        root: the data set folder (holding ``models/`` and the split folders).
        height: network input height.
        width: network input width.
        keypoints: K.
        split: split folder (``test``, ``train``, ...); None = the only one there is.
        obj_ids: keep only these objects (None = all).
        scenes: keep only these scene folder names, e.g. ``["000001"]`` (None = all).
        crop: crop around the object (True) or resize the whole image.
        crop_scale: crop box size relative to the object's box.
        keypoint_method: ``auto``, ``bbox`` or ``fps``.
        max_model_points: vertices used for ADD(-S) (None = all).
        limit: keep only the first ``limit`` instances (None = all).

    Raises:
        ArchtoolsError: missing or malformed annotation files, models or images, naming the file
            and the JSON path.
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        height: int,
        width: int,
        keypoints: int = 9,
        split: str | None = None,
        obj_ids: Sequence[int] | None = None,
        scenes: Sequence[str] | None = None,
        crop: bool = True,
        crop_scale: float = 1.25,
        keypoint_method: KeypointMethod = "auto",
        max_model_points: int | None = 2000,
        limit: int | None = None,
    ) -> None:
        self.root = Path(root)
        self.height, self.width = check_resolution(height, width)
        self.crop, self.crop_scale = crop, float(crop_scale)
        if not self.root.is_dir():
            raise ArchtoolsError("BOP data set folder not found", where=str(self.root))
        self.split_dir = _find_split(self.root, split)
        wanted = None if obj_ids is None else {int(i) for i in obj_ids}
        scene_dirs = sorted(d for d in self.split_dir.iterdir() if (d / BOP_FILES["gt"]).is_file())
        if scenes is not None:
            keep = set(scenes)
            scene_dirs = [d for d in scene_dirs if d.name in keep]
        self._instances: list[_Instance] = []
        for d in scene_dirs:
            self._instances += self._read_scene(d, wanted)
        if limit is not None:
            self._instances = self._instances[:limit]
        used = sorted({i.obj_id for i in self._instances})
        self.objects = self._read_models(used, keypoints, keypoint_method, max_model_points)

    # -- annotations ---------------------------------------------------------------------------

    def _read_scene(self, scene_dir: Path, wanted: set[int] | None) -> list[_Instance]:
        gt = load_json(scene_dir / BOP_FILES["gt"]).root
        cams = load_json(scene_dir / BOP_FILES["camera"]).root
        info_path = scene_dir / BOP_FILES["gt_info"]
        info = load_json(info_path).root if info_path.is_file() else None
        out = []
        for key, annos in gt.members():
            image_id = _image_id(key, annos)
            cam = cams.get(key)
            K = cam.get("cam_K").array((3, 3))
            img = _image_path(scene_dir, image_id)
            if img is None:
                raise annos.fail(f"no image rgb/{image_id:06d}.png (or .jpg) in {scene_dir}")
            infos = info.get(key).items() if info is not None else None
            for j, a in enumerate(annos.items()):
                obj_id = a.get("obj_id").integer(minimum=1)
                if wanted is not None and obj_id not in wanted:
                    continue
                R = a.get("cam_R_m2c").array((3, 3))
                t = a.get("cam_t_m2c").array((3,))
                bbox = None
                if infos is not None:
                    if j >= len(infos):
                        raise info.get(key).fail(f"no entry {j} for {a.path} of {gt.file}")  # type: ignore[union-attr]
                    bnode = infos[j].get("bbox_obj")
                    bbox = bnode.array((4,))
                    if bbox[2] <= 0 or bbox[3] <= 0:
                        bbox = None  # BOP writes [-1, -1, -1, -1] for an object out of view
                where = f"{gt.file}: {a.path}"
                out.append(_Instance(scene_dir.name, image_id, img, obj_id, R, t, K, bbox, where))
        return out

    def _read_models(
        self,
        obj_ids: list[int],
        keypoints: int,
        method: KeypointMethod,
        max_points: int | None,
    ) -> dict[int, ObjectModel]:
        models_dir = next((self.root / m for m in _MODEL_DIRS if (self.root / m).is_dir()), None)
        if models_dir is None:
            raise ArchtoolsError("no models/ folder", where=str(self.root))
        info = load_json(models_dir / BOP_FILES["models_info"]).root
        out = {}
        for obj_id in obj_ids:
            node = info.get(str(obj_id))
            diameter = node.get("diameter").number()
            if diameter <= 0:
                raise node.get("diameter").fail(f"diameter must be > 0, got {diameter}")
            symmetric = node.has("symmetries_discrete") or node.has("symmetries_continuous")
            verts = read_ply_vertices(models_dir / f"{object_name(obj_id)}.ply")
            if len(verts) < keypoints:
                raise ArchtoolsError(
                    f"model has {len(verts)} vertices, fewer than K = {keypoints}",
                    where=str(models_dir / f"{object_name(obj_id)}.ply"),
                )
            out[obj_id] = ObjectModel(
                name=object_name(obj_id),
                keypoints_3d=select_keypoints(verts, keypoints, method),
                model_points=subsample(verts, max_points, seed=obj_id),
                diameter=diameter,
                symmetric=symmetric,
            )
        return out

    # -- samples -------------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self._instances)

    def source(self, index: int) -> str:
        """Where instance ``index`` is annotated: the ``scene_gt.json`` entry and its image."""
        inst = self._instances[index]
        return f"{inst.where} ({inst.image_path})"

    def _sample(self, index: int) -> Sample:
        inst = self._instances[index]
        model = self.objects[inst.obj_id]
        image = read_image_rgb(inst.image_path, inst.where)
        crop = self._crop(inst, model, image.shape[0], image.shape[1])
        kp = crop.from_original(project(model.keypoints_3d, inst.R, inst.t, inst.K))
        return Sample(
            image=crop.apply(image),
            keypoints_2d=kp,
            visibility=inside_image(kp, self.height, self.width),
            name=f"{inst.scene}/{inst.image_id:06d}/{model.name}",
            object_id=model.name,
            R=inst.R,
            t=inst.t,
            camera_matrix=inst.K,
            model=model,
            crop=crop,
        )

    def _crop(self, inst: _Instance, model: ObjectModel, img_h: int, img_w: int) -> Crop:
        if not self.crop:
            return Crop.full(img_h, img_w, self.height, self.width)
        if inst.bbox_xywh is not None:
            x, y, w, h = inst.bbox_xywh
            box = (x - 0.5, y - 0.5, x + w - 0.5, y + h - 0.5)
            return Crop.around(box, self.height, self.width, scale=self.crop_scale)
        px = project(model.model_points, inst.R, inst.t, inst.K)
        return crop_around_points(px, self.height, self.width, self.crop_scale)


def _image_id(key: str, node: JsonNode) -> int:
    try:
        i = int(key)
    except ValueError:
        raise node.fail(f"image id {key!r} is not an integer") from None
    if i < 0:
        raise node.fail(f"image id {key!r} is negative")
    return i
