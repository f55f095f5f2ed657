"""A synthetic keypoint data set that costs nothing to store: rendered from (seed, index).

The object is an irregular hexahedron (a box of random half-extents 3.5-7 cm whose corners are
moved by up to 15 % of them) with a different colour on each face, so that it has no symmetry.
It is fixed by the data set's ``seed``. Each scene ``index`` draws, from ``(seed, index)`` alone:
a uniformly random rotation; a distance at which the object spans 35-60 % of the shorter image
side, its centre in the middle 30 % of the image, redrawn until every keypoint falls inside the
image; a directional light with ambient term (per-face Lambertian shading); a background
(a two-colour gradient plus low-frequency noise) and pixel noise. The same arguments give the
same image on every run.

Camera: ``fx = fy = 2 min(H, W)``, principal point at the image centre ``((W-1)/2, (H-1)/2)``
(pixel centres at integers), no distortion. Units are metres. Keypoints: the 8 bounding-box
corners + centre of the model for K = 9 (the default), farthest-point samples otherwise
(:func:`archtools.data.models.select_keypoints`); visibility = inside the image (keypoints hidden
behind the object itself still count as visible, as in BB8/PVNet-style training).

A directory holding ``synthetic.json`` (``{"format": "archtools.synthetic/1", "seed": 0,
"n": 100, "height": 64, "width": 64, "keypoints": 9, "first": 2000000000}``; ``format``,
``keypoints``, ``seed`` and ``first`` optional) describes a data set of the ``n`` scenes
``first .. first + n - 1``: :func:`write_descriptor` writes it,
:meth:`SyntheticDataset.from_descriptor` reads it.

**Scene ranges.** The scenes of one ``seed`` are split by index so that nothing trains on a
scene it is judged on (:data:`SCENE_RANGES`): training draws from ``0 .. 999,999,999`` (the
first ``train_size`` scenes, or streamed ``0, 1, 2, ...`` in step order), validation from
``1,000,000,000 ..`` and testing (``archtools eval`` without ``--data``, the study's test
scenes) from ``2,000,000,000 ..``. Anyone can evaluate on unseen scenes with
``SyntheticDataset(n, H, W, first=SCENE_RANGES["test"])``.

Example:
    >>> ds = SyntheticDataset(n=4, height=64, width=64, seed=0)
    >>> s = ds[2]
    >>> s.image.shape, s.image.dtype.name, s.keypoints_2d.shape, bool(s.visibility.all())
    ((64, 64, 3), 'uint8', (9, 2), True)
    >>> bool((ds[2].image == s.image).all()), s.model.symmetric
    (True, False)
"""

from __future__ import annotations

import colorsys
import os
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from archtools.data.jsonutil import load_json
from archtools.data.models import ObjectModel, model_diameter, select_keypoints
from archtools.data.sample import Sample, SampleSequence
from archtools.errors import ArchtoolsError
from archtools.geometry import inside_image, project, quat_to_rotation, transform
from archtools.io import atomic_write_text
from archtools.space.macro import check_resolution

SYNTHETIC_FORMAT = "archtools.synthetic/1"
DESCRIPTOR_NAME = "synthetic.json"
OBJECT_ID = "hexahedron"
FOCAL_FACTOR = 2.0
"""Focal length in units of the shorter image side."""
MODEL_POINTS = 500
"""Model points (vertices + area-weighted surface samples) used by ADD(-S)."""
_HALF_EXTENT = (0.035, 0.07)
_JITTER = 0.15
_SPAN = (0.35, 0.60)
_CENTRE_BOX = (0.35, 0.65)
_POSE_TRIES = 200
SCENE_RANGES: dict[str, int] = {"train": 0, "val": 1_000_000_000, "test": 2_000_000_000}
"""The first scene index of each split (module docstring, "Scene ranges"); a split's scenes
lie below the next split's first index."""
SPLIT_SCENES = 1_000_000_000
"""Scenes in each range of :data:`SCENE_RANGES`."""
# Faces of the box whose corner i has x max if bit 2, y max if bit 1, z max if bit 0.
_FACES = np.array(
    [[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]]
)


