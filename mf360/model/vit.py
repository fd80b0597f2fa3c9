"""Small ViT building blocks: patch embedding, 2-D sin-cos positions, self- and cross-attention.

Written after timm's ``vision_transformer.py`` and facebookresearch/mae, without depending on
either. Grids are ``(rows, cols)`` tuples throughout: a 64 x 1024 panorama with 8 x 8 patches is
an 8 x 128 grid, never ``int(sqrt(L))``. All attention goes through
``torch.nn.functional.scaled_dot_product_attention`` so that fused kernels are used on GPU and
``torch.autocast`` / ``torch.compile`` work unchanged.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

LAYER_NORM_EPS = 1e-6  # as in MAE


def sincos_pos_embed_1d(embed_dim: int, positions: Tensor) -> Tensor:
    """1-D sin-cos embedding (Transformer / MAE form).

    Args:
        embed_dim: output width D, even.
        positions: (M,) float positions.

    Returns:
        (M, D) float32: ``[sin(pos * omega_k), cos(pos * omega_k)]`` with
        ``omega_k = 10000 ** (-k / (D / 2))``, k = 0 .. D/2 - 1.
    """
    if embed_dim % 2:
        raise ValueError(f"1-D sin-cos embedding needs an even width, got {embed_dim}")
    half = embed_dim // 2
    omega = torch.arange(half, dtype=torch.float64, device=positions.device) / half
    omega = 1.0 / 10000.0**omega  # (D/2,)
    angles = positions.to(torch.float64)[:, None] * omega[None, :]  # [M, D/2]
    return torch.cat([torch.sin(angles), torch.cos(angles)], dim=1).to(torch.float32)


def sincos_pos_embed_2d(
    embed_dim: int, grid_size: tuple[int, int], device: torch.device | str | None = None
) -> Tensor:
    """Fixed 2-D sin-cos position embedding for a rectangular patch grid.

    As in MAE's ``get_2d_sincos_pos_embed``: the first half of the channels encodes the patch
    column, the second half the patch row, each with :func:`sincos_pos_embed_1d`.

    Args:
        embed_dim: width D, a multiple of 4.
        grid_size: (rows, cols) of the patch grid.
        device: where to build it (``None``: the current default device, so that a model built
            under ``torch.device("meta")`` stays on meta).

    Returns:
        (rows * cols, D) float32, token ``i * cols + j`` for grid row i, column j (row-major, the
        order of :func:`mf360.model.mae.patchify`).
    """
    if embed_dim % 4:
        raise ValueError(f"2-D sin-cos embedding needs a width divisible by 4, got {embed_dim}")
    rows, cols = grid_size
    row = torch.arange(rows, dtype=torch.float64, device=device)
    col = torch.arange(cols, dtype=torch.float64, device=device)
    grid_row, grid_col = torch.meshgrid(row, col, indexing="ij")  # [rows, cols] each
    emb_col = sincos_pos_embed_1d(embed_dim // 2, grid_col.reshape(-1))
    emb_row = sincos_pos_embed_1d(embed_dim // 2, grid_row.reshape(-1))
    return torch.cat([emb_col, emb_row], dim=1)  # [rows * cols, D]


class PatchEmbed(nn.Module):
    """Image to patch tokens by a strided convolution.

    Args:
        img_size: (H, W) in pixels, each a multiple of ``patch_size``.
        patch_size: square patch side in pixels.
        in_chans: input channels C.
        embed_dim: token width D.
    """

    def __init__(self, img_size: tuple[int, int], patch_size: int, in_chans: int, embed_dim: int):
        super().__init__()
        height, width = img_size
        if height % patch_size or width % patch_size:
            raise ValueError(
                f"image size {height} x {width} is not a multiple of the patch size {patch_size}"
            )
        self.img_size = (height, width)
        self.patch_size = patch_size
        self.in_chans = in_chans
        self.grid_size = (height // patch_size, width // patch_size)
        self.num_patches = self.grid_size[0] * self.grid_size[1]
        self.proj = nn.Conv2d(in_chans, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: Tensor) -> Tensor:
        """(N, C, H, W) float -> (N, L, D) tokens, L = rows * cols in row-major order."""
        if x.ndim != 4 or tuple(x.shape[1:]) != (self.in_chans, *self.img_size):
            raise ValueError(
                f"expected input (N, {self.in_chans}, {self.img_size[0]}, {self.img_size[1]}), "
                f"got {tuple(x.shape)}"
            )
        return self.proj(x).flatten(2).transpose(1, 2)  # [N, L, D]


class Mlp(nn.Module):
    """Two linear layers with GELU between."""

    def __init__(self, dim: int, hidden_dim: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden_dim)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden_dim, dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


def _split_heads(x: Tensor, num_heads: int) -> Tensor:
    n, length, width = x.shape
    return x.reshape(n, length, num_heads, width // num_heads).transpose(1, 2)  # [N, h, L, d]


def _merge_heads(x: Tensor) -> Tensor:
    n, heads, length, head_dim = x.shape
    return x.transpose(1, 2).reshape(n, length, heads * head_dim)  # [N, L, h * d]


class Attention(nn.Module):
    """Multi-head self-attention.

    Args:
        dim: token width D.
        num_heads: number of heads.
        head_dim: width of one head; ``None``: ``dim // num_heads`` (``dim`` must divide). The
            attention works in ``num_heads * head_dim`` channels (vit-pytorch's ``dim_head``),
            projected back to ``dim``.
    """

    def __init__(self, dim: int, num_heads: int, head_dim: int | None = None):
        super().__init__()
        if head_dim is None:
            if dim % num_heads:
                raise ValueError(f"width {dim} is not divisible by {num_heads} heads")
            head_dim = dim // num_heads
        self.num_heads = num_heads
        inner = num_heads * head_dim
        self.qkv = nn.Linear(dim, 3 * inner)
        self.proj = nn.Linear(inner, dim)

    def forward(self, x: Tensor) -> Tensor:
        """(N, L, D) -> (N, L, D)."""
        q, k, v = self.qkv(x).chunk(3, dim=-1)
        q, k, v = (_split_heads(t, self.num_heads) for t in (q, k, v))
        out = F.scaled_dot_product_attention(q, k, v)
        return self.proj(_merge_heads(out))


class CrossAttention(nn.Module):
    """Multi-head cross-attention: ``x`` gives the queries, ``context`` the keys and values.

    Args:
        dim: query token width.
        context_dim: key/value token width.
        num_heads: number of heads.
        attn_dim: width of the attention itself (q, k, v); defaults to ``dim``. The output is
            projected back to ``dim``.
    """

    def __init__(self, dim: int, context_dim: int, num_heads: int, attn_dim: int | None = None):
        super().__init__()
        attn_dim = dim if attn_dim is None else attn_dim
        if attn_dim % num_heads:
            raise ValueError(f"attention width {attn_dim} is not divisible by {num_heads} heads")
        self.num_heads = num_heads
        self.q = nn.Linear(dim, attn_dim)
        self.kv = nn.Linear(context_dim, 2 * attn_dim)
        self.proj = nn.Linear(attn_dim, dim)

    def forward(self, x: Tensor, context: Tensor, bias: Tensor | None = None) -> Tensor:
        """x (N, Lq, dim), context (N, Lk, context_dim), bias (Lq, Lk) added to the logits -> (N, Lq, dim)."""
        q = _split_heads(self.q(x), self.num_heads)
        k, v = (_split_heads(t, self.num_heads) for t in self.kv(context).chunk(2, dim=-1))
        bias = None if bias is None else bias.to(q.dtype)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=bias)  # [N, h, Lq, d]
        return self.proj(_merge_heads(out))


class Block(nn.Module):
    """Pre-norm transformer block: ``x + attn(norm(x))``, then ``x + mlp(norm(x))``.

    Args:
        dim: token width; num_heads: attention heads.
        mlp_dim: MLP hidden width.
        head_dim: width of one attention head (``None``: ``dim // num_heads``).
    """

    def __init__(self, dim: int, num_heads: int, mlp_dim: int, head_dim: int | None = None):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=LAYER_NORM_EPS)
        self.attn = Attention(dim, num_heads, head_dim)
        self.norm2 = nn.LayerNorm(dim, eps=LAYER_NORM_EPS)
        self.mlp = Mlp(dim, mlp_dim)

    def forward(self, x: Tensor) -> Tensor:
        """(N, L, D) -> (N, L, D)."""
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class CrossBlock(nn.Module):
    """Pre-norm cross-attention block: ``x + xattn(norm(x), norm(context))``, then ``x + mlp(norm(x))``.

    Args:
        dim: query token width (the residual stream).
        context_dim: key/value token width.
        num_heads: number of heads.
        mlp_dim: MLP hidden width; 0 = no MLP (CrossViT's cross-attention layers have none).
        attn_dim: width of the attention; defaults to ``dim``.
    """

    def __init__(
        self,
        dim: int,
        context_dim: int,
        num_heads: int,
        mlp_dim: int,
        attn_dim: int | None = None,
    ):
        super().__init__()
        self.norm_q = nn.LayerNorm(dim, eps=LAYER_NORM_EPS)
        self.norm_kv = nn.LayerNorm(context_dim, eps=LAYER_NORM_EPS)
        self.attn = CrossAttention(dim, context_dim, num_heads, attn_dim)
        self.norm2 = nn.LayerNorm(dim, eps=LAYER_NORM_EPS) if mlp_dim else None
        self.mlp = Mlp(dim, mlp_dim) if mlp_dim else None

    def forward(self, x: Tensor, context: Tensor, bias: Tensor | None = None) -> Tensor:
        """x (N, Lq, dim), context (N, Lk, context_dim), optional (Lq, Lk) logit bias -> (N, Lq, dim)."""
        x = x + self.attn(self.norm_q(x), self.norm_kv(context), bias)
        return x if self.mlp is None else x + self.mlp(self.norm2(x))


class ViT(nn.Module):
    """Plain ViT encoder without class token or masking (used for the camera image).

    Fixed 2-D sin-cos positions are added to the patch tokens, then ``depth`` blocks and a final
    LayerNorm.

    Args:
        img_size: (H, W) in pixels.
        patch_size: patch side in pixels.
        in_chans: input channels.
        embed_dim: token width D, a multiple of 4.
        depth: number of blocks.
        num_heads: attention heads.
        mlp_dim: MLP hidden width.
        head_dim: width of one head (``None``: D / heads).
    """

    def __init__(
        self,
        img_size: tuple[int, int],
        patch_size: int,
        in_chans: int,
        embed_dim: int,
        depth: int,
        num_heads: int,
        mlp_dim: int,
        head_dim: int | None = None,
    ):
        super().__init__()
        self.patch_embed = PatchEmbed(img_size, patch_size, in_chans, embed_dim)
        self.grid_size = self.patch_embed.grid_size
        pos = sincos_pos_embed_2d(embed_dim, self.grid_size)[None]  # [1, L, D]
        # Recomputed from the config, so not part of the state dict.
        self.register_buffer("pos_embed", pos, persistent=False)
        self.blocks = nn.ModuleList(
            Block(embed_dim, num_heads, mlp_dim, head_dim) for _ in range(depth)
        )
        self.norm = nn.LayerNorm(embed_dim, eps=LAYER_NORM_EPS)

    def forward(self, x: Tensor) -> Tensor:
        """(N, C, H, W) -> (N, L, D), L = rows * cols of ``grid_size``."""
        x = self.patch_embed(x) + self.pos_embed
        for blk in self.blocks:
            x = blk(x)
        return self.norm(x)


def init_weights(module: nn.Module) -> None:
    """MAE initialisation, for ``module.apply``: xavier-uniform linears and patch convs, zero
    biases, unit LayerNorms."""
    if isinstance(module, nn.Linear):
        nn.init.xavier_uniform_(module.weight)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.LayerNorm):
        nn.init.ones_(module.weight)
        nn.init.zeros_(module.bias)
    elif isinstance(module, PatchEmbed):
        # As a linear layer over the flattened patch (MAE).
        weight = module.proj.weight
        nn.init.xavier_uniform_(weight.view(weight.shape[0], -1))
        nn.init.zeros_(module.proj.bias)
