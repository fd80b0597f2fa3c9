"""AdamW parameter groups for fine-tuning: layer-wise lr decay (BEiT / MAE fine-tuning), no decay on norms.

Layer ids come from the backbone (`LidarEncoder.layer_id`: the patch embedding and class token 0,
encoder block i is i + 1, the encoder's final norm `depth + 1`; `FusedBackbone.layer_id` counts on
through the fusion and the decoder); the head is `depth + 1`. A parameter of layer j trains at `lr * layer_decay ** (depth + 1 - j)`:
the head at the full lr, the last block at `lr * layer_decay`, the patch embedding at
`lr * layer_decay ** (depth + 1)`. `layer_decay = 1` gives every parameter the same lr. Biases,
norms and the class token get no weight decay. Frozen parameters (`requires_grad` False) are left
out, so AdamW never touches them. Head and backbone parameters are in separate groups (`"backbone"`),
so a schedule can hold the backbone still while the head trains (`FinetuneConfig.head_steps`).
"""

from __future__ import annotations

from typing import Any

from torch import nn

from mf360.finetune.head import SegmentationNet


def layer_id(net: SegmentationNet, name: str) -> int:
    """Layer id of a `SegmentationNet` parameter name (see the module docstring)."""
    if name.startswith("encoder."):
        return net.encoder.layer_id(name.removeprefix("encoder."))
    return net.encoder.depth + 1  # the head


def param_groups(
    net: SegmentationNet, lr: float, weight_decay: float, layer_decay: float = 1.0
) -> list[dict[str, Any]]:
    """AdamW groups with their own `lr` (LambdaLR scales each from it) and `lr_scale`."""
    if not 0.0 < layer_decay <= 1.0:
        raise ValueError(f"layer_decay must be in (0, 1], got {layer_decay}")
    depth = net.encoder.depth
    groups: dict[tuple[int, bool, bool], dict[str, Any]] = {}
    for name, param in net.named_parameters():
        if not param.requires_grad:
            continue
        layer = layer_id(net, name)
        no_decay = param.ndim <= 1 or name.endswith("_token")
        backbone = name.startswith("encoder.")
        key = (layer, not backbone, no_decay)
        group = groups.get(key)
        if group is None:
            scale = layer_decay ** (depth + 1 - layer)
            group = groups[key] = {
                "params": [],
                "weight_decay": 0.0 if no_decay else weight_decay,
                "lr": lr * scale,
                "lr_scale": scale,
                "layer": layer,
                "backbone": backbone,
            }
        group["params"].append(param)
    return [groups[k] for k in sorted(groups)]


def trainable_parameters(module: nn.Module) -> int:
    """Number of parameters that receive gradients."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)