@dataclass(frozen=True, eq=False)
class Hexahedron:
    """The rendered shape: 8 vertices, 12 outward-wound triangles, 6 face colours (RGB 0..255)."""

    vertices: np.ndarray
    triangles: np.ndarray
    triangle_face: np.ndarray
    face_colors: np.ndarray


def _rng(seed: int, *key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(entropy=seed, spawn_key=key))


@lru_cache(maxsize=32)
def make_object(seed: int, keypoints: int = 9) -> tuple[Hexahedron, ObjectModel]:
    """The data set's object, fixed by ``seed``: its shape and its :class:`ObjectModel`."""
    rng = _rng(seed, 0)
    half = rng.uniform(*_HALF_EXTENT, size=3)
    signs = np.array([[1 if i & b else -1 for b in (4, 2, 1)] for i in range(8)], float)
    verts = signs * half * (1 + rng.uniform(-_JITTER, _JITTER, size=(8, 3)))
    verts -= verts.mean(axis=0)
    centre = verts.mean(axis=0)
    tris, owner = [], []
    for f, (a, b, c, d) in enumerate(_FACES):
        for tri in ((a, b, c), (a, c, d)):
            p = verts[list(tri)]
            n = np.cross(p[1] - p[0], p[2] - p[0])
            tris.append(tri if n @ (p.mean(axis=0) - centre) > 0 else tri[::-1])
            owner.append(f)
    hues = (np.arange(6) / 6 + rng.uniform()) % 1.0
    rng.shuffle(hues)
    colors = np.array(
        [colorsys.hsv_to_rgb(h, rng.uniform(0.55, 0.9), rng.uniform(0.7, 1.0)) for h in hues]
    )
    shape = Hexahedron(verts, np.array(tris), np.array(owner), colors * 255.0)
    points = np.vstack([verts, _surface_samples(verts, shape.triangles, MODEL_POINTS - 8, rng)])
    model = ObjectModel(
        name=OBJECT_ID,
        keypoints_3d=select_keypoints(points, keypoints),
        model_points=points,
        diameter=model_diameter(points),
        symmetric=False,
    )
    return shape, model


def _surface_samples(
    verts: np.ndarray, tris: np.ndarray, n: int, rng: np.random.Generator
) -> np.ndarray:
    p = verts[tris]  # (T, 3, 3)
    area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    which = rng.choice(len(tris), size=n, p=area / area.sum())
    r1, r2 = rng.uniform(size=(2, n))
    s = np.sqrt(r1)
    w = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)
    return np.einsum("nk,nkd->nd", w, p[which])


def camera_matrix(height: int, width: int) -> np.ndarray:
    """The synthetic camera's intrinsics for a ``height x width`` image."""
    f = FOCAL_FACTOR * min(height, width)
    return np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])


