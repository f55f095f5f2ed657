"""Keypoints from heatmaps: argmax with sub-pixel refinement, or soft-argmax (numpy only).

Heatmaps ``(K, h, w)`` or ``(N, K, h, w)`` (numpy arrays, or anything ``np.asarray`` takes, e.g.
a CPU torch tensor) decode to heatmap coordinates ``(u, v)`` (u = column, v = row), then to
input-image pixels through :class:`~archtools.geometry.HeatmapGrid` (cell ``(r, c)`` is
input pixel ``(S c, S r)``, the convention :mod:`archtools.data.heatmaps` draws targets with),
then, given a :class:`~archtools.geometry.Crop`, to original-image pixels.

What the network outputs (``kind``): ``"heatmap"``, Gaussian-like maps (MSE training against
:func:`archtools.data.heatmaps.gaussian_heatmaps`), or ``"logits"``, whose spatial softmax is the
keypoint distribution (KL training). The decoders adapt: the argmax parabola is fitted to the
log of a heatmap and to the logits themselves, soft-argmax normalises a heatmap and softmaxes
logits. Either way a Gaussian target (or its log) decodes exactly.

Refinements of the argmax cell:

* ``"quadratic"`` (default): a parabola through the peak and its two neighbours, per axis.
* ``"quarter"``: a quarter cell toward the higher neighbour, per axis (the classic
  Newell/Hourglass heuristic).
* ``"none"``: the cell centre.

``soft_argmax`` is the expectation of the coordinates under ``softmax(beta * heatmap)``
(``mode="softmax"``, for logits, as a KL-trained network outputs), or under the heatmap clipped at
0 and normalised (``mode="normalize"``, for MSE-trained Gaussian-like outputs); ``window`` limits
it to a ``(2 window + 1)^2`` patch around the argmax.

Example:
    >>> import numpy as np
    >>> from archtools.data.heatmaps import gaussian_heatmaps
    >>> kp = np.array([[21.3, 30.6]])
    >>> hm = gaussian_heatmaps(kp, 64, 64, sigma=1.5)
    >>> xy, conf = heatmaps_to_keypoints(hm, 64, 64)
    >>> np.round(xy, 6).tolist(), bool(conf[0] > 0.9)
    ([[21.3, 30.6]], True)
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from archtools.errors import ArchtoolsError
from archtools.geometry import Crop, heatmap_grid

Refine = Literal["quadratic", "quarter", "none"]
Method = Literal["argmax", "soft_argmax"]
Kind = Literal["heatmap", "logits"]
KINDS: tuple[str, ...] = ("heatmap", "logits")
_LOG_EPS = 1e-10


def _as_heatmaps(heatmaps: object) -> np.ndarray:
    hm = np.asarray(heatmaps, dtype=np.float64)
    if hm.ndim not in (3, 4) or hm.shape[-1] < 1 or hm.shape[-2] < 1:
        raise ArchtoolsError(f"heatmaps must be (K, h, w) or (N, K, h, w), got shape {hm.shape}")
    if not np.all(np.isfinite(hm)):
        raise ArchtoolsError("heatmaps contain NaN or inf")
    return hm


def _axis_offset(lo: np.ndarray, mid: np.ndarray, hi: np.ndarray, refine: Refine) -> np.ndarray:
    if refine == "quarter":
        return 0.25 * np.sign(hi - lo)
    if refine == "quadratic":
        denom = lo - 2 * mid + hi
        safe = np.where(denom < 0, denom, -1.0)
        off = np.where(denom < 0, 0.5 * (lo - hi) / safe, 0.0)
        return np.clip(off, -0.5, 0.5)
    if refine == "none":
        return np.zeros_like(mid)
    raise ArchtoolsError(f"unknown refinement {refine!r} (valid: quadratic, quarter, none)")


def argmax_keypoints(
    heatmaps: object, refine: Refine = "quadratic", log_domain: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Heatmap coordinates of each map's maximum, refined to sub-cell precision.

    Args:
        heatmaps: ``(..., K, h, w)``.
        refine: ``"quadratic"``, ``"quarter"`` or ``"none"`` (module docstring).
        log_domain: fit the parabola to ``log(max(heatmap, 1e-10))`` (Gaussian-like maps); False
            fits the values themselves (logits).

    Returns:
        ``(uv, peak)``: ``(..., K, 2)`` (u = column, v = row) and the maximum values ``(..., K)``.
    """
    hm = _as_heatmaps(heatmaps)
    h, w = hm.shape[-2:]
    flat = hm.reshape(-1, h * w)
    idx = flat.argmax(axis=1)
    rows, cols = np.divmod(idx, w)
    peak = flat[np.arange(len(flat)), idx]
    maps = hm.reshape(-1, h, w)
    f = np.log(np.maximum(maps, _LOG_EPS)) if (log_domain and refine == "quadratic") else maps
    n = np.arange(len(flat))

    def at(r: np.ndarray, c: np.ndarray) -> np.ndarray:
        return f[n, np.clip(r, 0, h - 1), np.clip(c, 0, w - 1)]

    mid = at(rows, cols)
    du = _axis_offset(at(rows, cols - 1), mid, at(rows, cols + 1), refine)
    dv = _axis_offset(at(rows - 1, cols), mid, at(rows + 1, cols), refine)
    # At a border there is no neighbour on one side: no refinement along that axis.
    du = np.where((cols > 0) & (cols < w - 1), du, 0.0)
    dv = np.where((rows > 0) & (rows < h - 1), dv, 0.0)
    uv = np.stack([cols + du, rows + dv], axis=-1)
    return uv.reshape(*hm.shape[:-2], 2), peak.reshape(hm.shape[:-2])


