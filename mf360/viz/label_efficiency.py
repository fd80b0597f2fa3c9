"""The label-efficiency plot of a pre-training comparison: test mIoU against label fraction, per init.

One panel per protocol (linear probe, fine-tuning); x is the label fraction on a log axis, y the
test pixel mIoU; one line per init with error bars of one sample standard deviation over the
seeds (`mf360.finetune.compare`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mf360.viz.figures import FONT_SIZE, new_figure

_COLORS = ("#7f7f7f", "#d62728", "#1f77b4", "#2ca02c", "#9467bd", "#8c564b")
_MARKERS = ("o", "s", "^", "D", "v", "P")
_TITLES = {"linear": "linear probe (frozen {part})", "finetune": "fine-tuning (layer decay)"}
# What `meta.backbone` names, in a title.
_PARTS = {"encoder": "LiDAR encoder", "fused": "whole network, camera fused"}


def label_efficiency_figure(report: dict[str, Any], spread: str | None = None) -> np.ndarray:
    """(H, W, 3) uint8 RGB plot of a `finetune_compare.json` report (see the module docstring).

    `spread`: what the error bars are over, for the title (default: the report's seeds); a
    summary of several reports (`tools/compare_seeds.py --plot`) names its pre-training seeds.
    """
    results = report["results"]
    protocols = list(results)
    canvas, fig = new_figure(520 * len(protocols) + 40, 460)
    axes = fig.subplots(1, len(protocols), squeeze=False)[0]
    seeds = report["meta"]["seeds"]
    part = _PARTS.get(report["meta"].get("backbone", "encoder"), "backbone")
    for ax, protocol in zip(axes, protocols, strict=True):
        by_fraction = results[protocol]
        fractions = sorted(by_fraction, key=float)
        inits = list(by_fraction[fractions[0]])
        x = np.array([float(f) for f in fractions])
        for i, init in enumerate(inits):
            mean = np.array([_num(by_fraction[f][init]["mean"]) for f in fractions])
            std = np.array([_num(by_fraction[f][init]["std"], 0.0) for f in fractions])
            ax.errorbar(
                x, mean, yerr=std, label=init, color=_COLORS[i % len(_COLORS)],
                marker=_MARKERS[i % len(_MARKERS)], capsize=4, linewidth=1.6, markersize=5,
            )  # fmt: skip
        ax.set_xscale("log")
        ax.set_xticks(x, [f"{v:.0%}" if v >= 0.01 else f"{v:.1%}" for v in x])
        ax.minorticks_off()
        ax.set_xlabel("labelled train frames (fraction)", fontsize=FONT_SIZE)
        ax.set_ylabel("test pixel mIoU", fontsize=FONT_SIZE)
        ax.set_title(_TITLES.get(protocol, protocol).format(part=part), fontsize=FONT_SIZE + 1)
        ax.grid(True, alpha=0.3)
        ax.tick_params(labelsize=FONT_SIZE - 1)
        ax.legend(fontsize=FONT_SIZE - 1, loc="upper left")  # the curves rise to the right
    meta = report["meta"]
    fig.suptitle(
        f"test split {meta['splits']['test']!r} ({meta['splits']['frames']['test']} frames), "
        "mean ± std over " + (spread or f"seeds {', '.join(map(str, seeds))}"),
        fontsize=FONT_SIZE,
    )
    fig.tight_layout()
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def _num(value: float | None, default: float = float("nan")) -> float:
    return default if value is None else float(value)