def _sample_pose(
    model: ObjectModel, K: np.ndarray, height: int, width: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    f = K[0, 0]
    side = min(height, width)
    for _ in range(_POSE_TRIES):
        q = rng.normal(size=4)
        R = quat_to_rotation(q)
        z = f * model.diameter / (rng.uniform(*_SPAN) * side)
        u = rng.uniform(*_CENTRE_BOX) * (width - 1)
        v = rng.uniform(*_CENTRE_BOX) * (height - 1)
        t = np.array([(u - K[0, 2]) * z / f, (v - K[1, 2]) * z / f, z])
        kp = project(model.keypoints_3d, R, t, K)
        if inside_image(kp, height, width, margin=1.0).all():
            return R, t
    # Unreachable in practice (the object spans at most 60 % of the image); stay well defined.
    return R, np.array([0.0, 0.0, 3 * f * model.diameter / side])


def _background(height: int, width: int, rng: np.random.Generator) -> np.ndarray:
    c1, c2 = rng.uniform(0, 255, size=(2, 3))
    ang = rng.uniform(0, 2 * np.pi)
    yy, xx = np.mgrid[0:height, 0:width]
    ramp = np.cos(ang) * xx / max(width - 1, 1) + np.sin(ang) * yy / max(height - 1, 1)
    ramp = (ramp - ramp.min()) / max(float(np.ptp(ramp)), 1e-9)
    img = c1 + (c2 - c1) * ramp[..., None]
    grid = rng.normal(0.0, 30.0, size=(rng.integers(3, 8), rng.integers(3, 8), 3))
    img = img + cv2.resize(grid.astype(np.float32), (width, height), interpolation=cv2.INTER_CUBIC)
    return img


def render(
    shape: Hexahedron,
    R: np.ndarray,
    t: np.ndarray,
    K: np.ndarray,
    height: int,
    width: int,
    rng: np.random.Generator,
) -> np.ndarray:
    """Render ``shape`` at pose ``(R, t)`` over a random background: ``(H, W, 3)`` uint8 RGB."""
    img = _background(height, width, rng)
    # Direction toward the light, in the camera frame (the camera looks along +z).
    light = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), -rng.uniform(0.5, 1.5)])
    light /= np.linalg.norm(light)
    ambient = rng.uniform(0.25, 0.5)
    tint = rng.uniform(0.85, 1.0, size=3)
    cam = transform(shape.vertices, R, t)
    px = project(shape.vertices, R, t, K)
    order = np.argsort(-cam[shape.triangles][:, :, 2].mean(axis=1))  # painter's: far to near
    canvas = np.clip(img, 0, 255).astype(np.uint8)
    for i in order:
        tri = shape.triangles[i]
        p = cam[tri]
        n = np.cross(p[1] - p[0], p[2] - p[0])
        n /= np.linalg.norm(n)
        if n @ p.mean(axis=0) >= 0:  # facing away from the camera
            continue
        shade = ambient + (1 - ambient) * max(0.0, float(n @ light))
        color = np.clip(shape.face_colors[shape.triangle_face[i]] * shade * tint, 0, 255)
        pts = np.round(px[tri] * 16).astype(np.int32)
        cv2.fillConvexPoly(canvas, pts, color.tolist(), lineType=cv2.LINE_AA, shift=4)
    noise = rng.normal(0.0, rng.uniform(1.0, 6.0), size=canvas.shape)
    return np.clip(canvas + noise, 0, 255).astype(np.uint8)