def soft_argmax(
    heatmaps: object,
    mode: Literal["softmax", "normalize"] = "softmax",
    beta: float = 1.0,
    window: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Expected heatmap coordinates under a spatial distribution made from each map.

    Args:
        heatmaps: ``(..., K, h, w)``.
        mode: ``"softmax"``: ``softmax(beta * heatmap)`` (logits); ``"normalize"``:
            ``max(heatmap, 0) / sum`` (falls back to uniform for an all-non-positive map).
        beta: softmax inverse temperature.
        window: if given, only the ``(2 window + 1)^2`` cells around the argmax count.

    Returns:
        ``(uv, peak)``: ``(..., K, 2)`` and the probability mass at the argmax cell ``(..., K)``.
    """
    hm = _as_heatmaps(heatmaps)
    h, w = hm.shape[-2:]
    maps = hm.reshape(-1, h, w)
    if window is not None:
        if window < 0:
            raise ArchtoolsError(f"soft-argmax window must be >= 0, got {window}")
        r0, c0 = np.divmod(maps.reshape(len(maps), -1).argmax(axis=1), w)
        rr, cc = np.arange(h)[None, :, None], np.arange(w)[None, None, :]
        keep = (np.abs(rr - r0[:, None, None]) <= window) & (
            np.abs(cc - c0[:, None, None]) <= window
        )
    else:
        keep = np.ones_like(maps, dtype=bool)
    if mode == "softmax":
        z = np.where(keep, beta * maps, -np.inf)
        z = z - z.max(axis=(1, 2), keepdims=True)
        p = np.exp(z)
    elif mode == "normalize":
        p = np.where(keep, np.maximum(maps, 0.0), 0.0)
        empty = p.sum(axis=(1, 2), keepdims=True) <= 0
        p = np.where(empty & keep, 1.0, p)
    else:
        raise ArchtoolsError(f"unknown soft-argmax mode {mode!r} (valid: softmax, normalize)")
    p = p / p.sum(axis=(1, 2), keepdims=True)
    u = (p.sum(axis=1) * np.arange(w)).sum(axis=1)
    v = (p.sum(axis=2) * np.arange(h)).sum(axis=1)
    uv = np.stack([u, v], axis=-1)
    return uv.reshape(*hm.shape[:-2], 2), p.reshape(len(p), -1).max(axis=1).reshape(hm.shape[:-2])


def heatmaps_to_keypoints(
    heatmaps: object,
    height: int,
    width: int,
    method: Method = "argmax",
    kind: Kind = "heatmap",
    crop: Crop | None = None,
    refine: Refine = "quadratic",
    beta: float = 1.0,
    window: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Decode heatmaps of a ``height x width`` network input to pixel coordinates.

    Args:
        heatmaps: ``(K, h, w)`` or ``(N, K, h, w)``; ``(h, w)`` must be the head size of
            ``height x width``.
        height: network input height.
        width: network input width.
        method: ``"argmax"`` (refined, see :func:`argmax_keypoints`) or ``"soft_argmax"``.
        kind: ``"heatmap"`` or ``"logits"`` (module docstring).
        crop: maps input pixels back to the original image (None: stay in input pixels).
        refine: argmax refinement.
        beta: soft-argmax inverse temperature (logits only).
        window: soft-argmax window radius in cells.

    Returns:
        ``(xy, confidence)``: ``(..., K, 2)`` pixel coordinates and ``(..., K)`` peak values.
    """
    hm = _as_heatmaps(heatmaps)
    grid = heatmap_grid(height, width)
    if tuple(hm.shape[-2:]) != grid.heatmap_hw:
        raise ArchtoolsError(
            f"heatmaps are {hm.shape[-2]}x{hm.shape[-1]}, but a {height}x{width} input has "
            f"{grid.heatmap_hw[0]}x{grid.heatmap_hw[1]} heatmaps"
        )
    if kind not in KINDS:
        raise ArchtoolsError(f"unknown heatmap kind {kind!r} (valid: {', '.join(KINDS)})")
    if method == "argmax":
        uv, conf = argmax_keypoints(hm, refine=refine, log_domain=kind == "heatmap")
    elif method == "soft_argmax":
        mode: Literal["softmax", "normalize"] = "normalize" if kind == "heatmap" else "softmax"
        uv, conf = soft_argmax(hm, mode=mode, beta=beta, window=window)
    else:
        raise ArchtoolsError(f"unknown decoding {method!r} (valid: argmax, soft_argmax)")
    xy = grid.to_input(uv)
    if crop is not None:
        xy = crop.to_original(xy)
    return xy, conf
