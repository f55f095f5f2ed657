"""End-to-end pose evaluation: images -> heatmaps -> keypoints -> PnP -> ADD(-S) and SPEED+.

Torch-free: the network is any callable ``model_fn(images) -> heatmaps`` taking ``(N, 3, H, W)``
float32 images normalised by :func:`archtools.data.sample.normalize_image` and returning
``(N, K, h, w)`` heatmaps (``archtools eval`` wraps a torch network). Each sample's keypoints
are decoded in the network input, mapped back to the original image through the sample's crop,
and matched to the model's 3D keypoints by :func:`archtools.pose.pnp.solve` with the original
camera (and distortion). A sample whose PnP fails counts as incorrect and is counted in
``failures``; its SPEED+ errors are left out of the SPEED+ means (which say over how many).

(Import it as ``archtools.pose.evaluate``: it sits above :mod:`archtools.data`, which itself uses
:mod:`archtools.geometry`, so ``archtools.pose`` does not import it.)

Example:
    >>> from archtools.data.synthetic import SyntheticDataset
    >>> ds = SyntheticDataset(n=3, height=64, width=64, seed=0)
    >>> res = evaluate_keypoints(list(ds), [s.keypoints_original for s in ds])
    >>> res.summary()["add_s_accuracy"], res.summary()["failures"]
    (1.0, 0)
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from archtools.data.sample import Sample, batch_images
from archtools.errors import ArchtoolsError
from archtools.geometry import rotation_to_quat
from archtools.pose.decode import Kind, Method, heatmaps_to_keypoints
from archtools.pose.metrics import (
    ADD_THRESHOLD,
    add_or_add_s,
    projection_2d_error,
    speed_score,
)
from archtools.pose.pnp import PnPMethod, solve

ModelFn = Callable[[np.ndarray], Any]


@dataclass(frozen=True)
class PoseRecord:
    """The errors of one sample's estimated pose (NaN where PnP failed)."""

    name: str
    object_id: str
    symmetric: bool
    diameter: float
    add: float
    correct: bool
    keypoint_error_px: float
    projection_2d_px: float
    e_t: float
    e_t_norm: float
    e_q_deg: float
    e_pose: float
    pnp_error: str = ""


def _mean(values: Iterable[float]) -> float:
    v = [x for x in values if math.isfinite(x)]
    return float(np.mean(v)) if v else float("nan")


@dataclass
class EvalResult:
    """Per-sample records and their summaries."""

    records: list[PoseRecord] = field(default_factory=list)
    threshold: float = ADD_THRESHOLD

    def _summarise(self, recs: list[PoseRecord]) -> dict[str, Any]:
        ok = [r for r in recs if not r.pnp_error]
        return {
            "n": len(recs),
            "failures": len(recs) - len(ok),
            "add_s_accuracy": float(np.mean([r.correct for r in recs])) if recs else float("nan"),
            "add_mean": _mean(r.add for r in ok),
            "keypoint_error_px": _mean(r.keypoint_error_px for r in recs),
            "projection_2d_px": _mean(r.projection_2d_px for r in ok),
            "speed_n": len(ok),
            "e_t": _mean(r.e_t for r in ok),
            "e_t_norm": _mean(r.e_t_norm for r in ok),
            "e_q_deg": _mean(r.e_q_deg for r in ok),
            "e_pose": _mean(r.e_pose for r in ok),
        }

    def per_object(self) -> dict[str, dict[str, Any]]:
        """Summary per ``object_id`` (sorted)."""
        ids = sorted({r.object_id for r in self.records})
        return {o: self._summarise([r for r in self.records if r.object_id == o]) for o in ids}

    def summary(self) -> dict[str, Any]:
        """Summary over all samples, plus ``mean_object_accuracy``, the mean over objects of
        their ADD(-S) accuracy (how LINEMOD results are averaged)."""
        out = self._summarise(self.records)
        per = self.per_object()
        out["mean_object_accuracy"] = _mean(v["add_s_accuracy"] for v in per.values())
        out["threshold"] = self.threshold
        return out

    def as_dict(self) -> dict[str, Any]:
        """Everything, JSON-compatible (NaN becomes None)."""

        def clean(x: Any) -> Any:
            if isinstance(x, float) and not math.isfinite(x):
                return None
            if isinstance(x, dict):
                return {k: clean(v) for k, v in x.items()}
            if isinstance(x, list):
                return [clean(v) for v in x]
            return x

        return clean(
            {
                "summary": self.summary(),
                "per_object": self.per_object(),
                "records": [asdict(r) for r in self.records],
            }
        )


