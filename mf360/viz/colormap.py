"""False-colour images of panorama channels (matplotlib colour maps, imported lazily)."""

from __future__ import annotations

import numpy as np

# Default limits: these percentiles of the valid pixels, so a few outliers do not wash out the image.
DEFAULT_PERCENTILES = (1.0, 99.0)


def colorize(
    values: np.ndarray,
    valid: np.ndarray,
    vmin: float | None = None,
    vmax: float | None = None,
    cmap: str = "viridis",
    empty_rgb: tuple[int, int, int] = (40, 40, 40),
) -> np.ndarray:
    """Map a channel to colours; empty pixels get `empty_rgb`.

    Args:
        values: (H, W) float channel (e.g. `Panorama.range_m`).
        valid: (H, W) bool, True where `values` holds data.
        vmin, vmax: colour-map limits; default the 1st and 99th percentiles of the valid pixels.
        cmap: a matplotlib colour-map name.
        empty_rgb: colour of invalid pixels.
    Returns:
        (H, W, 3) uint8 RGB image.
    """
    values = np.asarray(values, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    if values.shape != valid.shape or values.ndim != 2:
        raise ValueError(
            f"values {values.shape} and valid {valid.shape} must be the same (H, W) shape"
        )
    valid = valid & np.isfinite(values)
    if vmin is None or vmax is None:
        low, high = np.percentile(values[valid], DEFAULT_PERCENTILES) if valid.any() else (0.0, 1.0)
        vmin = low if vmin is None else vmin
        vmax = high if vmax is None else vmax
    import matplotlib

    lut = (
        (matplotlib.colormaps[cmap](np.linspace(0.0, 1.0, 256))[:, :3] * 255.0)
        .round()
        .astype(np.uint8)
    )
    span = vmax - vmin if vmax > vmin else 1.0
    level = np.clip((values - vmin) / span, 0.0, 1.0)
    image = lut[np.rint(np.where(valid, level, 0.0) * 255.0).astype(np.intp)]  # (H, W, 3)
    image[~valid] = np.asarray(empty_rgb, dtype=np.uint8)
    return image
