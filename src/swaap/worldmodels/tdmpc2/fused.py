"""Fused CPU inference kernels for the TD-MPC2 MLPs (``swaap --fused``).

With eager PyTorch, the elementwise work after each hidden Linear (LayerNorm, its affine and
Mish, or SimNorm) costs as much as the matrix multiply itself: six or more passes over memory.
``csrc/fused.cpp`` does all of it in one pass per row, in place. The C++ is built on first use
for this machine's CPU (``-march=native``) with torch's ``cpp_extension`` and ninja. The build
takes about 30 s and is cached under ``$TORCH_EXTENSIONS_DIR`` (default
``~/.cache/torch_extensions``), keyed by the source, the torch version and the CPU's flags, so a
new CPU gets its own build.

The kernels are used only where they give the same function: no autograd (``torch.no_grad``),
float32 tensors on the CPU, and no dropout in training mode. Values equal eager's up to float
rounding (a few ulp), not bitwise, so the zoo's recorded returns and every test that compares
bitwise run with the kernels off, which is the default. ``benchmarks/evaluate_speed.py`` measures
the gain, and ``benchmarks/fused_returns.py`` measures the returns against eager over paired
episodes.
"""

from __future__ import annotations

import hashlib
import importlib.resources
import threading

import torch

_ENABLED = False
_EXT = None
_LOCK = threading.Lock()


class FusedKernelError(RuntimeError):
    """The fused kernels could not be built on this machine."""


def _cpu_flags() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform

    return platform.processor() or platform.machine()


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
        src = _source()
        key = hashlib.sha256(
            "\n".join((src, torch.__version__, _cpu_flags())).encode()
        ).hexdigest()[:12]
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


def applies(y: torch.Tensor) -> bool:
    """Whether the kernels may replace eager on activations ``y``: no autograd, a float32 CPU
    tensor, and the kernels on."""
    return (
        _ENABLED
        and not torch.is_grad_enabled()
        and y.dtype == torch.float32
        and y.device.type == "cpu"
    )


def ln_mish_(
    y: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor,
    eps: float,
    rows_per_head: int | None = None,
) -> torch.Tensor:
    """In place: y <- mish(LayerNorm(y) * weight + bias) over the last dim. ``weight`` and
    ``bias`` are (features,) or (heads, features), and then ``y`` is (heads, B, features) with
    ``rows_per_head`` = B."""
    y = y.contiguous()
    rows = y.numel() // y.shape[-1]
    ext = build()
    return ext.ln_mish_(
        y, weight.contiguous(), bias.contiguous(), float(eps), rows_per_head or rows
    )


def ln_simnorm_(
    y: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, eps: float, group: int
) -> torch.Tensor:
    """In place: y <- SimNorm_group(LayerNorm(y) * weight + bias) over the last dim."""
    y = y.contiguous()
    return build().ln_simnorm_(y, weight.contiguous(), bias.contiguous(), float(eps), int(group))
