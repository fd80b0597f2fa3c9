"""The evaluation inputs: the frame's camera, its controls, a LiDAR-only model and baselines.

`INPUTS` names every input `mf360.train.eval.evaluate` scores (see its docstring); `camera_input`
makes the camera tensor of a camera input and `paired_batches` the derangement that
`camera_shuffled` needs.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from typing import Any

import torch
from torch import Tensor

from mf360.shards.normalize import NormStats, normalize_camera
from mf360.train.baselines import BASELINES

CAMERA_INPUTS = (
    "camera",
    "camera_shuffled",
    "camera_zeros",
    "camera_black",
    "camera_tokens_zero",
)
INPUTS = (*CAMERA_INPUTS, "lidar_only", *BASELINES)
INPUT_LABELS = {
    "camera": "the frame's own camera",
    "camera_shuffled": "another frame's camera (same split)",
    "camera_zeros": "zeros after normalisation",
    "camera_black": "a black raw image",
    "camera_tokens_zero": "camera tokens zeroed at the fusion",
    "lidar_only": "LiDAR-only model (fusion none)",
    "copy_baseline": "no model: nearest visible pixel of the row",
    "interp_baseline": "no model: linear between visible columns",
}


def camera_input(
    name: str, batch: dict[str, Any], stats: NormStats, device: torch.device
) -> Tensor | None:
    """The normalised (N, 3, Hc, Wc) camera tensor of a camera input (see `CAMERA_INPUTS`).

    `camera_shuffled` needs the batch's `camera_other` / `camera_other_valid` (the cameras of the
    frames the derangement assigns, `paired_batches`). None for batches of shards without
    cameras (only a LiDAR-only model takes them).
    """
    if "camera" not in batch:
        return None
    valid = batch["camera_valid"].to(device)
    if name in ("camera", "camera_tokens_zero"):
        return normalize_camera(batch["camera"].to(device), valid, stats)
    if name == "camera_shuffled":
        if "camera_other" not in batch:
            raise ValueError("camera_shuffled needs batches from paired_batches (camera_other)")
        return normalize_camera(
            batch["camera_other"].to(device), batch["camera_other_valid"].to(device), stats
        )
    if name == "camera_zeros":
        cam = batch["camera"]
        return torch.zeros(cam.shape[0], cam.shape[3], cam.shape[1], cam.shape[2], device=device)
    if name == "camera_black":
        return normalize_camera(torch.zeros_like(batch["camera"]).to(device), valid, stats)
    raise ValueError(f"unknown camera input {name!r}; known: {CAMERA_INPUTS}")


def _frames(batches: Iterable[dict[str, Any]]) -> Iterator[tuple[int, Tensor, Tensor]]:
    for batch in batches:
        for k in range(len(batch["sample_id"])):
            yield int(batch["sample_id"][k]), batch["camera"][k], batch["camera_valid"][k]


def paired_batches(make_batches: Any, frames: int) -> tuple[Iterator[dict[str, Any]], int]:
    """Batches with `camera_other` / `camera_other_valid`: the derangement of `camera_shuffled`.

    Frame k of the reading order gets the camera of frame (k + offset) mod n, offset = ceil(n / 2)
    (n >= 2), read by a second pass over the split that starts `offset` frames in: no frame gets
    its own camera, nearby frames of a sequence (near-identical views) are not paired, and memory
    stays one batch.

    Args:
        make_batches: () -> a fresh iterator over the split's batches, the same order every call.
        frames: n, the number of frames it yields.

    Returns:
        (batches with the extra keys and `camera_other_id`, offset).
    """
    if frames < 2:
        raise ValueError("camera_shuffled needs at least 2 frames in a split")
    offset = (frames + 1) // 2

    def others() -> Iterator[tuple[int, Tensor, Tensor]]:
        it = _frames(make_batches())
        for _ in range(offset):
            next(it)
        yield from it
        yield from _frames(make_batches())

    def gen() -> Iterator[dict[str, Any]]:
        other = others()
        for batch in make_batches():
            picked = [next(other) for _ in range(len(batch["sample_id"]))]
            ids = torch.tensor([p[0] for p in picked])
            if bool((ids == batch["sample_id"]).any()):
                raise RuntimeError("camera_shuffled paired a frame with itself")  # cannot happen
            yield {
                **batch,
                "camera_other": torch.stack([p[1] for p in picked]),
                "camera_other_valid": torch.stack([p[2] for p in picked]),
                "camera_other_id": ids,
            }

    return gen(), offset
