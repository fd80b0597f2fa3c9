"""Val and test mIoU of every lr of a comparison's grid, not only the chosen one.

    python tools/lr_grid.py cmp-s0 cmp-s1 cmp-s2 --protocol finetune --fraction 0.1

`mf360 finetune-compare` scores on test only the lr that val picks; with `--lr-selection mean`
every seed runs the whole grid, so the run files under OUT/runs/ hold the test score of every lr
too. This prints, per report (one per pre-training seed) and init, the mean over the fine-tuning
seeds of the val and the test pixel mIoU at each lr, and marks val's choice. It is a diagnosis
of the lr choice (does val rank the lrs as test does?), never a way to choose: choosing on these
test figures would score the test split twice.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def grid_rows(report_dir: Path, protocol: str, fraction: str) -> list[str]:
    """Markdown rows "| report | init | lr | val | test |" of one comparison folder."""
    from mf360.finetune.compare import init_slug, lr_key

    try:
        report = json.loads((report_dir / "finetune_compare.json").read_text())
        cells = report["lr_selection"][protocol][fraction]
    except (OSError, ValueError, KeyError) as err:
        sys.exit(f"error: {report_dir}: no {protocol} / {fraction} lr selection ({err})")
    rows = []
    for init, cell in cells.items():
        for lr in cell["grid"]:
            runs = sorted((report_dir / "runs" / protocol / fraction / init_slug(init)).glob(f"seed*-lr{lr_key(lr)}.json"))  # fmt: skip
            scores = [json.loads(f.read_text()) for f in runs]
            if not scores:
                sys.exit(f"error: {report_dir}: no runs of {init} at lr {lr:g} (--lr-selection mean?)")  # fmt: skip
            val = np.mean([s["val_pixel_miou"] for s in scores])
            test = np.mean([s["test"]["pixel"]["miou"] for s in scores])
            mark = " (val's choice)" if lr == cell["chosen"] else ""
            rows.append(
                f"| {report_dir.name} | {init} | {lr:g}{mark} | {len(scores)} | {val:.3f} | {test:.3f} |"
            )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("reports", nargs="+", type=Path, help="finetune-compare OUT folders")
    parser.add_argument("--protocol", default="finetune")
    parser.add_argument("--fraction", default="0.1", help="as the JSON writes it: 0.01, 0.1, 1")
    args = parser.parse_args()
    print("| report | init | lr | seeds | val pixel mIoU | test pixel mIoU |")
    print("| --- | --- | ---: | ---: | ---: | ---: |")
    for report in args.reports:
        print("\n".join(grid_rows(report, args.protocol, args.fraction)))


if __name__ == "__main__":
    main()
