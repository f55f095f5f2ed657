"""Training-time augmentation of an input image and its keypoints, a pure function of its key.

Every random number of an item's augmentation comes from :func:`item_rng` ``(seed, step, rank,
index)``, so a resumed run (and any worker process, in any order) makes exactly the same
images. Families, each switched by :class:`~archtools.data.options.AugmentConfig`:

- **geometric**: one affine map of the input crop (zoom ``1 +- scale`` and in-plane rotation
  ``+- rotate`` degrees about the centre, then a shift of ``+- shift`` of the side): the image is
  warped with it (bilinear; pixels from outside the crop get the normalisation mean, which
  normalises to 0) and the keypoints are mapped by the same matrix, so they stay on the object.
  A keypoint is visible afterwards when it lies in the image and was not marked hidden inside
  the image before (annotated occlusion is kept, "outside the crop" is recomputed).
- **photometric**: brightness, contrast, saturation, hue rotation (about the grey axis), Gaussian
  noise, Gaussian blur.
- **domain gap** (the SPEED+ baseline's kind, for synthetic-to-real transfer): random erasing
  (rectangles of noise), a sun-flare-like glare (an additive warm Gaussian spot with a halo),
  and a style-like colour transform (per-channel gamma and a random colour mixing matrix).

Implemented with OpenCV and numpy rather than a library: one matrix serves image and keypoints
exactly (pixel centres at integers for both, as in :mod:`archtools.geometry`), and the
generator is keyed per item (the noise comes from OpenCV's generator of the calling thread,
seeded from it just before), with no state to keep between items. Brightness, contrast,
saturation and hue are one 3 x 4 colour map (all four are linear in the colour).

Example:
    >>> import numpy as np
    >>> from archtools.data.options import AugmentConfig
    >>> img = np.zeros((32, 32, 3), np.uint8)
    >>> kp, vis = np.array([[10.0, 12.0]]), np.array([True])
    >>> a = augment(img, kp, vis, AugmentConfig(), item_rng(0, 5, 0, 3))
    >>> b = augment(img, kp, vis, AugmentConfig(), item_rng(0, 5, 0, 3))
    >>> bool((a[0] == b[0]).all()) and bool((a[1] == b[1]).all())
    True
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from archtools.data.options import AugmentConfig
from archtools.data.sample import IMAGE_MEAN
from archtools.geometry import inside_image

_FILL = tuple(float(round(v * 255)) for v in IMAGE_MEAN)
_LUMA = np.array([0.299, 0.587, 0.114], np.float32)
_KEY = 0x5EED_A06  # tells augmentation draws apart from any other use of the same four ints


def item_rng(seed: int, step: int, rank: int, index: int) -> np.random.Generator:
    """The generator of one item's augmentation: a function of its four ints alone."""
    return np.random.default_rng(np.random.SeedSequence([_KEY, seed, step, rank, index]))


def geometric_matrix(
    height: int, width: int, cfg: AugmentConfig, rng: np.random.Generator
) -> np.ndarray:
    """The ``(2, 3)`` affine map (input pixels -> augmented pixels) of one draw."""
    zoom = 1.0 + rng.uniform(-cfg.scale, cfg.scale)
    angle = rng.uniform(-cfg.rotate, cfg.rotate)
    dx, dy = rng.uniform(-cfg.shift, cfg.shift, 2) * (width, height)
    centre = ((width - 1) / 2.0, (height - 1) / 2.0)
    m = cv2.getRotationMatrix2D(centre, angle, zoom)
    m[:, 2] += (dx, dy)
    return m


