"""TD-MPC2 building blocks (facts §1): NormedLinear, SimNorm, mlp, the stacked Q ensemble, init."""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from swaap.worldmodels.tdmpc2 import fused


def _mish_forward(x: torch.Tensor) -> torch.Tensor:
    # x - x / d with d = ((1 + e^x)^2 + 1) / 2 >= 1: e^x overflows to inf for large x, and then
    # x / inf = 0 gives mish(x) = x, as it should (2x / d2 would overflow for |x| > FLT_MAX / 2)
    d = torch.exp(x).add_(1).square_().add_(1).mul_(0.5)
    return torch.addcdiv(x, x, d, value=-1.0)


def _mish_grad(grad: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """grad * mish'(x) with differentiable ops: mish' = tanh(sp) + x sigmoid(x) (1 - tanh(sp)^2)."""
    tsp = torch.tanh(F.softplus(x))
    return grad * (tsp + x * torch.sigmoid(x) * (1 - tsp * tsp))


class _FastMish(torch.autograd.Function):
    """mish(x) = x * tanh(softplus(x)) = x - 2x / ((1 + e^x)^2 + 1): the same function with one
    exp instead of exp, log1p and tanh (about 3x faster on CPU). The backward is PyTorch's own;
    forward-mode (jvp) and torch.func transforms (grad, jvp, vmap) are supported too."""

    generate_vmap_rule = True  # forward and backward are plain torch ops (eager path)

    @staticmethod
    def forward(x: torch.Tensor) -> torch.Tensor:
        if fused.pointwise(x):
            return fused.mish(x)
        return _mish_forward(x)

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        (x,) = inputs
        ctx.save_for_backward(x)
        ctx.save_for_forward(x)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        (x,) = ctx.saved_tensors
        if torch.is_grad_enabled():  # create_graph: a differentiable form for double backward
            return _mish_grad(grad, x)
        if fused.pointwise(grad) and fused.pointwise(x):  # x may be a torch.func wrapper
            return fused.mish_backward(grad, x)
        return torch.ops.aten.mish_backward(grad, x)

    @staticmethod
    def jvp(ctx, x_t: torch.Tensor) -> torch.Tensor:
        (x,) = ctx.saved_tensors
        return torch.ops.aten.mish_backward(x_t, x)


def mish(x: torch.Tensor) -> torch.Tensor:
    """Mish activation (see :class:`_FastMish`); low-precision inputs use PyTorch's kernel."""
    if x.dtype != torch.float32:
        return F.mish(x)
    if not torch.is_grad_enabled():
        return _mish_forward(x)
    return _FastMish.apply(x)


class Mish(nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return mish(x)


class SimNorm(nn.Module):
    """Simplicial normalisation: softmax over consecutive groups of ``dim`` features."""

    def __init__(self, dim: int = 8):
        super().__init__()
        self.dim = dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shape = x.shape
        x = x.view(*shape[:-1], -1, self.dim)
        if torch.is_grad_enabled() or x.dtype != torch.float32:
            return F.softmax(x, dim=-1).view(shape)
        # inference: the same softmax, but much faster than PyTorch's kernel for groups of 8
        e = (x - x.amax(-1, keepdim=True)).exp_()
        return e.div_(e.sum(-1, keepdim=True)).view(shape)

    def extra_repr(self) -> str:
        return f"dim={self.dim}"


class NormedLinear(nn.Linear):
    """Linear -> Dropout (only if p > 0) -> LayerNorm -> activation (Mish by default)."""

    def __init__(
        self,
        in_features: int,
        out_features: int,
        dropout: float = 0.0,
        act: nn.Module | None = None,
    ):
        super().__init__(in_features, out_features)
        self.ln = nn.LayerNorm(out_features)
        self.act = act if act is not None else Mish()
        self.dropout = nn.Dropout(dropout) if dropout > 0 else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if (
            fused.applies(x)
            and isinstance(self.act, (Mish, SimNorm))
            and (self.dropout is None or not self.training)
        ):
            # one GEMM without the bias, then bias + LayerNorm + affine + Mish / SimNorm in one pass
            y = F.linear(x, self.weight)
            ln = self.ln
            if isinstance(self.act, Mish):
                return fused.ln_mish_(y, ln.weight, ln.bias, ln.eps, pre_bias=self.bias)
            return fused.ln_simnorm_(y, ln.weight, ln.bias, ln.eps, self.act.dim, self.bias)
        x = super().forward(x)
        if self.dropout is not None:
            x = self.dropout(x)
        if isinstance(self.act, Mish) and fused.applies_train(x):
            return fused.ln_mish(x, self.ln.weight, self.ln.bias, self.ln.eps)
        return self.act(self.ln(x))


def mlp(
    in_dim: int,
    hidden: list[int],
    out_dim: int,
    act: nn.Module | None = None,
    dropout: float = 0.0,
) -> nn.Sequential:
    """One NormedLinear per hidden width (dropout on the first only); the last layer is a
    NormedLinear with ``act`` if given, otherwise a plain Linear."""
    dims = [in_dim, *hidden]
    layers: list[nn.Module] = [
        NormedLinear(dims[i], dims[i + 1], dropout=dropout * (i == 0)) for i in range(len(hidden))
    ]
    if act is not None:
        layers.append(NormedLinear(dims[-1], out_dim, act=act))
    else:
        layers.append(nn.Linear(dims[-1], out_dim))
    return nn.Sequential(*layers)


class _StackedLayerNorm(nn.Module):
    def __init__(self, heads: int, features: int):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(heads, features))
        self.bias = nn.Parameter(torch.zeros(heads, features))


class StackedLinear(nn.Module):
    """``heads`` independent Linear layers with stacked parameters (weight: heads x out x in),
    optionally followed by dropout, a per-head LayerNorm and Mish (a stacked NormedLinear)."""

    def __init__(
        self, heads: int, in_features: int, out_features: int, normed: bool, dropout: float = 0.0
    ):
        super().__init__()
        self.in_features, self.out_features = in_features, out_features
        self.weight = nn.Parameter(torch.empty(heads, out_features, in_features))
        self.bias = nn.Parameter(torch.zeros(heads, out_features))
        self.ln = _StackedLayerNorm(heads, out_features) if normed else None
        self.dropout = dropout

    def forward(
        self,
        x: torch.Tensor,
        heads: torch.Tensor | None = None,
        shared_input: bool = False,
        detach: bool = False,
    ) -> torch.Tensor:
        """x: (h, B, in) per head, or (B, in) shared by all heads if ``shared_input``.
        ``heads`` selects a subset of the stacked heads (default: all); ``detach`` blocks gradients
        into the parameters. Returns (h, B, out)."""
        if fused.applies(x) and not (self.dropout > 0 and self.training):
            return self._fused_forward(x, heads, shared_input)  # no autograd: detach is moot
        w, b = self.weight, self.bias
        if detach:
            w, b = w.detach(), b.detach()
        if heads is not None:
            w, b = w[heads], b[heads]
        if shared_input:  # the same (B, in) input for every head: a stride-0 batch, no copy
            x = x.unsqueeze(0).expand(w.shape[0], *x.shape)
        y = torch.baddbmm(b.unsqueeze(1), x, w.transpose(1, 2))  # (h, B, out), contiguous
        if self.ln is None:
            return y
        if self.dropout > 0 and self.training:
            y = F.dropout(y, self.dropout, training=True)  # an independent mask per head
        lw, lb = self.ln.weight, self.ln.bias
        if detach:
            lw, lb = lw.detach(), lb.detach()
        if heads is not None:
            lw, lb = lw[heads], lb[heads]
        if fused.applies_train(y):
            return fused.ln_mish(y, lw, lb, 1e-5, rows_per_head=y.shape[1])
        y = torch.addcmul(lb.unsqueeze(1), F.layer_norm(y, (self.out_features,)), lw.unsqueeze(1))
        return mish(y)

    def _fused_forward(
        self, x: torch.Tensor, heads: torch.Tensor | None, shared_input: bool
    ) -> torch.Tensor:
        """Inference with the fused kernels: one GEMM per selected head on views of the stacked
        weights (no gathered copy of them), then, for a normed layer, bias + LayerNorm + affine +
        Mish of all heads in one pass (the GEMM skips the bias broadcast)."""
        idx = range(self.weight.shape[0]) if heads is None else heads.tolist()
        rows = x.shape[-2]
        y = torch.empty(len(idx), rows, self.out_features, dtype=x.dtype, device=x.device)
        for k, h in enumerate(idx):
            xk = x if shared_input else x[k]
            if self.ln is None:  # the output layer: bias in the GEMM, no LayerNorm
                torch.addmm(self.bias[h], xk, self.weight[h].t(), out=y[k])
            else:
                torch.mm(xk, self.weight[h].t(), out=y[k])
        if self.ln is None:
            return y
        sel = slice(None) if heads is None else heads
        return fused.ln_mish_(
            y, self.ln.weight[sel], self.ln.bias[sel], 1e-5, rows_per_head=rows,
            pre_bias=self.bias[sel],
        )  # fmt: skip


class QEnsemble(nn.Module):
    """The Q ensemble: ``num_q`` heads of mlp(in, [M, M], K), dropout on each head's first layer.
    State-dict keys ``params.{0,1,2}.{weight,bias[,ln.weight,ln.bias]}`` with a leading head dim,
    as in TD-MPC2 v2 files."""

    def __init__(self, num_q: int, in_dim: int, mlp_dim: int, out_dim: int, dropout: float):
        super().__init__()
        self.num_q = num_q
        self.params = nn.ModuleList(
            [
                StackedLinear(num_q, in_dim, mlp_dim, normed=True, dropout=dropout),
                StackedLinear(num_q, mlp_dim, mlp_dim, normed=True),
                StackedLinear(num_q, mlp_dim, out_dim, normed=False),
            ]
        )

    def forward(
        self, x: torch.Tensor, heads: torch.Tensor | None = None, detach: bool = False
    ) -> torch.Tensor:
        """x (..., in) -> logits (h, ..., out) for the selected heads (default: all)."""
        lead = x.shape[:-1]
        y = self.params[0](x.reshape(-1, x.shape[-1]), heads, shared_input=True, detach=detach)
        y = self.params[1](y, heads, detach=detach)
        y = self.params[2](y, heads, detach=detach)
        return y.view(y.shape[0], *lead, y.shape[-1])


class ConvEncoder(nn.Module):
    """TD-MPC2's pixel encoder for 64x64 frames (facts §1): ShiftAug, x/255 - 0.5, 4 convs, SimNorm.
    Keys ``{2,4,6,8}.{weight,bias}`` match the official ``_encoder.rgb`` layout."""

    def __init__(self, in_channels: int, num_channels: int = 32, simnorm_dim: int = 8):
        super().__init__()
        c = num_channels
        convs = [(in_channels, 7, 2), (c, 5, 2), (c, 3, 2), (c, 3, 1)]
        for key, (cin, k, stride) in zip(("2", "4", "6", "8"), convs, strict=True):
            self.add_module(key, nn.Conv2d(cin, c, k, stride=stride))  # official key names
        self.convs = [getattr(self, k) for k in ("2", "4", "6", "8")]
        self.simnorm = SimNorm(simnorm_dim)

    @staticmethod
    def shift_aug(x: torch.Tensor, pad: int = 3) -> torch.Tensor:
        n, _, h, w = x.shape
        x = F.pad(x, (pad, pad, pad, pad), mode="replicate")
        eps = 1.0 / (h + 2 * pad)
        arange = torch.linspace(-1.0 + eps, 1.0 - eps, h + 2 * pad, device=x.device)[:h]
        arange = arange.unsqueeze(0).repeat(h, 1).unsqueeze(2)
        base = torch.cat([arange, arange.transpose(1, 0)], dim=2).unsqueeze(0).repeat(n, 1, 1, 1)
        shift = torch.randint(0, 2 * pad + 1, (n, 1, 1, 2), device=x.device, dtype=x.dtype)
        grid = base + shift * (2.0 / (h + 2 * pad))
        return F.grid_sample(x, grid, padding_mode="zeros", align_corners=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        lead = x.shape[:-3]
        x = x.reshape(-1, *x.shape[-3:]).float()
        x = self.shift_aug(x)
        x = x / 255.0 - 0.5
        for i, conv in enumerate(self.convs):
            x = conv(x)
            if i < 3:
                x = F.relu(x)
        return self.simnorm(x.flatten(1)).view(*lead, -1)


def weight_init(m: nn.Module) -> None:
    """TD-MPC2 init: trunc_normal(std 0.02) Linear weights, zero biases; Embedding U(-0.02, 0.02);
    LayerNorm weight 1, bias 0; convs keep PyTorch's default."""
    if isinstance(m, nn.Linear):
        nn.init.trunc_normal_(m.weight, std=0.02)
        if m.bias is not None:
            nn.init.zeros_(m.bias)
    elif isinstance(m, nn.Embedding):
        nn.init.uniform_(m.weight, -0.02, 0.02)
    elif isinstance(m, nn.LayerNorm):
        nn.init.ones_(m.weight)
        nn.init.zeros_(m.bias)
    elif isinstance(m, StackedLinear):
        for i in range(m.weight.shape[0]):
            nn.init.trunc_normal_(m.weight.data[i], std=0.02)
        nn.init.zeros_(m.bias)
