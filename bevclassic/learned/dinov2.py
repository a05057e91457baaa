"""DINOv2 vision transformer, built locally and loaded from a checkpoint file (torch).

The architecture follows the official ``dinov2_vit{s,b,l}14`` models (patch 14,
LayerScale, pre-norm blocks, learned position embeddings interpolated to the input
size, optional register tokens), so the official ``*_pretrain.pth`` state dicts load
unchanged. Nothing is downloaded: the checkpoint is a local file. Its size (embed
dim, depth, heads = dim / 64, MLP width, registers) is read from the state dict.

Importing this module needs torch (the ``learned`` extra).
"""
from __future__ import annotations

import math
from pathlib import Path

from .._optional import require
from ..errors import InputError

torch = require("torch")
nn = torch.nn
F = torch.nn.functional

__all__ = ["DinoV2", "load_dinov2", "IMAGENET_MEAN", "IMAGENET_STD"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
PATCH = 14


class _Attention(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, dim * 3)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x):
        b, n, d = x.shape
        qkv = self.qkv(x).reshape(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2])
        return self.proj(out.transpose(1, 2).reshape(b, n, d))


class _Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x)))


class _LayerScale(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), 1e-5))

    def forward(self, x):
        return x * self.gamma


class _Block(nn.Module):
    def __init__(self, dim: int, heads: int, hidden: int):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = _Attention(dim, heads)
        self.ls1 = _LayerScale(dim)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = _Mlp(dim, hidden)
        self.ls2 = _LayerScale(dim)

    def forward(self, x):
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class _PatchEmbed(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.proj = nn.Conv2d(3, dim, PATCH, PATCH)

    def forward(self, x):
        return self.proj(x)


class DinoV2(nn.Module):
    """A DINOv2 ViT/14 returning the normalised patch tokens as a feature map.

    Parameters
    ----------
    dim, depth, heads, mlp_hidden : transformer size (ViT-B/14: 768, 12, 12, 3072;
        ViT-L/14: 1024, 24, 16, 4096).
    pos_grid : side of the position-embedding grid of the checkpoint (37 for 518 px).
    registers : number of register tokens (0 for the original models).

    Forward: (B, 3, H, W) ImageNet-normalised RGB, H and W multiples of 14 ->
    (B, dim, H / 14, W / 14) float32.
    """

    def __init__(self, *, dim: int, depth: int, heads: int, mlp_hidden: int, pos_grid: int = 37,
                 registers: int = 0):
        super().__init__()
        self.dim = dim
        self.patch_embed = _PatchEmbed(dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + pos_grid * pos_grid, dim))
        self.mask_token = nn.Parameter(torch.zeros(1, dim))
        self.register_tokens = nn.Parameter(torch.zeros(1, registers, dim)) if registers else None
        self.blocks = nn.ModuleList(_Block(dim, heads, mlp_hidden) for _ in range(depth))
        self.norm = nn.LayerNorm(dim, eps=1e-6)
        self.pos_grid = pos_grid

    def _pos(self, h: int, w: int):
        cls_pos, grid = self.pos_embed[:, :1], self.pos_embed[:, 1:]
        if (h, w) != (self.pos_grid, self.pos_grid):
            g = grid.reshape(1, self.pos_grid, self.pos_grid, self.dim).permute(0, 3, 1, 2)
            g = F.interpolate(g, size=(h, w), mode="bicubic", align_corners=False)
            grid = g.permute(0, 2, 3, 1).reshape(1, h * w, self.dim)
        return torch.cat([cls_pos, grid], 1)

    def forward(self, x):
        b, _, H, W = x.shape
        if H % PATCH or W % PATCH:
            raise ValueError(f"DINOv2 input must be a multiple of {PATCH} px, got {H} x {W}")
        h, w = H // PATCH, W // PATCH
        t = self.patch_embed(x).flatten(2).transpose(1, 2)
        t = torch.cat([self.cls_token.expand(b, -1, -1), t], 1) + self._pos(h, w)
        if self.register_tokens is not None:
            t = torch.cat([t[:, :1], self.register_tokens.expand(b, -1, -1), t[:, 1:]], 1)
        for blk in self.blocks:
            t = blk(t)
        t = self.norm(t)[:, -h * w:]
        return t.transpose(1, 2).reshape(b, self.dim, h, w)


def _unwrap(obj):
    # checkpoints are sometimes saved as {"model": sd}, {"teacher": sd} or {"state_dict": sd}
    for key in ("teacher", "model", "state_dict"):
        if isinstance(obj, dict) and key in obj and isinstance(obj[key], dict):
            obj = obj[key]
    if not isinstance(obj, dict):
        return None
    prefixes = ("backbone.", "module.")
    out = {}
    for k, v in obj.items():
        for p in prefixes:
            if k.startswith(p):
                k = k[len(p):]
        out[k] = v
    return out


def load_dinov2(path: str | Path) -> DinoV2:
    """Build a :class:`DinoV2` from a local state-dict checkpoint (e.g. the official
    ``dinov2_vitb14_pretrain.pth``), in eval mode with gradients off.

    Raises
    ------
    InputError
        The file is missing, is not a torch checkpoint, or is not a DINOv2 ViT/14 state dict.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("DINOv2 checkpoint not found (nothing is downloaded: pass the local "
                         "path of e.g. dinov2_vitb14_pretrain.pth)", file=path, key="backbone_weights")
    from .torchfile import load_error_text, torch_file_problem

    problem = torch_file_problem(path)
    if problem:
        raise InputError(problem, file=path, key="backbone_weights")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure means "not a checkpoint"
        raise InputError(f"cannot read a torch state dict ({load_error_text(exc)})",
                         file=path, key="backbone_weights") from None
    sd = _unwrap(obj)
    need = ("cls_token", "pos_embed", "patch_embed.proj.weight", "norm.weight", "blocks.0.mlp.fc1.weight")
    if sd is None or any(k not in sd for k in need):
        missing = [k for k in need if sd is None or k not in sd]
        raise InputError(f"not a DINOv2 ViT/14 state dict (missing {', '.join(missing)})", file=path,
                         key="backbone_weights")
    dim = int(sd["cls_token"].shape[-1])
    if tuple(sd["patch_embed.proj.weight"].shape[-2:]) != (PATCH, PATCH):
        raise InputError(f"patch size {tuple(sd['patch_embed.proj.weight'].shape[-2:])} is not 14",
                         file=path, key="backbone_weights")
    depth = 1 + max(int(k.split(".")[1]) for k in sd if k.startswith("blocks."))
    n_pos = int(sd["pos_embed"].shape[1]) - 1
    grid = int(round(math.sqrt(n_pos)))
    registers = int(sd["register_tokens"].shape[1]) if "register_tokens" in sd else 0
    model = DinoV2(dim=dim, depth=depth, heads=max(1, dim // 64),
                   mlp_hidden=int(sd["blocks.0.mlp.fc1.weight"].shape[0]), pos_grid=grid,
                   registers=registers)
    try:
        model.load_state_dict(sd, strict=True)
    except RuntimeError as exc:
        raise InputError(f"state dict does not fit a DINOv2 ViT/14 ({exc})", file=path,
                         key="backbone_weights") from None
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    return model
