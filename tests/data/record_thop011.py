"""Record thop 0.1.1's counts of the dialect-proof cases into ``thop-0.1.1-counts.json``.

thop 0.1.1 and ultralytics-thop 2.x install the same package name ``thop``, so one environment
holds one of them: the ``counters`` extra installs ultralytics-thop (proven live by
``tests/test_dialects.py``), and this script records thop 0.1.1's counts of the same cases
(``archtools.verify.PROOF_*``), which ``tests/test_dialects_recorded.py`` checks the analytic
``thop`` dialect against. Run from the repository root:

    pip install --no-deps --target /tmp/thop011 thop==0.1.1.post2209072238
    PYTHONPATH=/tmp/thop011 .venv/bin/python tests/data/record_thop011.py
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import thop
import torch

from archtools.io import atomic_write_text
from archtools.verify import (
    PROOF_EVAL_SIZES,
    PROOF_LAYERS,
    PROOF_TRAIN_SIZES,
    proof_archs,
    verify_dialect,
    verify_dialect_arch,
)

OUT = Path(__file__).with_name("thop-0.1.1-counts.json")


def main() -> None:
    """Run thop 0.1.1 on every case and write the JSON."""
    version = getattr(thop, "__version__", "")
    if not version.startswith("0.1.1"):
        sys.exit(f"thop {version} imported from {thop.__file__}: put thop 0.1.1 first on the path")
    cases: list[dict[str, object]] = []
    sizes = [(hw, False) for hw in PROOF_EVAL_SIZES] + [(hw, True) for hw in PROOF_TRAIN_SIZES]
    for (h, w), training in sizes:
        rep = verify_dialect("thop", h, w, training=training, layers=PROOF_LAYERS)
        counts = {c.item: c.measured for c in rep.checks}
        cases.append(
            {"kind": "parts", "height": h, "width": w, "training": training, "counts": counts}
        )
    for arch in proof_archs():
        for training in (False, True):
            c = verify_dialect_arch("thop", arch, 64, 64, training=training)
            cases.append(
                {
                    "kind": "network",
                    "id": arch.compact_id(),
                    "height": 64,
                    "width": 64,
                    "training": training,
                    "count": c.measured,
                }
            )
    data = {
        "tool": "thop",
        "version": version,
        "torch": torch.__version__,
        "layers": list(PROOF_LAYERS),
        "keypoints": 9,
        "cases": cases,
    }
    atomic_write_text(OUT, json.dumps(data, indent=1) + "\n")
    print(f"wrote {OUT} ({len(cases)} cases)")


if __name__ == "__main__":
    main()
