"""DINO-WM's networks, written from its fact sheet: the frozen patch encoders (a small CNN
trained here, and the DINOv2 ViT-S/14 architecture for official weights from a local file), and
the ViT predictor with a frame-causal mask."""

from __future__ import annotations

import hashlib
import math
import os

import torch
import torch.nn as nn
import torch.nn.functional as F


class EncoderWeightsError(ValueError):
    """A local encoder weight file is missing, has the wrong checksum, or the wrong shapes."""


def _resize(frames: torch.Tensor, size: int) -> torch.Tensor:
    if frames.shape[-1] == size and frames.shape[-2] == size:
        return frames
    return F.interpolate(frames, size=(size, size), mode="bilinear", align_corners=False)


class PatchCNN(nn.Module):
    """Frames (B, 3, S, S) in [-1, 1] to patch tokens (B, P, D): two stride-2 convolutions, a
    patch-size/4 convolution of stride patch-size/4, and a LayerNorm per token. Trained here as
    an autoencoder on Push-T frames and then frozen; it is **not** DINOv2."""

    def __init__(self, image_size: int, patch_size: int, emb_dim: int):
        super().__init__()
        self.image_size, self.patch_size, self.emb_dim = image_size, patch_size, emb_dim
        k = patch_size // 4
        self.net = nn.Sequential(
            nn.Conv2d(3, 32, 4, 2, 1),
            nn.GELU(),
            nn.Conv2d(32, 64, 4, 2, 1),
            nn.GELU(),
            nn.Conv2d(64, emb_dim, k, k),
        )
        self.norm = nn.LayerNorm(emb_dim)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        x = self.net(_resize(frames, self.image_size))
        return self.norm(x.flatten(2).transpose(1, 2))


class PatchDecoder(nn.Module):
    """Patch tokens back to frames: the pretraining decoder of :class:`PatchCNN` (not part of
    the world model; DINO-WM's decoder likewise never reaches its predictor)."""

    def __init__(self, image_size: int, patch_size: int, emb_dim: int):
        super().__init__()
        self.grid = image_size // patch_size
        k = patch_size // 4
        self.net = nn.Sequential(
            nn.ConvTranspose2d(emb_dim, 64, k, k),
            nn.GELU(),
            nn.ConvTranspose2d(64, 32, 4, 2, 1),
            nn.GELU(),
            nn.ConvTranspose2d(32, 3, 4, 2, 1),
        )

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        b, p, d = tokens.shape
        x = tokens.transpose(1, 2).reshape(b, d, self.grid, self.grid)
        return self.net(x)


