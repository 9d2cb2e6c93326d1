"""Fused CPU inference kernels for the TD-MPC2 MLPs (``swaap --fused``).

With eager PyTorch, the elementwise work after each hidden Linear (LayerNorm, its affine and
Mish, or SimNorm) costs as much as the matrix multiply itself: six or more passes over memory.
``csrc/fused.cpp`` does all of it in one pass per row, in place. The C++ is built on first use
for this machine's CPU (``-march=native``) with torch's ``cpp_extension`` and ninja. The build
takes about 30 s and is cached under ``$TORCH_EXTENSIONS_DIR`` (default
``~/.cache/torch_extensions``), keyed by the source, the torch version and the CPU's flags, so a
new CPU gets its own build.

The kernels are used only where they give the same function. LayerNorm + affine + Mish /
SimNorm runs only without autograd (``torch.no_grad``) and without dropout in training mode.
Training uses the pointwise Mish forward and backward kernels (a double-backward graph stays
eager). All of them need float32 tensors on the CPU. Values equal eager's up to float
rounding (a few ulp), not bitwise, so the zoo's recorded returns and every test that compares
bitwise run with the kernels off, which is the default. ``benchmarks/evaluate_speed.py`` measures
the gain, and ``benchmarks/fused_returns.py`` measures the returns against eager over paired
episodes.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.resources
import threading

import torch
from torch.autograd.function import once_differentiable

_ENABLED = False
_FIRST_ORDER = threading.local()  # inside first_order(): gradients are taken once
_EXT = None
_LOCK = threading.Lock()


class FusedKernelError(RuntimeError):
    """The fused kernels could not be built on this machine."""


def _source() -> str:
    return (
        importlib.resources.files("swaap.worldmodels.tdmpc2").joinpath("csrc/fused.cpp").read_text()
    )


def build(verbose: bool = False):
    """The compiled extension: built on first call (about 30 s), then loaded from the cache."""
    global _EXT
    with _LOCK:
        if _EXT is not None:
            return _EXT
        from swaap.utils.io import cpu_info

        src = _source()
        cpu = cpu_info()  # -march=native: model, family/model ids and ISA flags name the build
        ident = [cpu["cpu_model"], str(cpu["cpu_id"]), " ".join(cpu["cpu_flags"])]
        key = hashlib.sha256("\n".join([src, torch.__version__, *ident]).encode()).hexdigest()[:12]
        try:
            from torch.utils.cpp_extension import load_inline

            _EXT = load_inline(
                name=f"swaap_fused_{key}",
                cpp_sources=[src],
                extra_cflags=["-O3", "-march=native", "-ffast-math", "-fopenmp"],
                extra_ldflags=["-fopenmp"],
                verbose=verbose,
            )
        except Exception as e:  # no compiler, no ninja, a failed build: say which, in one line
            msg = str(e).strip().splitlines()
            raise FusedKernelError(
                "the fused kernels could not be built here (they need g++ and ninja): "
                f"{type(e).__name__}: {msg[-1] if msg else ''}; run without --fused"
            ) from None
        return _EXT


def set_fused(enabled: bool) -> None:
    """Use the fused kernels for inference from now on (``swaap --fused``). Building them
    happens here, so a machine without a compiler fails at once, before any work starts."""
    global _ENABLED
    if enabled:
        build()
    _ENABLED = bool(enabled)


def fused_enabled() -> bool:
    """Whether inference uses the fused kernels (:func:`set_fused`)."""
    return _ENABLED


def _functorch_wrapped(x: torch.Tensor) -> bool:
    return torch._C._functorch.is_functorch_wrapped_tensor(x)


def _fp32_cpu(y: torch.Tensor) -> bool:
    # under CPU autocast (bf16 planning) the GEMMs return bf16; a tensor a torch.func transform
    # wraps (vjp, grad, vmap) has no storage for a C++ kernel to read
    return (
        y.dtype == torch.float32
        and y.device.type == "cpu"
        and not torch.is_autocast_enabled("cpu")
        and not _functorch_wrapped(y)
    )


def applies(y: torch.Tensor) -> bool:
    """Whether the kernels may replace eager on activations ``y``: no autograd, a float32 CPU
    tensor, no CPU autocast (bf16 planning), and the kernels on."""
    return _ENABLED and not torch.is_grad_enabled() and _fp32_cpu(y)


@contextlib.contextmanager
def first_order():
    """Declares that the graphs built inside are differentiated once, with no double backward.
    Inside it, training uses the fused LayerNorm + affine + Mish forward and backward as well.
    ``TDMPC2Agent.update`` is such a graph. Stage 2 differentiates the fine-tune's gradient, so
    it is not."""
    before = getattr(_FIRST_ORDER, "on", False)
    _FIRST_ORDER.on = True
    try:
        yield
    finally:
        _FIRST_ORDER.on = before


def applies_train(y: torch.Tensor) -> bool:
    """Whether the training LayerNorm + Mish kernels may run on ``y``: the kernels on, inside
    :func:`first_order`, autograd on, a float32 CPU tensor."""
    on = _ENABLED and getattr(_FIRST_ORDER, "on", False)
    return on and torch.is_grad_enabled() and _fp32_cpu(y)


class _LNMish(torch.autograd.Function):
    """mish(LayerNorm(y) * w + b) with a fused forward and a fused backward (once only)."""

    @staticmethod
    def forward(ctx, y, weight, bias, eps: float, rows_per_head: int):
        w, b = weight.contiguous(), bias.contiguous()
        out, xhat, rstd = build().ln_mish_fwd(y.contiguous(), w, b, eps, rows_per_head)
        ctx.save_for_backward(xhat, rstd, w, b)
        ctx.rows_per_head = rows_per_head
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad):
        xhat, rstd, w, b = ctx.saved_tensors
        dy, dw, db = build().ln_mish_bwd(grad.contiguous(), xhat, rstd, w, b, ctx.rows_per_head)
        return dy, dw, db, None, None


def ln_mish(
    y: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor,
    eps: float,
    rows_per_head: int | None = None,
) -> torch.Tensor:
    """mish(LayerNorm(y) * weight + bias) for training (autograd, first order only); shapes as
    :func:`ln_mish_`."""
    rows = y.numel() // y.shape[-1]
    return _LNMish.apply(y, weight, bias, float(eps), int(rows_per_head or rows))


def pointwise(x: torch.Tensor) -> bool:
    """Whether the pointwise Mish kernels may run on ``x`` (autograd's forward and backward of
    :class:`swaap.worldmodels.tdmpc2.layers._FastMish`): the kernels on, a float32 CPU tensor.
    The backward of a double-backward graph stays eager (it must itself be differentiable), and
    so does any tensor a torch.func transform wraps (``vjp``, ``grad``, ``vmap``): it has no
    storage for a C++ kernel to read."""
    return (
        _ENABLED
        and x.dtype == torch.float32
        and x.device.type == "cpu"
        and not _functorch_wrapped(x)
    )


def mish(x: torch.Tensor) -> torch.Tensor:
    """mish(x), one pass (out of place)."""
    return build().mish(x.contiguous())


def mish_backward(grad: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """grad * mish'(x), one pass with one exp (PyTorch's kernel takes exp, log1p and tanh)."""
    return build().mish_backward(grad.contiguous(), x.contiguous())


_NONE = torch.empty(0)


def ln_mish_(
    y: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor,
    eps: float,
    rows_per_head: int | None = None,
    pre_bias: torch.Tensor | None = None,
) -> torch.Tensor:
    """In place: y <- mish(LayerNorm(y + pre_bias) * weight + bias) over the last dim.
    ``weight``, ``bias`` and ``pre_bias`` are (features,) or (heads, features), and then ``y`` is
    (heads, B, features) with ``rows_per_head`` = B. ``pre_bias`` is the Linear layer's bias:
    the GEMM runs without it, and it is added here."""
    y = y.contiguous()
    rows = y.numel() // y.shape[-1]
    pre = _NONE if pre_bias is None else pre_bias.contiguous()
    return build().ln_mish_(
        y, pre, weight.contiguous(), bias.contiguous(), float(eps), rows_per_head or rows
    )


def ln_simnorm_(
    y: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor,
    eps: float,
    group: int,
    pre_bias: torch.Tensor | None = None,
) -> torch.Tensor:
    """In place: y <- SimNorm_group(LayerNorm(y + pre_bias) * weight + bias) over the last dim."""
    y = y.contiguous()
    pre = _NONE if pre_bias is None else pre_bias.contiguous()
    return build().ln_simnorm_(
        y, pre, weight.contiguous(), bias.contiguous(), float(eps), int(group)
    )
