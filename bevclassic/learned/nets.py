"""The paper's cross-attention coarse retriever as a torch module, its backbones and loss.

Importing this module needs torch (the ``learned`` extra); the rest of
:mod:`bevclassic.learned` imports it only inside functions.

Architecture (BEVMapMatch, coarse stage)::

    query (C+1, N, N) --backbone--> (F, h, w) --1x1--> BEV tokens (h*w, D) + pos_q
    window (C+1, Hm, Wm) --backbone--> (F, hm, wm) --pool 10x10--> avg 3x3 --1x1-->
                                                   grid tokens (100, D) + pos_g
    cross-attention (8 heads): BEV tokens (plus one for the whole query) query the grid tokens
    -> [mean attended value over observed BEV tokens (D), log attention per cell (100)]
    -> Linear(D + 100, 100) -> logits

The linear head reads the attention map as well as the attended values: the attention
map says directly which cells the BEV tokens matched (the head starts as the identity on
it), whereas reading *which* cell was attended out of a mix of values must be learnt.

The backbone is frozen (the paper freezes DINOv2; ``train_backbone`` fine-tunes the tiny
CNN); everything after it is trained.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from .._optional import require
from ..config import option
from ..grid import grid_shape

torch = require("torch")
nn = torch.nn
F = torch.nn.functional

__all__ = ["ModelConfig", "Backbone", "TinyCNN", "PoolBackbone", "DinoV2Backbone", "build_backbone",
           "CrossAttentionRetriever", "retrieval_loss", "soft_target"]


#: the widest token (``dim``) and tiny-CNN output (``tiny_channels``): the paper's tokens are 256 wide, DINOv2
#: ViT-B's 768; dim=10^6 asked torch for 12 TB (a RuntimeError traceback), tiny_channels=10^6 for 18 TB
MAX_WIDTH = 2048


@dataclass(frozen=True)
class ModelConfig:
    """Architecture of the learned retriever (saved inside every model file).

    Attributes
    ----------
    backbone : "pool" (fixed multi-scale class fractions, no weights: the best on one CPU
        core, see eval/results/learned.md), "tiny" (a small CNN; fine-tune it with
        ``train_backbone``) or "dinov2" (ViT/14 from ``backbone_weights``)
    backbone_weights : local DINOv2 checkpoint path (``backbone="dinov2"`` only)
    train_backbone : fine-tune the backbone too (the paper keeps it frozen)
    resolution : metres per input pixel of both query and map
    query_size_m : side of the square ego area fed to the network
    dim : token width D of the attention
    heads : attention heads (the paper: 8)
    cells : grid cells per side (the paper: 10), or (rows, cols) for a grid that is not
        square (:attr:`grid_shape`); logits = rows * cols
    tiny_channels : output channels of the tiny CNN
    seed : initialisation seed (the frozen tiny CNN's weights depend on it)
    """

    backbone: Literal["tiny", "pool", "dinov2"] = "pool"
    backbone_weights: str = ""
    train_backbone: bool = False
    resolution: float = 4.0
    query_size_m: float = 100.0
    dim: int = option(64, ge=1, le=MAX_WIDTH)
    heads: int = option(8, ge=1, le=64)
    cells: int | tuple[int, int] = 10
    tiny_channels: int = option(64, ge=2, le=MAX_WIDTH)
    seed: int = 0

    def __post_init__(self):
        if self.dim % self.heads:
            raise ValueError(f"dim {self.dim} must be divisible by heads {self.heads}")
        shape = grid_shape(self.cells)
        if self.resolution <= 0 or self.query_size_m <= 0:
            raise ValueError("resolution and query_size_m must be positive")
        # stored as SearchGrid stores it: a square grid as one number
        object.__setattr__(self, "cells", shape[0] if shape[0] == shape[1] else shape)

    @property
    def grid_shape(self) -> tuple[int, int]:
        """(rows, cols) of the grid the model scores."""
        return grid_shape(self.cells)


class Backbone(nn.Module):
    """The feature-extractor interface: (B, C+1, H, W) class stack -> (B, out_channels, h, w).

    ``in_channels`` = classes + validity. Implementations decide their stride; the
    retriever pools map features to the grid and uses query features as tokens.
    """

    out_channels: int

    def forward(self, x):  # pragma: no cover - interface
        raise NotImplementedError


class TinyCNN(Backbone):
    """Four 3x3 conv layers (stride 1, 2, 2, 1): output stride 4, receptive field 19 px."""

    def __init__(self, in_channels: int, channels: int = 64):
        super().__init__()
        c = channels
        self.net = nn.Sequential(
            nn.Conv2d(in_channels, c // 2, 3, 1, 1), nn.ReLU(),
            nn.Conv2d(c // 2, c, 3, 2, 1), nn.ReLU(),
            nn.Conv2d(c, c, 3, 2, 1), nn.ReLU(),
            nn.Conv2d(c, c, 3, 1, 1), nn.ReLU(),
        )
        self.out_channels = c

    def forward(self, x):
        return self.net(x)


class PoolBackbone(Backbone):
    """Fixed multi-scale class fractions: box averages of every input channel over 4, 8 and
    16 px squares centred on each output pixel (output stride 4), plus their logarithms.

    No weights at all, nearly rotation-invariant (a rotated query gives nearly the same
    features at the rotated places), and cheap: a sensible frozen backbone for small
    synthetic training sets, where a CNN learnt from scratch does not reach a rotation-
    invariant description in minutes.
    """

    SCALES = (4, 8, 16)

    def __init__(self, in_channels: int):
        super().__init__()
        self.out_channels = 2 * in_channels * len(self.SCALES)

    def forward(self, x):
        h, w = (x.shape[-2] + 3) // 4, (x.shape[-1] + 3) // 4
        feats = []
        for k in self.SCALES:
            # pad so that output pixel i is centred on input pixels 4i .. 4i+3
            pad = (k - 4) // 2
            p = F.avg_pool2d(F.pad(x, (pad, pad + 3, pad, pad + 3)), k, stride=4)
            feats.append(p[..., :h, :w])
        f = torch.cat(feats, 1)
        return torch.cat([f, torch.log(f + 0.01)], 1)


class DinoV2Backbone(Backbone):
    """DINOv2 ViT/14 on a colour rendering of the class stack (what the network was trained on).

    Each class is painted with its :data:`bevclassic.viz.CLASS_COLORS` colour weighted by
    its fraction; unobserved pixels are dark. The image is resized to the nearest multiple
    of 14 px and ImageNet-normalised.
    """

    def __init__(self, classes, weights: str):
        super().__init__()
        from ..viz import CLASS_COLORS
        from .dinov2 import IMAGENET_MEAN, IMAGENET_STD, load_dinov2

        self.vit = load_dinov2(weights)
        gen = torch.Generator().manual_seed(0)
        cols = [torch.tensor(CLASS_COLORS[c], dtype=torch.float32) / 255 if c in CLASS_COLORS
                else torch.rand(3, generator=gen) for c in classes]
        self.register_buffer("palette", torch.stack(cols, 1), persistent=False)  # (3, C)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.out_channels = self.vit.dim

    def forward(self, x):
        layers, valid = x[:, :-1], x[:, -1:]
        # later classes in the draw order (markings) sit on top of areas: cap the sum at 1
        rgb = torch.einsum("kc,bchw->bkhw", self.palette, layers).clamp(0, 1)
        rgb = rgb * valid + 0.08 * (1 - valid)
        h, w = rgb.shape[-2:]
        th, tw = max(14, round(h / 14) * 14), max(14, round(w / 14) * 14)
        if (th, tw) != (h, w):
            rgb = F.interpolate(rgb, size=(th, tw), mode="bilinear", align_corners=False)
        return self.vit((rgb - self.mean) / self.std)


def build_backbone(cfg: ModelConfig, classes) -> Backbone:
    if cfg.backbone == "pool":
        return PoolBackbone(len(classes) + 1)
    if cfg.backbone == "tiny":
        g = torch.random.fork_rng()
        with g:
            torch.manual_seed(cfg.seed)
            return TinyCNN(len(classes) + 1, cfg.tiny_channels)
    if cfg.backbone == "dinov2":
        if not cfg.backbone_weights:
            from ..errors import ConfigError

            raise ConfigError("backbone 'dinov2' needs backbone_weights: the local path of a DINOv2 "
                              "ViT/14 checkpoint (nothing is downloaded)")
        return DinoV2Backbone(classes, cfg.backbone_weights)
    raise ValueError(f"unknown backbone {cfg.backbone!r}")


class CrossAttentionRetriever(nn.Module):
    """BEV tokens attend over grid tokens; a linear layer gives ``rows * cols`` logits.

    Parameters
    ----------
    cfg : ModelConfig
    classes : class names of the input stacks (C); inputs have C + 1 channels.
    backbone : optional pre-built backbone (else built from ``cfg``).
    """

    def __init__(self, cfg: ModelConfig, classes, backbone: Backbone | None = None):
        super().__init__()
        self.cfg = cfg
        self.classes = tuple(classes)
        self.backbone = backbone if backbone is not None else build_backbone(cfg, classes)
        if not cfg.train_backbone:
            for p in self.backbone.parameters():
                p.requires_grad_(False)
        with torch.random.fork_rng():
            torch.manual_seed(cfg.seed + 1)
            d = cfg.dim
            n_cells = cfg.grid_shape[0] * cfg.grid_shape[1]
            fch = self.backbone.out_channels
            self.proj_query = nn.Conv2d(fch, d, 1)
            self.proj_map = nn.Conv2d(fch, d, 1)
            n_q = self._query_token_side()
            self.pos_query = nn.Parameter(torch.randn(1, n_q * n_q, d) * 0.02)
            self.pos_grid = nn.Parameter(torch.randn(1, n_cells, d) * 0.02)
            self.norm_q = nn.LayerNorm(d)
            self.norm_g = nn.LayerNorm(d)
            self.attn = nn.MultiheadAttention(d, cfg.heads, batch_first=True)
            self.pos_whole = nn.Parameter(torch.randn(1, 1, d) * 0.02)
            self.norm_out = nn.LayerNorm(d)
            # reads the attended values and the attention map; starts as "logit = log attention"
            self.head = nn.Linear(d + n_cells, n_cells)
            with torch.no_grad():
                self.head.weight[:, :d].mul_(0.1)
                self.head.weight[:, d:].copy_(torch.eye(n_cells))
                self.head.bias.zero_()

    def _query_token_side(self) -> int:
        n = int(round(self.cfg.query_size_m / self.cfg.resolution))
        with torch.no_grad():
            was = self.backbone.training
            self.backbone.eval()
            side = self.backbone(torch.zeros(1, len(self.classes) + 1, n, n)).shape[-1]
            self.backbone.train(was)
        return int(side)

    def train(self, mode: bool = True):
        super().train(mode)
        if not self.cfg.train_backbone:
            self.backbone.eval()  # frozen: no dropout / statistics updates
        return self

    def _features(self, x):
        if self.cfg.train_backbone:
            return self.backbone(x)
        with torch.no_grad():
            return self.backbone(x)

    def encode_map(self, maps):
        """(B, C+1, Hm, Wm) -> grid tokens (B, rows*cols, D), row-major from the north-west."""
        f = self._features(maps)
        cells = F.adaptive_avg_pool2d(f, self.cfg.grid_shape)
        # the paper's base grid: each cell described by its 3x3 neighbourhood
        cells = F.avg_pool2d(cells, 3, stride=1, padding=1, count_include_pad=False)
        tok = self.proj_map(cells).flatten(2).transpose(1, 2)
        return self.norm_g(tok + self.pos_grid)

    def score(self, queries, grid_tokens):
        """(B, C+1, N, N) queries and (B, rows*cols, D) grid tokens -> (B, rows*cols) logits."""
        f = self._features(queries)
        tok = self.proj_query(f).flatten(2).transpose(1, 2)
        if tok.shape[1] != self.pos_query.shape[1]:
            raise ValueError(f"query gives {tok.shape[1]} tokens, the model was built for "
                             f"{self.pos_query.shape[1]} (query_size_m / resolution changed?)")
        # unobserved parts of the query say nothing: weight tokens by observed fraction
        valid = F.adaptive_avg_pool2d(queries[:, -1:], f.shape[-2:]).flatten(1)
        w = valid / valid.sum(1, keepdim=True).clamp_min(1e-6)
        # one more BEV token for the query as a whole (its observed mean), then the local ones
        whole = (tok * w.unsqueeze(-1)).sum(1, keepdim=True)
        tok = torch.cat([self.norm_q(whole + self.pos_whole), self.norm_q(tok + self.pos_query)], 1)
        w = torch.cat([torch.full_like(w[:, :1], 0.5), 0.5 * w], 1)
        out, att = self.attn(tok, grid_tokens, grid_tokens, need_weights=True, average_attn_weights=True)
        out = self.norm_out(out)
        pooled = (out * w.unsqueeze(-1)).sum(1)
        # how much the BEV tokens attended to each cell, as a log-ratio to uniform attention
        k = att.shape[-1]
        attended = torch.log((att * w.unsqueeze(-1)).sum(1) * k + 1e-4)
        return self.head(torch.cat([pooled, attended], 1))

    def forward(self, queries, maps):
        return self.score(queries, self.encode_map(maps))


def soft_target(dist2, sigma_d: float):
    """Normalised Gaussian over cell centres: (B, K) squared metres -> (B, K) summing to 1."""
    logits = -dist2 / (2.0 * sigma_d * sigma_d)
    return torch.softmax(logits, dim=1)


def retrieval_loss(logits, target_index, dist2, *, lambda_ce: float = 1.0, sigma_d: float = 25.0):
    """The paper's loss: mean BCE-with-logits against the one-hot cell plus
    ``lambda_ce`` x cross-entropy against the Gaussian soft target.

    Parameters
    ----------
    logits : (B, K) float
    target_index : (B,) long, flat index of the true cell
    dist2 : (B, K) float, squared metres from the truth to each cell centre
    """
    onehot = F.one_hot(target_index, logits.shape[1]).to(logits.dtype)
    bce = F.binary_cross_entropy_with_logits(logits, onehot)
    ce = -(soft_target(dist2, sigma_d) * F.log_softmax(logits, dim=1)).sum(1).mean()
    return bce + lambda_ce * ce


def model_to_checkpoint(model: CrossAttentionRetriever, *, extra: dict | None = None) -> dict:
    """What a model file holds: format tag, config, classes, trained weights.

    A DINOv2 backbone is frozen and large: its weights stay in their own file
    (``cfg.backbone_weights``) and are not copied.
    """
    from ..config import to_mapping

    sd = model.state_dict()
    if model.cfg.backbone == "dinov2" and not model.cfg.train_backbone:
        sd = {k: v for k, v in sd.items() if not k.startswith("backbone.")}
    return {"format": "bevclassic-learned-retriever", "version": 1, "config": to_mapping(model.cfg),
            "classes": list(model.classes), "state_dict": sd, "meta": dict(extra or {})}


def model_from_checkpoint(ckpt: dict, *, backbone_weights: str = "") -> CrossAttentionRetriever:
    from ..config import from_mapping

    cfg = from_mapping(ModelConfig, ckpt["config"], where="model.config")
    if backbone_weights:
        import dataclasses

        cfg = dataclasses.replace(cfg, backbone_weights=backbone_weights)
    model = CrossAttentionRetriever(cfg, ckpt["classes"])
    strict = not (cfg.backbone == "dinov2" and not cfg.train_backbone)
    try:
        missing, unexpected = model.load_state_dict(ckpt["state_dict"], strict=False)
    except RuntimeError as exc:
        raise ValueError("the weights do not fit this version's architecture (a model written by "
                         f"another bevclassic version? retrain it): {str(exc).splitlines()[-1].strip()}") from None
    if unexpected or (strict and missing) or any(not k.startswith("backbone.") for k in missing):
        raise ValueError(f"model weights do not fit the saved config (missing {missing[:5]}, "
                         f"unexpected {unexpected[:5]})")
    model.eval()
    return model


def count_parameters(model) -> tuple[int, int]:
    """(trainable, total) parameter counts."""
    tr = sum(p.numel() for p in model.parameters() if p.requires_grad)
    return tr, sum(p.numel() for p in model.parameters())


def save_model(path, model: CrossAttentionRetriever, *, meta: dict | None = None) -> None:
    """Write a model file (atomically): :func:`model_to_checkpoint` via ``torch.save``."""
    import io
    from pathlib import Path

    from .._io import atomic_write_bytes

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # through a temp file of a unique name beside it (the fixed MODEL.tmp was shared by two trainings into
    # one --out, and replaced a file of that name that was not ours); a failed write leaves no temp file
    buf = io.BytesIO()
    torch.save(model_to_checkpoint(model, extra=meta), buf)
    atomic_write_bytes(path, buf.getbuffer())


def load_model(path, *, backbone_weights: str = "", device: str = "cpu") -> CrossAttentionRetriever:
    """Read a model file written by :func:`save_model` / ``bevclassic train-retriever``.

    Raises
    ------
    InputError
        Missing file, not a bevclassic retriever model, or weights that do not fit.
    """
    from pathlib import Path

    from ..errors import InputError

    from .torchfile import load_error_text, torch_file_problem

    path = Path(path)
    if path.is_dir():
        raise InputError("is a folder, not a model file", file=path, key="model")
    if not path.is_file():
        raise InputError("model file not found (train one with: bevclassic train-retriever "
                         "DATASET --out MODEL)", file=path, key="model")
    problem = torch_file_problem(path)
    if problem:
        raise InputError(f"{problem} (a model file is written by bevclassic train-retriever)", file=path, key="model")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure means "not a model file"
        raise InputError(f"cannot read a torch file ({load_error_text(exc)})", file=path, key="model") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != "bevclassic-learned-retriever":
        raise InputError("not a bevclassic learned-retriever model (no 'format' tag)", file=path,
                         key="model")
    if ckpt.get("version") != 1:
        raise InputError(f"unsupported model version {ckpt.get('version')!r}", file=path, key="model")
    try:
        model = model_from_checkpoint(ckpt, backbone_weights=backbone_weights)
    except (ValueError, KeyError) as exc:
        raise InputError(str(exc), file=path, key="model") from None
    model.meta = dict(ckpt.get("meta", {}))
    return model.to(device)
