"""Cross-entropy class weights from the labelled pixels of the training frames (`--class-weights`).

- `inverse`: `w_c = 1 / (f_c + 0.001)` with `f_c` the share of class c among the labelled
  pixels (RangeNet++'s "content" weighting, epsilon 0.001);
- `inverse-sqrt`: `w_c = 1 / sqrt(f_c + 0.001)` (milder).

Class 0 (ignore) and classes without a labelled pixel get weight 0 (they never appear as
targets). The weights are rescaled so that their mean over the present classes is 1, which keeps
the loss on the scale of the unweighted one.
"""

from __future__ import annotations

import numpy as np

MODES = ("none", "inverse", "inverse-sqrt")
EPSILON = 0.001


def class_weights(pixel_counts: np.ndarray, mode: str) -> tuple[float, ...] | None:
    """(K,) weights from (K,) labelled-pixel counts per class, or None for mode "none"."""
    if mode == "none":
        return None
    if mode not in MODES:
        raise ValueError(f"unknown class-weight mode {mode!r}; choose from {', '.join(MODES)}")
    counts = np.asarray(pixel_counts, dtype=np.float64).copy()
    counts[0] = 0.0
    present = counts > 0
    if not present.any():
        raise ValueError("no labelled pixel to weight the classes by")
    share = counts / counts.sum()
    power = 1.0 if mode == "inverse" else 0.5
    weights = np.where(present, 1.0 / (share + EPSILON) ** power, 0.0)
    weights /= weights[present].mean()
    return tuple(float(w) for w in weights)
