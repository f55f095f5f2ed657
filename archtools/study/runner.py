"""Running a study: for each gate x budget x seed, search -> fitted spec -> train -> evaluate.

Each run has its own directory ``runs/<gate>-<budget>-s<seed>/`` with ``search/`` (a search run
directory, :func:`archtools.search.run_search`), ``train/`` (:func:`archtools.search.train_network`
on the search's fitted ``final_spec.json``) and ``result.json`` (the run's row of
``study.csv``), written last: a run whose ``result.json`` exists is skipped, so a study
resumes where it stopped. An unfinished stage resumes from its checkpoint when it has one and
starts over otherwise. ``jobs`` > 1 runs that many runs at once, each in its own process.

The discretisation is the search's (``fit`` of the search config; ``budget`` by default): the
final spec meets the budget exactly (:func:`archtools.budget.fit.fit_to_budget`); the row
records the expected, thresholded and fitted FLOPs, and ``meets_budget`` is recomputed here with
:func:`archtools.flops.arch_cost`.

The arm ``random`` (a gate name of the config like the others) is the standard control of a
NAS comparison: instead of a search, one architecture drawn exactly uniformly among those of
the run's space (the search config's ``candidates``/``fusions``) that meet the run's budget
(:class:`archtools.budget.sampler.BudgetSampler`, seeded by the run's seed), written to
``random/final_spec.json``, then trained and evaluated exactly like the searched ones.

Evaluation (:func:`archtools.pose.evaluate.evaluate`): on ``eval.n`` synthetic scenes of the
test range (:data:`archtools.data.synthetic.SCENE_RANGES`: scenes no training or validation
draws), or on ``eval.data`` with its layout: the mean keypoint error in pixels and the ADD(-S)
accuracy at ``eval.threshold`` x diameter, and with SPEED+ data the SPEED+ score (``e_pose``).
Each row also scores the run's architecture untrained (its seeded initialisation,
``untrained_px``, ``untrained_add_s``). The study's baselines, written to ``baselines.json``
(:func:`write_baselines`): every keypoint predicted at the image centre, and the mean of the
untrained scores.
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from archtools.errors import ArchtoolsError
from archtools.flops import GFLOP, arch_cost
from archtools.io import atomic_write_text
from archtools.space.candidates import NUM_CANDIDATES
from archtools.spec import ArchSpec, load_spec
from archtools.study.config import RunPlan, StudyConfig

RESULT_NAME = "result.json"
RUNS_DIR = "runs"
BASELINES_NAME = "baselines.json"
RANDOM_ARM = "random"
"""The arm of architectures drawn uniformly under the budget (no search)."""
RANDOM_DIR = "random"
_RANDOM_SALT = 0x52414E44


def _status(run_dir: Path) -> str | None:
    try:
        return str(json.loads((run_dir / "run.json").read_text())["status"])
    except (OSError, ValueError, KeyError):
        return None


def _prepare(stage: Path) -> bool:
    """Whether to resume ``stage`` (it has a checkpoint); a stage without one is cleared."""
    if (stage / "checkpoints" / "last.pt").is_file():
        return True
    if stage.exists():
        shutil.rmtree(stage)
    return False


def _search(cfg: StudyConfig, run: RunPlan, out: Path) -> tuple[ArchSpec, dict[str, Any]]:
    from archtools.search import build_search_config, run_search

    if _status(out) != "complete":
        scfg = build_search_config(cfg.search_settings(run), source="study search")
        run_search(scfg, out, resume=_prepare(out))
    return load_spec(out / "final_spec.json"), json.loads((out / "run.json").read_text())


def _train(cfg: StudyConfig, run: RunPlan, spec: ArchSpec, out: Path) -> dict[str, Any]:
    from archtools.search import build_train_config, train_network

    if _status(out) != "complete":
        tcfg = build_train_config(
            {
                "resolution": [spec.input.height, spec.input.width],
                "keypoints": spec.keypoints,
                **cfg.train_settings(run),
            },
            source="study train",
        )
        train_network(spec, tcfg, out, resume=_prepare(out))
    return dict(json.loads((out / "run.json").read_text()))


def _random_spec(cfg: StudyConfig, run: RunPlan, out: Path) -> tuple[ArchSpec, dict[str, Any]]:
    """The random arm's architecture: drawn uniformly under the run's budget (module docstring)."""
    import numpy as np

    from archtools.budget.sampler import BudgetSampler
    from archtools.search import build_search_config
    from archtools.space import Arch
    from archtools.spec import save_spec

    path = out / "final_spec.json"
    scfg = build_search_config(cfg.search_settings(run), source="study random").resolved()
    budget = float(scfg.budget_gflops)
    if not path.is_file():
        sampler = BudgetSampler(
            scfg.space(), int(np.floor(budget * GFLOP)), scfg.height, scfg.width,
            scfg.keypoints, convention=scfg.convention,
        )  # fmt: skip
        got = sampler.sample(1, rng=np.random.default_rng([run.seed, _RANDOM_SALT]))
        arch = Arch(tuple(int(m) for m in got.masks[0]), int(got.fusions[0]))
        meta = {"arm": RANDOM_ARM, "budget_gflops": budget, "seed": run.seed,
                "sampler": "uniform under the budget (archtools.budget.sampler.BudgetSampler)"}
        spec = ArchSpec.from_arch(arch, name=run.run_id, height=scfg.height, width=scfg.width,
                                  keypoints=scfg.keypoints, meta=meta)  # fmt: skip
        out.mkdir(parents=True, exist_ok=True)
        save_spec(spec, path)
    return load_spec(path), {"budget_gflops": budget, "final": {}, "steps_done": 0}


def study_test_scenes(cfg: StudyConfig, height: int, width: int, keypoints: int) -> Any:
    """The synthetic test scenes of a study: ``eval.n`` scenes of the test range."""
    from archtools.data.synthetic import SCENE_RANGES, SyntheticDataset
    from archtools.search.config import build_search_config

    if cfg.eval.n is None:
        raise ArchtoolsError("eval.n: give the number of synthetic test scenes")
    base = build_search_config({**cfg.common, **cfg.search})
    return SyntheticDataset(
        cfg.eval.n, height, width, keypoints, base.data_seed, SCENE_RANGES["test"]
    )


def _test_samples(cfg: StudyConfig, spec: ArchSpec) -> Any:
    """The evaluation samples: synthetic scenes of the test range, or ``eval.data``."""
    h, w, k = spec.input.height, spec.input.width, spec.keypoints
    ev = cfg.eval
    if ev.data is None:
        return list(study_test_scenes(cfg, h, w, k))
    from archtools.data.layouts import open_layout

    return open_layout(
        ev.layout, ev.data, height=h, width=w, keypoints=k, split=ev.split, limit=ev.n
    )


def _evaluate(
    cfg: StudyConfig, spec: ArchSpec, model: Path | None, samples: Any, seed: int = 0
) -> dict[str, Any]:
    """Scores of the trained network (``model``), or of its seeded initialisation (None)."""
    from archtools.pose.evaluate import evaluate
    from archtools.pose.model import heatmap_fn, load_network

    net, info = load_network(spec, model, device="cpu", seed=seed)
    result = evaluate(
        heatmap_fn(net, "cpu"),
        samples,
        batch_size=cfg.eval.batch_size,
        kind=info["outputs"] or "logits",
        threshold=cfg.eval.threshold,
    )
    return dict(result.as_dict()["summary"])


def run_one(cfg: StudyConfig, run: RunPlan, study_dir: str | Path) -> dict[str, Any]:
    """Search, fit, train and evaluate one run (or read its finished row); returns the row."""
    d = Path(study_dir) / RUNS_DIR / run.run_id
    done = d / RESULT_NAME
    if done.is_file():
        return dict(json.loads(done.read_text()))
    d.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    if run.gate == RANDOM_ARM:
        spec, search = _random_spec(cfg, run, d / RANDOM_DIR)
    else:
        spec, search = _search(cfg, run, d / "search")
    t1 = time.perf_counter()
    train = _train(cfg, run, spec, d / "train")
    t2 = time.perf_counter()
    samples = _test_samples(cfg, spec)
    metrics = _evaluate(cfg, spec, d / "train" / "model.pt", samples)
    untrained = _evaluate(cfg, spec, None, samples, seed=run.seed)
    t3 = time.perf_counter()
    h, w, k = spec.input.height, spec.input.width, spec.keypoints
    cost = arch_cost(spec.to_arch(), h, w, k)
    budget = float(search["budget_gflops"])
    fit = spec.meta.get("fit", {})
    row = {
        "run": run.run_id,
        "gate": run.gate,
        "budget_gflops": budget,
        "seed": run.seed,
        "arm": "search" if run.gate != RANDOM_ARM else RANDOM_ARM,
        "expected_gflops": search["final"].get("flops_expected_gflops"),
        "thresholded_gflops": fit.get("thresholded_gflops"),
        "fitted_gflops": cost.total_flops / GFLOP,
        "fitted_flops": cost.total_flops,
        "meets_budget": cost.total_flops <= int(budget * GFLOP),
        "fit": fit.get("fit"),
        "removed": fit.get("removed"),
        "added": fit.get("added"),
        "params": cost.total_params,
        "candidates": sum(len(lay) for lay in spec.layers),
        "candidates_per_layer": ".".join(str(len(lay)) for lay in spec.layers),
        "fusion": spec.fusion,
        "compact_id": spec.compact_id(),
        "keypoint_error_px": metrics.get("keypoint_error_px"),
        "add_s_accuracy": metrics.get("add_s_accuracy"),
        "speed_score": metrics.get("e_pose"),
        "untrained_px": untrained.get("keypoint_error_px"),
        "untrained_add_s": untrained.get("add_s_accuracy"),
        "loss_val": train.get("loss_val", train.get("final", {}).get("loss_val")),
        "val_kp_err_px": (train.get("best") or train.get("scores") or {}).get("kp_err_px"),
        "train_steps": train.get("steps_done"),
        "search_s": round(t1 - t0, 2),
        "train_s": round(t2 - t1, 2),
        "eval_s": round(t3 - t2, 2),
        "search_steps": search.get("steps_done"),
    }
    atomic_write_text(done, json.dumps(row, indent=2) + "\n")
    return row


def _run_one_in_process(cfg_json: str, run: RunPlan, study_dir: str) -> dict[str, Any]:
    return run_one(StudyConfig.model_validate_json(cfg_json), run, study_dir)


def run_study(
    cfg: StudyConfig,
    study_dir: str | Path,
    *,
    jobs: int | None = None,
    on_done: Callable[[dict[str, Any]], object] | None = None,
) -> list[dict[str, Any]]:
    """Run every run of ``cfg`` not yet finished into ``study_dir``; the rows in plan order.

    Args:
        cfg: the study.
        study_dir: where ``runs/`` go.
        jobs: runs at once (default ``cfg.jobs``); each in its own (spawned) process.
        on_done: called with each row as its run finishes (e.g. a progress bar).

    Raises:
        ArchtoolsError: a bad config; a run's own error, naming the run.
    """
    plan = cfg.plan()
    # run seed-major (every arm's first seed first), so that a study cut short has every arm
    # at the same seeds; the rows come back in plan order
    todo = sorted(plan, key=lambda r: (r.seed, plan.index(r)))
    n_jobs = jobs or cfg.jobs
    out = Path(study_dir)
    rows: dict[str, dict[str, Any]] = {}
    if n_jobs <= 1:
        for run in todo:
            try:
                rows[run.run_id] = run_one(cfg, run, out)
            except ArchtoolsError as exc:
                raise ArchtoolsError(f"run {run.run_id}: {exc}") from exc
            if on_done is not None:
                on_done(rows[run.run_id])
    else:
        with ProcessPoolExecutor(n_jobs, mp_context=get_context("spawn")) as pool:
            futures = {
                pool.submit(_run_one_in_process, cfg.model_dump_json(), run, str(out)): run
                for run in todo
            }
            for fut in as_completed(futures):
                run = futures[fut]
                try:
                    rows[run.run_id] = fut.result()
                except ArchtoolsError as exc:
                    raise ArchtoolsError(f"run {run.run_id}: {exc}") from exc
                if on_done is not None:
                    on_done(rows[run.run_id])
    return [rows[r.run_id] for r in plan]


def centre_guess(samples: Any, threshold: float) -> dict[str, Any]:
    """Scores of predicting every keypoint at the image centre (the floor any network must beat).

    Example:
        >>> from archtools.data.synthetic import SyntheticDataset
        >>> s = centre_guess(list(SyntheticDataset(4, 64, 64)), 0.1)
        >>> s["keypoint_error_px"] > 5, s["add_s_accuracy"]
        (True, 0.0)
    """
    import numpy as np

    from archtools.pose.evaluate import evaluate_keypoints

    guess = []
    for smp in samples:
        centre = np.array([(smp.width - 1) / 2.0, (smp.height - 1) / 2.0])
        kp = np.tile(centre, (len(smp.keypoints_2d), 1))
        guess.append(kp if smp.crop is None else smp.crop.to_original(kp))
    return dict(evaluate_keypoints(samples, guess, threshold=threshold).summary())


def write_baselines(
    cfg: StudyConfig, rows: list[dict[str, Any]], study_dir: str | Path
) -> dict[str, Any]:
    """``baselines.json``: the centre guess on the study's test samples and the untrained
    networks' mean scores (over the rows that have them); returns it."""
    import numpy as np

    if not rows:
        raise ArchtoolsError("no finished runs to take the baselines from")
    spec = load_spec(Path(study_dir) / RUNS_DIR / str(rows[0]["run"]) / _spec_file(rows[0]))
    samples = _test_samples(cfg, spec)
    centre = centre_guess(samples, cfg.eval.threshold)
    px = [float(r["untrained_px"]) for r in rows if r.get("untrained_px") is not None]
    add = [float(r["untrained_add_s"]) for r in rows if r.get("untrained_add_s") is not None]
    out = {
        "centre_px": centre["keypoint_error_px"],
        "centre_add_s": centre["add_s_accuracy"],
        "untrained_px": float(np.mean(px)) if px else None,
        "untrained_add_s": float(np.mean(add)) if add else None,
        "n": len(samples),
        "untrained_runs": len(px),
    }
    atomic_write_text(Path(study_dir) / BASELINES_NAME, json.dumps(out, indent=2) + "\n")
    return out


def _spec_file(row: dict[str, Any]) -> str:
    sub = RANDOM_DIR if row.get("gate") == RANDOM_ARM else "search"
    return f"{sub}/final_spec.json"


def finished_rows(cfg: StudyConfig, study_dir: str | Path) -> list[dict[str, Any]]:
    """The rows of the runs of ``cfg`` that have finished, in plan order."""
    out = []
    for run in cfg.plan():
        done = Path(study_dir) / RUNS_DIR / run.run_id / RESULT_NAME
        if done.is_file():
            out.append(dict(json.loads(done.read_text())))
    if not out:
        raise ArchtoolsError("no finished runs", where=str(Path(study_dir) / RUNS_DIR))
    return out


def candidate_counts(row: dict[str, Any]) -> list[int]:
    """The per-layer candidate counts of a row (``candidates_per_layer``)."""
    counts = [int(x) for x in str(row["candidates_per_layer"]).split(".")]
    assert all(1 <= c <= NUM_CANDIDATES for c in counts)
    return counts