@dataclass(frozen=True)
class SyntheticConfig:
    """What fixes a synthetic data set (the content of ``synthetic.json``)."""

    n: int
    height: int
    width: int
    keypoints: int = 9
    seed: int = 0
    first: int = 0

    def __post_init__(self) -> None:
        for name in ("n", "keypoints", "seed", "first"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ArchtoolsError(f"synthetic {name} must be an integer >= 0, got {v!r}")
        if self.keypoints < 4:
            raise ArchtoolsError(f"synthetic keypoints must be >= 4 (PnP), got {self.keypoints}")
        check_resolution(self.height, self.width, where="synthetic")

    def to_dict(self) -> dict[str, object]:
        """The descriptor as written to ``synthetic.json``."""
        return {"format": SYNTHETIC_FORMAT, **asdict(self)}


def write_descriptor(
    directory: str | os.PathLike[str],
    *,
    n: int,
    height: int,
    width: int,
    keypoints: int = 9,
    seed: int = 0,
    first: int = 0,
) -> Path:
    """Write ``DIR/synthetic.json`` (atomically) and return its path.

    ``first`` is the index of its first scene (e.g. ``SCENE_RANGES["test"]`` for scenes no
    training run draws).
    """
    import json

    cfg = SyntheticConfig(n=n, height=height, width=width, keypoints=keypoints, seed=seed,
                          first=first)  # fmt: skip
    path = Path(directory) / DESCRIPTOR_NAME
    atomic_write_text(path, json.dumps(cfg.to_dict(), indent=2) + "\n")
    return path


def read_descriptor(path: str | os.PathLike[str]) -> SyntheticConfig:
    """Read ``synthetic.json`` (``path`` is the file or the directory holding it)."""
    p = Path(path)
    if p.is_dir():
        p = p / DESCRIPTOR_NAME
    root = load_json(p, "synthetic data set descriptor").root
    fmt = root.get("format", SYNTHETIC_FORMAT)
    if fmt.value != SYNTHETIC_FORMAT:
        raise fmt.fail(f"unknown format {fmt.value!r} (expected {SYNTHETIC_FORMAT!r})")
    known = {"format", "n", "height", "width", "keypoints", "seed", "first"}
    if isinstance(root.value, dict):
        extra = sorted(set(root.value) - known)
        if extra:
            raise root.get(extra[0]).fail(f"unknown key (valid: {', '.join(sorted(known))})")
    vals = {k: root.get(k).integer(minimum=0) for k in ("n", "height", "width")}
    for k, default in (("keypoints", 9), ("seed", 0), ("first", 0)):
        vals[k] = root.get(k, default).integer(minimum=0)
    try:
        return SyntheticConfig(**vals)
    except ArchtoolsError as exc:
        raise ArchtoolsError(exc.message, where=str(p)) from None


class SyntheticDataset(SampleSequence):
    """``n`` synthetic scenes of ``height x width``, each rendered on demand from (seed, index).

    Item ``i`` is scene ``first + i`` (:data:`SCENE_RANGES`: ``first`` picks a split's range).

    Args:
        n: number of scenes.
        height: image height (32..8192, like every network input).
        width: image width.
        keypoints: K (9 = bbox corners + centre).
        seed: fixes the object and every scene.
        first: the scene index of item 0.

    Example:
        >>> test = SyntheticDataset(2, 64, 64, first=SCENE_RANGES["test"])
        >>> test[1].name == SyntheticDataset(1, 64, 64).sample(SCENE_RANGES["test"] + 1).name
        True
    """

    def __init__(
        self, n: int, height: int, width: int, keypoints: int = 9, seed: int = 0, first: int = 0
    ) -> None:
        self.config = SyntheticConfig(n, height, width, keypoints, seed, first)
        self._shape, self.object = make_object(seed, keypoints)
        self.camera_matrix = camera_matrix(height, width)

    @classmethod
    def from_descriptor(cls, path: str | os.PathLike[str]) -> SyntheticDataset:
        """The data set a ``synthetic.json`` (file or directory) describes."""
        c = read_descriptor(path)
        return cls(c.n, c.height, c.width, c.keypoints, c.seed, c.first)

    def __len__(self) -> int:
        return self.config.n

    def _sample(self, index: int) -> Sample:
        return self.sample(self.config.first + index)

    def sample(self, index: int) -> Sample:
        """Scene ``index`` itself (any integer >= 0, ``first`` not added: the scenes are
        unbounded, ``n`` and ``first`` only say which of them the sequence holds)."""
        c = self.config
        rng = _rng(c.seed, 1, index)
        K = self.camera_matrix
        R, t = _sample_pose(self.object, K, c.height, c.width, rng)
        image = render(self._shape, R, t, K, c.height, c.width, rng)
        kp = project(self.object.keypoints_3d, R, t, K)
        return Sample(
            image=image,
            keypoints_2d=kp,
            visibility=inside_image(kp, c.height, c.width),
            name=f"synthetic/{c.seed}/{index}",
            object_id=OBJECT_ID,
            R=R,
            t=t,
            camera_matrix=K.copy(),
            model=self.object,
        )


def render_sample(seed: int, index: int, height: int, width: int, keypoints: int = 9) -> Sample:
    """Scene ``index`` of the synthetic data set with ``seed`` (same as ``SyntheticDataset``)."""
    return SyntheticDataset(index + 1, height, width, keypoints, seed).sample(index)