def apply_matrix(m: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Points ``(N, 2)`` mapped by a ``(2, 3)`` affine matrix."""
    p = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    return p @ m[:, :2].T + m[:, 2]


def _hue_matrix(degrees: float) -> np.ndarray:
    """RGB rotation by ``degrees`` about the grey axis (keeps grey, turns the hue)."""
    c, s = math.cos(math.radians(degrees)), math.sin(math.radians(degrees))
    k = 1.0 / 3.0
    r = math.sqrt(k)
    m = np.full((3, 3), k * (1 - c))
    m += np.eye(3) * c
    m += s * r * np.array([[0, -1, 1], [1, 0, -1], [-1, 1, 0]])
    return m.astype(np.float32)


def colour_map(mean: float, cfg: AugmentConfig, rng: np.random.Generator) -> np.ndarray:
    """Brightness, contrast (about the image ``mean``), saturation and hue as one ``(3, 4)``
    affine map of RGB values in [0, 1] (all four are linear in the colour)."""
    b = rng.uniform(-cfg.brightness, cfg.brightness)
    c = 1.0 + rng.uniform(-cfg.contrast, cfg.contrast)
    s = 1.0 + rng.uniform(-cfg.saturation, cfg.saturation)
    hue = rng.uniform(-cfg.hue, cfg.hue)
    grey = np.ones((3, 1)) @ _LUMA[None, :].astype(np.float64)
    sat = grey + s * (np.eye(3) - grey)
    lin = _hue_matrix(hue).astype(np.float64) @ sat
    # x -> lin @ (c * (x + b) + (1 - c) * (mean + b))
    offset = lin @ np.full(3, c * b + (1.0 - c) * (mean + b))
    return np.hstack([lin * c, offset[:, None]]).astype(np.float32)


def photometric(x: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator) -> np.ndarray:
    """Brightness, contrast, saturation, hue, noise and blur of ``(H, W, 3)`` float32 in [0, 1]."""
    x = np.asarray(cv2.transform(x, colour_map(float(x.mean()), cfg, rng)), np.float32)
    sigma = rng.uniform(0.0, cfg.noise)
    seed = int(rng.integers(2**31))
    if sigma > 0:  # OpenCV's generator (8x numpy's speed here), seeded from the item's
        cv2.setRNGSeed(seed)
        noise = np.empty(x.shape, np.float32)
        cv2.randn(noise, 0.0, sigma)  # type: ignore[call-overload]  # scalars: the stubs miss them
        x += noise
    blur = rng.uniform(0.1, max(cfg.blur, 0.1))
    if cfg.blur > 0 and rng.random() < cfg.blur_p:
        x = cv2.GaussianBlur(x, (0, 0), sigmaX=blur)
    return x


def style(image: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator) -> np.ndarray:
    """The style-like colour transform of a uint8 image (per-channel gamma, colour mixing)."""
    if not rng.random() < cfg.style_p:
        return image
    gamma = rng.uniform(0.7, 1.4, 3)
    mix = np.eye(3) + rng.uniform(-0.2, 0.2, (3, 3))
    mix /= mix.sum(axis=1, keepdims=True)
    ramp = np.arange(256, dtype=np.float64) / 255.0
    lut = np.stack([255.0 * ramp**g for g in gamma], axis=-1)  # (256, 3)
    out = cv2.LUT(image, np.clip(lut + 0.5, 0, 255).astype(np.uint8)[:, None, :])
    return cv2.transform(out, mix.astype(np.float32))


def glare_and_erasing(x: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator) -> np.ndarray:
    """A sun-flare-like glare and random erasing of ``(H, W, 3)`` float32 (see the module doc)."""
    h, w = x.shape[:2]
    if rng.random() < cfg.flare_p:
        cx, cy = rng.uniform(0, w), rng.uniform(0, h)
        radius = rng.uniform(0.05, 0.3) * min(h, w)
        strength = rng.uniform(0.4, 1.0)
        f = max(1, min(h, w) // 64)  # smooth: drawn at 1/f of the size, resized up
        yy, xx = np.mgrid[0:h:f, 0:w:f].astype(np.float32)
        d2 = ((xx - cx) ** 2 + (yy - cy) ** 2) / (radius * radius)
        glare = np.exp(-0.5 * d2) + 0.25 * np.exp(-0.05 * d2)  # a core and a wide halo
        glare = cv2.resize(glare, (w, h), interpolation=cv2.INTER_LINEAR)
        colour = np.array([1.0, 0.95, 0.8], np.float32)
        x = x + strength * glare[..., None] * colour
    if rng.random() < cfg.erase_p:
        for _ in range(int(rng.integers(1, 4))):
            area = rng.uniform(0.02, 0.12) * h * w
            aspect = math.exp(rng.uniform(math.log(0.3), math.log(3.3)))
            eh = min(h, max(1, round(math.sqrt(area * aspect))))
            ew = min(w, max(1, round(math.sqrt(area / aspect))))
            y0, x0 = int(rng.integers(0, h - eh + 1)), int(rng.integers(0, w - ew + 1))
            x[y0 : y0 + eh, x0 : x0 + ew] = rng.random((eh, ew, 3), dtype=np.float32)
    return x


def augment(
    image: np.ndarray,
    keypoints: np.ndarray,
    visibility: np.ndarray,
    cfg: AugmentConfig,
    rng: np.random.Generator,
    *,
    gap: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One augmented copy of an ``(H, W, 3)`` uint8 input and its ``(K, 2)`` keypoints.

    Args:
        image: the input image (RGB uint8).
        keypoints: ``(K, 2)`` in its pixels.
        visibility: ``(K,)`` bool.
        cfg: which transforms, how strong.
        rng: the item's generator (:func:`item_rng`).
        gap: apply the domain-gap family too.

    Returns:
        ``(image uint8, keypoints (K, 2) float64, visibility (K,) bool)``.
    """
    h, w = image.shape[:2]
    kp = np.asarray(keypoints, dtype=np.float64).reshape(-1, 2)
    vis = np.asarray(visibility, dtype=bool)
    out = image
    if cfg.geometric:
        m = geometric_matrix(h, w, cfg, rng)
        out = cv2.warpAffine(
            image, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
            borderValue=_FILL,
        )  # fmt: skip
        was_inside = inside_image(kp, h, w)
        kp = apply_matrix(m, kp)
        vis = inside_image(kp, h, w) & (vis | ~was_inside)
    if gap:
        out = style(out, cfg, rng)
    if cfg.photometric or gap:
        x = out.astype(np.float32) * (1.0 / 255.0)
        if cfg.photometric:
            x = photometric(x, cfg, rng)
        if gap:
            x = glare_and_erasing(x, cfg, rng)
        out = np.clip(x * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(out), kp, vis