# ---------------------------------------------------------------------------- DINOv2 ViT-S/14
class _DinoAttention(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        q, k, v = self.qkv(x).view(b, n, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(q, k, v)
        return self.proj(out.transpose(1, 2).reshape(b, n, c))


class _DinoMlp(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1, self.fc2 = nn.Linear(dim, hidden), nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class _LayerScale(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.gamma = nn.Parameter(1e-5 * torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class _DinoBlock(nn.Module):
    def __init__(self, dim: int, heads: int, mlp_ratio: int = 4):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = _DinoAttention(dim, heads)
        self.ls1 = _LayerScale(dim)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = _DinoMlp(dim, mlp_ratio * dim)
        self.ls2 = _LayerScale(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class DinoV2ViTS14(nn.Module):
    """The DINOv2 ViT-S/14 architecture (no registers) under the official parameter names, so
    ``dinov2_vits14_pretrain.pth`` loads with ``strict=True``. ``forward`` returns the
    post-final-LayerNorm patch tokens (``x_norm_patchtokens``, CLS dropped) of frames resized to
    ``image_size`` (DINO-WM: 196, giving 14×14 = 196 patches × 384)."""

    dim, depth, heads, patch = 384, 12, 6, 14
    pretrain_grid = 37  # the official pos_embed is for 518-px inputs: 37×37 patches + CLS

    def __init__(self, image_size: int = 196):
        super().__init__()
        self.image_size = image_size
        d = self.dim
        self.patch_embed = nn.Module()
        self.patch_embed.proj = nn.Conv2d(3, d, self.patch, self.patch)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, d))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + self.pretrain_grid**2, d))
        self.mask_token = nn.Parameter(torch.zeros(1, d))
        self.blocks = nn.ModuleList([_DinoBlock(d, self.heads) for _ in range(self.depth)])
        self.norm = nn.LayerNorm(d, eps=1e-6)
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)

    def _pos(self, grid: int) -> torch.Tensor:
        cls, patch = self.pos_embed[:, :1], self.pos_embed[:, 1:]
        if grid == self.pretrain_grid:
            return self.pos_embed
        g0 = self.pretrain_grid
        patch = patch.reshape(1, g0, g0, self.dim).permute(0, 3, 1, 2)
        patch = F.interpolate(patch, size=(grid, grid), mode="bicubic", align_corners=False)
        return torch.cat([cls, patch.permute(0, 2, 3, 1).reshape(1, grid * grid, self.dim)], 1)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        x = self.patch_embed.proj(_resize(frames, self.image_size))
        grid = x.shape[-1]
        x = x.flatten(2).transpose(1, 2)
        x = torch.cat([self.cls_token.expand(x.shape[0], -1, -1), x], 1) + self._pos(grid)
        for blk in self.blocks:
            x = blk(x)
        return self.norm(x)[:, 1:]


def sha256_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def load_dinov2_weights(module: DinoV2ViTS14, path: str | os.PathLike, sha256: str | None) -> str:
    """Load official ViT-S/14 weights from a local file into ``module``: the file must exist,
    match ``sha256`` when given, load with ``weights_only=True`` and have exactly the module's
    names and shapes. Returns the file's sha256."""
    if not path or not os.path.isfile(path):
        raise EncoderWeightsError(
            f"DINOv2 weights {path!r} not found: give encoder_path, a local copy of "
            "dinov2_vits14_pretrain.pth (it cannot be downloaded here)"
        )
    digest = sha256_file(path)
    if sha256 is not None and digest != sha256.lower():
        raise EncoderWeightsError(f"{path}: sha256 {digest} does not match the expected {sha256}")
    sd = torch.load(path, map_location="cpu", weights_only=True)
    own = module.state_dict()
    missing, extra = sorted(set(own) - set(sd)), sorted(set(sd) - set(own))
    if missing or extra:
        raise EncoderWeightsError(
            f"{path}: not a DINOv2 ViT-S/14 state dict (missing {missing[:3]}, extra {extra[:3]})"
        )
    for k, v in own.items():
        if tuple(sd[k].shape) != tuple(v.shape):
            raise EncoderWeightsError(
                f"{path}: {k} has shape {tuple(sd[k].shape)}, expected {tuple(v.shape)}"
            )
    module.load_state_dict(sd, strict=True)
    return digest


# ---------------------------------------------------------------------------- the predictor
def frame_causal_mask(frames: int, patches: int, device=None) -> torch.Tensor:
    """(T·P, T·P) bool, True where attention is allowed: a token of frame i sees every token of
    frames 0..i (DINO-WM's ``generate_mask_matrix``)."""
    f = torch.arange(frames, device=device).repeat_interleave(patches)
    return f.unsqueeze(1) >= f.unsqueeze(0)


class _PredAttention(nn.Module):
    def __init__(self, dim: int, heads: int, dim_head: int, dropout: float):
        super().__init__()
        inner = heads * dim_head
        self.heads, self.dim_head = heads, dim_head
        self.norm = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * inner, bias=False)
        self.out = nn.Sequential(nn.Linear(inner, dim), nn.Dropout(dropout))
        self.dropout = dropout

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        lead, (n, _) = x.shape[:-2], x.shape[-2:]
        q, k, v = (
            self.qkv(self.norm(x))
            .view(*lead, n, 3, self.heads, self.dim_head)
            .movedim(-3, 0)
            .transpose(-3, -2)
        )
        # written out (not F.scaled_dot_product_attention): Stage 2's torch.func jvp needs
        # forward-mode AD, which the fused CPU attention kernels do not implement
        att = (q @ k.transpose(-2, -1)) * self.dim_head**-0.5
        if mask is not None:
            att = att.masked_fill(~mask, float("-inf"))
        att = F.dropout(att.softmax(-1), self.dropout, self.training)
        o = att @ v
        return self.out(o.transpose(-3, -2).reshape(*lead, n, self.heads * self.dim_head))


class _PredMlp(nn.Module):
    def __init__(self, dim: int, hidden: int, dropout: float):
        super().__init__()
        self.net = nn.Sequential(
            nn.LayerNorm(dim),
            nn.Linear(dim, hidden),
            nn.GELU(),
            nn.Dropout(dropout),
            nn.Linear(hidden, dim),
            nn.Dropout(dropout),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class ViTPredictor(nn.Module):
    """DINO-WM's predictor: a learned positional embedding over ``num_hist``·P tokens, pre-LN
    blocks (qkv without bias), a final LayerNorm; no patch embedding. ``forward(x)`` on
    (..., T·P, W) tokens (T ≤ num_hist frames) returns the same shape; the slot of frame i
    predicts frame i + 1."""

    def __init__(self, cfg) -> None:
        super().__init__()
        width = cfg.token_dim + cfg.action_emb_dim
        self.patches, self.num_hist = cfg.num_patches, cfg.num_hist
        self.pos = nn.Parameter(torch.randn(1, cfg.num_hist * cfg.num_patches, width))
        self.blocks = nn.ModuleList()
        for _ in range(cfg.depth):
            self.blocks.append(_PredAttention(width, cfg.heads, cfg.dim_head, cfg.dropout))
            self.blocks.append(_PredMlp(width, cfg.mlp_dim, cfg.dropout))
        self.norm = nn.LayerNorm(width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n = x.shape[-2]
        frames = n // self.patches
        if frames * self.patches != n or not 1 <= frames <= self.num_hist:
            raise ValueError(
                f"predictor got {n} tokens: expected 1..{self.num_hist} frames of {self.patches}"
            )
        mask = frame_causal_mask(frames, self.patches, x.device) if frames > 1 else None
        x = x + self.pos[:, :n]
        for i in range(0, len(self.blocks), 2):
            x = x + self.blocks[i](x, mask)
            x = x + self.blocks[i + 1](x)
        return self.norm(x)


def param_count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def init_linear_(module: nn.Module) -> None:
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.trunc_normal_(m.weight, std=1 / math.sqrt(m.in_features))
            if m.bias is not None:
                nn.init.zeros_(m.bias)
