"""``archtools data show`` (a grid of augmented training samples) and ``archtools bench data``.

Also the data flags that ``search`` and ``train`` share (``--data --layout --object --split
--subset``): :func:`data_block` turns them into the config's ``data`` block.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer

from archtools.cli.common import FORMAT_OPTION
from archtools.cli.output import Format, Output, Table, emit

data_app = typer.Typer(help="Look at training data as the loader makes it.", no_args_is_help=True)
bench_commands = typer.Typer()
"""``bench data``: merged into the ``bench`` group by :mod:`archtools.cli.commands_bench`."""

DATA_HELP = "Data directory (default: synthetic scenes made in memory)."
LAYOUT_HELP = "Data layout: synthetic, folder (keypoints.json), bop (LINEMOD) or speedplus."
OBJECT_HELP = "BOP object id to train on (repeatable; default: every object of the split)."
SPLIT_HELP = "BOP split folder, SPEED+ split JSON (default train) or folder annotation file."
SUBSET_HELP = "Keep this seeded share of each split (the paper's SPEED+ proxy set: 0.333)."
DATA_OPTION = typer.Option(None, "--data", "-d", help=DATA_HELP)
LAYOUT_OPTION = typer.Option(None, "--layout", "-l", help=LAYOUT_HELP)
OBJECT_OPTION = typer.Option(None, "--object", help=OBJECT_HELP)
SPLIT_OPTION = typer.Option(None, "--split", help=SPLIT_HELP)
SUBSET_OPTION = typer.Option(None, "--subset", help=SUBSET_HELP)


def data_block(
    data: Path | None,
    layout: str | None,
    objects: list[int] | None,
    split: str | None,
    subset: float | None,
) -> dict[str, Any] | None:
    """The ``data`` overrides of the given flags (None when no flag is given).

    Example:
        >>> data_block(Path("lm"), "bop", [1], None, None)
        {'dir': 'lm', 'layout': 'bop', 'object': 1}
    """
    obj: int | list[int] | None = None
    if objects:
        obj = objects[0] if len(objects) == 1 else list(objects)
    given = {
        "dir": None if data is None else str(data),
        "layout": layout,
        "object": obj,
        "split": split,
        "subset": subset,
    }
    out = {k: v for k, v in given.items() if v is not None}
    return out or None


@data_app.command("show")
def show(
    data: Path = typer.Argument(..., help="Data directory.", show_default=False),
    layout: str = typer.Option("bop", "--layout", "-l", help=LAYOUT_HELP),
    out: Path = typer.Option(Path("grid.png"), "--out", "-o", help="PNG to write."),
    objects: list[int] | None = OBJECT_OPTION,
    split: str | None = SPLIT_OPTION,
    resolution: str = typer.Option("256x256", "--resolution", help="Input HxW."),
    keypoints: int | None = typer.Option(
        None, "--keypoints", "-k", help="K (default: the data's: SPEED+ and folder; else 9)."
    ),
    config: Path | None = typer.Option(
        None, "--config", "-c", help="A search/train config whose data.augment block to use."
    ),
    rows: int = typer.Option(4, "--rows", help="Samples (rows)."),
    copies: int = typer.Option(3, "--copies", help="Augmented copies per sample (columns)."),
    seed: int = typer.Option(0, "--seed", help="The run seed the augmentation draws from."),
    step: int = typer.Option(1, "--step", help="The step of the first copy."),
    fmt: Format = FORMAT_OPTION,
) -> None:
    """A grid of training samples and augmented copies with their keypoints (first column:
    the plain input, as archtools eval crops it)."""
    from pydantic import ValidationError

    from archtools.data.options import DataConfig
    from archtools.data.preview import augmented_grid, encode_png
    from archtools.data.splits import data_keypoints, open_splits
    from archtools.errors import ArchtoolsError
    from archtools.io import atomic_write_bytes
    from archtools.search.config import load_config_file
    from archtools.space.macro import parse_resolution

    if rows < 1 or copies < 0:
        raise ArchtoolsError("need --rows >= 1 and --copies >= 0", where="--rows")
    block: dict[str, Any] = {}
    if config is not None:
        from archtools.data.options import as_block

        block = as_block(load_config_file(config).get("data")) or {}
    block.update(data_block(data, layout, objects, split, None) or {})
    try:
        opts = DataConfig.model_validate(block)
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = ".".join(str(p) for p in err["loc"])
        raise ArchtoolsError(str(err["msg"]), where=f"data.{loc}" if loc else "data") from None
    h, w = parse_resolution(resolution)
    k = keypoints or data_keypoints(opts) or 9
    sp = open_splits(opts, height=h, width=w, keypoints=k, train_size=rows, val_size=1,
                     val_fraction=0.25, data_seed=0)  # fmt: skip
    grid = augmented_grid(sp.train, opts.augment, gap=opts.domain_gap_on(), seed=seed,
                          step=step, rows=rows, copies=copies)  # fmt: skip
    atomic_write_bytes(out, encode_png(grid))
    emit(
        Output(
            data={
                "out": str(out),
                "layout": opts.layout,
                "items": len(sp.train),
                "rows": rows,
                "copies": copies,
                "input": [h, w],
                "keypoints": k,
            },
            summary=[
                ("grid", f"{out} ({grid.shape[1]}x{grid.shape[0]})"),
                ("data", f"{opts.layout} {data}: {len(sp.train)} training items, K = {k}"),
                ("augmentation", "on" if opts.augment_on() else "off (synthetic default)"),
            ],
        ),
        fmt,
    )


@bench_commands.command("data")
def bench_data(
    out: Path = typer.Option(
        Path("reports") / "bench-data.md", "--out", "-o", help="Markdown report to write."
    ),
    size: int = typer.Option(512, "--size", help="Input side (square)."),
    images: int = typer.Option(96, "--images", help="Images loaded per measurement."),
    workers: str = typer.Option("0,1,2", "--workers", help="Worker counts to measure."),
    measure_step: bool = typer.Option(
        False, "--measure-step", help="Measure the CPU search step at --size (slow at 512)."
    ),
    fmt: Format = FORMAT_OPTION,
) -> None:
    """Loader throughput (images/s, with augmentation) against the search step time."""
    from archtools.bench.data import run_data_bench, write_data_report

    counts = [int(x) for x in workers.split(",") if x.strip()]
    res = run_data_bench(size=size, images=images, workers=counts, step_time=measure_step)
    write_data_report(res, out)
    keys = ("disk_images_per_s", "cache_images_per_s", "plain_images_per_s")
    rows = [[r["workers"], *(r[k] for k in keys)] for r in res["loader"]]
    emit(
        Output(
            data=res,
            tables=[Table(["workers", "disk", "cache", "plain"], rows, title="loader img/s")],
            summary=[("report", str(out)), ("workers for a GPU step", str(res["gpu_workers"]))],
        ),
        fmt,
    )


app = typer.Typer()
"""The commands of this module (the ``data`` group), added to the main app by ``cli.main``."""
app.add_typer(data_app, name="data")