def evaluate_sample(
    sample: Sample,
    keypoints_2d: np.ndarray,
    pnp_method: PnPMethod = "epnp",
    ransac: bool = False,
    refine: bool = True,
    threshold: float = ADD_THRESHOLD,
) -> PoseRecord:
    """Solve and score the pose of one sample from keypoints in *original-image* pixels."""
    if not sample.has_pose:
        raise ArchtoolsError(f"sample {sample.name!r} has no pose to evaluate against")
    model, R_gt, t_gt, K = sample.model, sample.R, sample.t, sample.camera_matrix
    assert model is not None and R_gt is not None and t_gt is not None and K is not None
    kp = np.asarray(keypoints_2d, dtype=np.float64).reshape(-1, 2)
    kp_err = float(np.linalg.norm(kp - sample.keypoints_original, axis=1).mean())
    nan = float("nan")
    pnp_error = ""
    err = proj = e_t = e_t_norm = e_q_deg = e_pose = nan
    try:
        R, t = solve(
            model.keypoints_3d, kp, K, method=pnp_method, refine=refine, ransac=ransac,
            dist_coeffs=sample.dist_coeffs,
        )  # fmt: skip
    except ArchtoolsError as exc:
        pnp_error = exc.message
    else:
        err = add_or_add_s(R, t, R_gt, t_gt, model.model_points, model.symmetric)
        proj = projection_2d_error(R, t, R_gt, t_gt, model.model_points, K, sample.dist_coeffs)
        sp = speed_score(rotation_to_quat(R), t, rotation_to_quat(R_gt), t_gt)
        e_t, e_t_norm, e_q_deg, e_pose = sp.e_t, sp.e_t_norm, sp.e_q_deg, sp.e_pose
    return PoseRecord(
        name=sample.name,
        object_id=sample.object_id,
        symmetric=model.symmetric,
        diameter=model.diameter,
        add=err,
        correct=bool(not pnp_error and err < threshold * model.diameter),
        keypoint_error_px=kp_err,
        projection_2d_px=proj,
        e_t=e_t,
        e_t_norm=e_t_norm,
        e_q_deg=e_q_deg,
        e_pose=e_pose,
        pnp_error=pnp_error,
    )


def evaluate_keypoints(
    samples: Sequence[Sample],
    keypoints_2d: Sequence[np.ndarray],
    pnp_method: PnPMethod = "epnp",
    ransac: bool = False,
    refine: bool = True,
    threshold: float = ADD_THRESHOLD,
) -> EvalResult:
    """Score predicted keypoints (original-image pixels), one ``(K, 2)`` array per sample."""
    if len(samples) != len(keypoints_2d):
        raise ArchtoolsError(f"{len(samples)} samples but {len(keypoints_2d)} keypoint sets")
    recs = [
        evaluate_sample(s, k, pnp_method, ransac, refine, threshold)
        for s, k in zip(samples, keypoints_2d, strict=True)
    ]
    return EvalResult(recs, threshold)


def evaluate(
    model_fn: ModelFn,
    dataset: Sequence[Sample],
    batch_size: int = 8,
    decode: Method = "argmax",
    kind: Kind = "heatmap",
    pnp_method: PnPMethod = "epnp",
    ransac: bool = False,
    refine: bool = True,
    threshold: float = ADD_THRESHOLD,
    limit: int | None = None,
    progress: Callable[[int], object] | None = None,
) -> EvalResult:
    """Run ``model_fn`` over ``dataset`` and score the poses its heatmaps give.

    Args:
        model_fn: ``(N, 3, H, W)`` float32 normalised images -> ``(N, K, h, w)`` heatmaps
            (numpy, or anything ``np.asarray`` takes).
        dataset: samples with poses, all of the same input size.
        batch_size: images per call of ``model_fn``.
        decode: ``"argmax"`` (quadratic refinement) or ``"soft_argmax"``.
        kind: what ``model_fn`` returns, ``"heatmap"`` (MSE-trained) or ``"logits"`` (KL-trained,
            spatially softmaxed); see :mod:`archtools.pose.decode`.
        pnp_method: ``"epnp"`` or ``"sqpnp"``.
        ransac: RANSAC PnP.
        refine: LM refinement after PnP.
        threshold: ADD(-S) threshold as a fraction of the diameter.
        limit: evaluate only the first ``limit`` samples.
        progress: called with the number of samples done after each batch.

    Returns:
        The :class:`EvalResult`.
    """
    if batch_size < 1:
        raise ArchtoolsError(f"batch_size must be >= 1, got {batch_size}")
    n = len(dataset) if limit is None else min(limit, len(dataset))
    result = EvalResult(threshold=threshold)
    for start in range(0, n, batch_size):
        batch = [dataset[i] for i in range(start, min(start + batch_size, n))]
        h, w = batch[0].height, batch[0].width
        if any((s.height, s.width) != (h, w) for s in batch):
            raise ArchtoolsError("all samples of an evaluation must have the same image size")
        heat = np.asarray(model_fn(batch_images(batch)), dtype=np.float64)
        k = len(batch[0].keypoints_2d)
        if heat.ndim != 4 or heat.shape[:2] != (len(batch), k):
            raise ArchtoolsError(
                f"model returned heatmaps of shape {heat.shape}, expected ({len(batch)}, {k}, h, w)"
            )
        xy, _ = heatmaps_to_keypoints(heat, h, w, method=decode, kind=kind)
        for s, kp in zip(batch, xy, strict=True):
            kp_orig = kp if s.crop is None else s.crop.to_original(kp)
            rec = evaluate_sample(s, kp_orig, pnp_method, ransac, refine, threshold)
            result.records.append(rec)
        if progress is not None:
            progress(len(result.records))
    return result
