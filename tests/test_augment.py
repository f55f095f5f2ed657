"""Training augmentation: a pure function of its key, keypoints carried with the image."""

from __future__ import annotations

import numpy as np
import pytest

from archtools.data.augment import apply_matrix, augment, geometric_matrix, item_rng
from archtools.data.options import AugmentConfig

H = W = 64
GEOMETRIC_ONLY = AugmentConfig(photometric=False)


def _dot_image(x: int, y: int) -> np.ndarray:
    img = np.zeros((H, W, 3), np.uint8)
    img[y - 1 : y + 2, x - 1 : x + 2] = 255  # a 3x3 white dot centred on the keypoint
    return img


def _brightest(img: np.ndarray) -> np.ndarray:
    """The intensity-weighted centre of the bright pixels (sub-pixel)."""
    g = img.astype(np.float64).sum(axis=2)
    g = np.where(g > 0.3 * g.max(), g, 0.0)
    ys, xs = np.nonzero(g)
    w = g[ys, xs]
    return np.array([(xs * w).sum() / w.sum(), (ys * w).sum() / w.sum()])


@pytest.mark.parametrize("key", [(0, 1, 0, 0), (0, 7, 1, 3), (5, 2, 0, 11), (9, 40, 3, 2)])
def test_a_drawn_point_lands_where_its_keypoint_goes(key: tuple[int, int, int, int]) -> None:
    kp = np.array([[40.0, 22.0], [10.0, 50.0]])
    img = _dot_image(40, 22)
    out, kp2, vis2 = augment(img, kp, np.ones(2, bool), GEOMETRIC_ONLY, item_rng(*key))
    assert vis2[0]
    # the black fill of the border is the normalisation mean: ignore it by subtracting the
    # same warp of an empty image
    empty, _, _ = augment(np.zeros_like(img), kp, np.ones(2, bool), GEOMETRIC_ONLY, item_rng(*key))
    dot = np.clip(out.astype(np.int32) - empty.astype(np.int32), 0, 255).astype(np.uint8)
    assert np.linalg.norm(_brightest(dot) - kp2[0]) < 0.5  # it moved 6-13 px


def test_the_matrix_is_the_one_applied_to_keypoints() -> None:
    m = geometric_matrix(H, W, AugmentConfig(), item_rng(1, 2, 3, 4))
    kp = np.array([[0.0, 0.0], [63.0, 63.0], [31.5, 31.5]])
    out = augment(np.zeros((H, W, 3), np.uint8), kp, np.ones(3, bool), GEOMETRIC_ONLY,
                  item_rng(1, 2, 3, 4))[1]  # fmt: skip
    np.testing.assert_allclose(out, apply_matrix(m, kp))


def test_same_key_same_images_other_key_other_images() -> None:
    rng_img = np.random.default_rng(0).integers(0, 256, (H, W, 3), dtype=np.uint8)
    kp, vis = np.array([[30.0, 30.0]]), np.array([True])
    cfg = AugmentConfig()
    a = augment(rng_img, kp, vis, cfg, item_rng(0, 3, 0, 5), gap=True)
    b = augment(rng_img, kp, vis, cfg, item_rng(0, 3, 0, 5), gap=True)
    c = augment(rng_img, kp, vis, cfg, item_rng(0, 4, 0, 5), gap=True)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not np.array_equal(a[0], c[0]) and not np.array_equal(a[1], c[1])


def test_photometric_and_domain_gap_leave_keypoints_alone() -> None:
    img = np.full((H, W, 3), 128, np.uint8)
    kp, vis = np.array([[5.0, 6.0], [50.0, 40.0]]), np.array([True, False])
    cfg = AugmentConfig(geometric=False, erase_p=1.0, flare_p=1.0, style_p=1.0)
    out, kp2, vis2 = augment(img, kp, vis, cfg, item_rng(0, 1, 0, 0), gap=True)
    assert not np.array_equal(out, img)
    np.testing.assert_array_equal(kp2, kp)
    np.testing.assert_array_equal(vis2, vis)


def test_off_switches_give_the_input_back() -> None:
    img = np.random.default_rng(1).integers(0, 256, (H, W, 3), dtype=np.uint8)
    kp = np.array([[5.0, 6.0]])
    off = AugmentConfig(geometric=False, photometric=False)
    out, kp2, _ = augment(img, kp, np.ones(1, bool), off, item_rng(0, 1, 0, 0))
    assert np.array_equal(out, img) and np.array_equal(kp2, kp)
    zero = AugmentConfig(scale=0, shift=0, rotate=0, photometric=False)
    out, kp2, _ = augment(img, kp, np.ones(1, bool), zero, item_rng(0, 1, 0, 0))
    assert np.array_equal(out, img) and np.allclose(kp2, kp)


def test_visibility_follows_the_keypoint_out_of_the_image() -> None:
    cfg = AugmentConfig(photometric=False, scale=0, rotate=0, shift=0.5)
    kp = np.array([[1.0, 1.0], [62.0, 62.0]])
    seen = set()
    for step in range(1, 40):
        _, kp2, vis2 = augment(np.zeros((H, W, 3), np.uint8), kp, np.ones(2, bool), cfg,
                               item_rng(0, step, 0, 0))  # fmt: skip
        inside = (kp2 >= -0.5).all(axis=1) & (kp2 <= W - 0.5).all(axis=1)
        np.testing.assert_array_equal(vis2, inside)
        seen.update(map(bool, vis2))
    assert seen == {True, False}
